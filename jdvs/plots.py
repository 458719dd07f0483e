"""Figures. Each ``*_figure`` function returns a ``matplotlib.figure.Figure``
(no pyplot state, no backend chosen: in Jupyter the returned figure shows
inline; in a script pass it to :func:`save`). :func:`save` writes a PNG
atomically; :func:`arm_and_image_animation` returns a matplotlib animation
and :func:`save_animation` writes it as a GIF, atomically. Traces are numpy
dicts of one run, as :func:`jdvs.run.simulate` and the sweeps give them:
t (T,) s, q (T, n) rad, tau (T, n) N m, s and s_d (T, m) px, e = s_d - s
(T, m) px."""

from __future__ import annotations

import io
import os
import tempfile
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
from matplotlib.animation import FuncAnimation
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from jdvs import chaos
from jdvs.files import atomic_write
from jdvs import trajectories as tr
from jdvs.camera import Camera


def save(fig: Figure, path: str) -> str:
    """Write ``fig`` as a PNG at ``path`` (atomically, folders made:
    :func:`jdvs.files.atomic_write`) and return the path."""
    buf = io.BytesIO()
    fig.savefig(buf, dpi=120, bbox_inches="tight", format="png")
    atomic_write(path, buf.getvalue())
    return path


def save_animation(anim: FuncAnimation, path: str) -> str:
    """Write ``anim`` as a GIF at ``path`` (matplotlib's Pillow writer, at the
    figure's dpi and the animation's frame rate; atomically, folders made:
    :func:`jdvs.files.atomic_write`) and return the path."""
    with tempfile.TemporaryDirectory() as folder:
        # the writer takes the format from the file name's extension, so it renders to a
        # .gif in a temporary folder; atomic_write then puts the bytes in place in one step
        gif = os.path.join(folder, "animation.gif")
        anim.save(gif, writer="pillow", dpi="figure")
        with open(gif, "rb") as fh:
            atomic_write(path, fh.read())
    return path


def trajectories_figure(omega: float = 1.0, camera: Optional[Camera] = None) -> Figure:
    """The two paper paths in the image, and the speed and acceleration of the
    Experiment 2 path over one period (its corners are sharp but C2).
    ``camera``: the image frame drawn (default: the paper's camera)."""
    camera = Camera() if camera is None else camera
    paths = {"Experiment 1 (Eq. 28 circle)": tr.circle(omega),
             "Experiment 2 (rounded square)": tr.rounded_square(omega)}
    fig = Figure(figsize=(11, 4.2))
    axes = fig.subplots(1, 2)
    ax = axes[0]
    for label, p in paths.items():
        t = jnp.linspace(0.0, float(p.period), 1000)
        s, _, _ = jax.vmap(lambda x: tr.desired(p, x))(t)
        ax.plot(s[:, 0], s[:, 1], label=label)
        ax.plot(s[0, 0], s[0, 1], "o", color=ax.lines[-1].get_color())
    ax.set_xlim(0, float(camera.width))
    ax.set_ylim(float(camera.height), 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title("desired image paths (dot: t = 0)")
    ax.legend(loc="center", fontsize=8)
    p = paths["Experiment 2 (rounded square)"]
    t = jnp.linspace(0.0, float(p.period), 2000)
    _, sd, sdd = jax.vmap(lambda x: tr.desired(p, x))(t)
    ax = axes[1]
    ax.plot(t, np.linalg.norm(sd, axis=1), label="|s_d'| (px/s)")
    ax.plot(t, np.linalg.norm(sdd, axis=1) / omega, label="|s_d''| / omega (px/s)")
    ax.set_xlabel("t (s)")
    ax.set_title(f"Experiment 2 path, omega = {omega} rad/s")
    ax.legend(fontsize=8)
    return fig


# ---------------------------------------------------------------------------
# Figures of a sweep (jdvs reproduce). ``runs`` maps a label to a dict of
# numpy traces of one member: t (T,), q (T, n), tau (T, n), s (T, m), s_d (T, m).

def image_paths_figure(runs_by_omega: dict, title: str, camera: Camera) -> Figure:
    """Image path of each controller against the desired one, one panel per omega
    (paper Figs. 3 and 6)."""
    omegas = sorted(runs_by_omega)
    fig = Figure(figsize=(5.2 * len(omegas), 4.4))
    axes = fig.subplots(1, len(omegas), squeeze=False)
    for ax, w in zip(axes[0], omegas):
        runs = runs_by_omega[w]
        first = next(iter(runs.values()))
        for i in range(first["s_d"].shape[1] // 2):  # every point of the pattern
            ax.plot(first["s_d"][:, 2 * i], first["s_d"][:, 2 * i + 1], "k--", lw=2.0,
                    label="desired" if i == 0 else None, zorder=5)
        for k, (label, r) in enumerate(runs.items()):
            for i in range(r["s"].shape[1] // 2):
                ax.plot(r["s"][:, 2 * i], r["s"][:, 2 * i + 1], lw=0.9, color=f"C{k}",
                        label=label if i == 0 else None)
        ax.set_xlim(0, float(camera.width))
        ax.set_ylim(float(camera.height), 0)
        ax.set_aspect("equal")
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.set_title(f"omega = {w:.3g} rad/s")
    axes[0][0].legend(fontsize=7, loc="center")
    fig.suptitle(title)
    return fig


def _failure(r: dict):
    """(index of the first failed sample, status name) of a trace, or None."""
    from jdvs.metrics import status_name

    f = np.asarray(r.get("failure", np.zeros(len(r["t"]), int)))
    bad = np.flatnonzero(f > 0)
    return None if bad.size == 0 else (int(bad[0]), status_name(f[bad[0]]))


def weight_panels_figure(runs: dict, title: str, camera: Camera) -> Figure:
    """One image panel per controller (paper Figs. 3 and 6: the six weights):
    the desired path (dashed) beside the measured one, and below them the
    mean image error over time of every run. A failed run is marked (x) where
    it failed, with its status."""
    names = list(runs)
    cols = 3
    rows = -(-len(names) // cols)
    fig = Figure(figsize=(4.2 * cols, 3.4 * rows + 2.8))
    grid = fig.add_gridspec(rows + 1, cols, height_ratios=[3.4] * rows + [2.6])
    err_ax = fig.add_subplot(grid[rows, :])
    for k, name in enumerate(names):
        r = runs[name]
        ax = fig.add_subplot(grid[k // cols, k % cols])
        for i in range(r["s"].shape[1] // 2):  # every point of the pattern
            ax.plot(r["s_d"][:, 2 * i], r["s_d"][:, 2 * i + 1], "k--", lw=1.6,
                    label="desired" if i == 0 else None)
            line, = ax.plot(r["s"][:, 2 * i], r["s"][:, 2 * i + 1], lw=0.9, color=f"C{k}",
                            label="measured" if i == 0 else None)
        err = np.linalg.norm(r["e"].reshape(len(r["t"]), -1, 2), axis=-1).mean(axis=-1)
        fail = _failure(r)
        label = name
        if fail is not None:
            i, status = fail
            ax.plot(r["s"][i, 0], r["s"][i, 1], "rx", ms=10, mew=2)
            label += f" ({status} at t = {r['t'][i]:.1f} s)"
            err = np.where(np.arange(len(err)) < i, err, np.nan)
        ax.set_xlim(0, float(camera.width))
        ax.set_ylim(float(camera.height), 0)
        ax.set_aspect("equal")
        ax.set_title(label, fontsize=9)
        ax.tick_params(labelsize=7)
        if k % cols == 0:
            ax.set_ylabel("v (px)", fontsize=8)
        if k + cols >= len(names):  # the lowest panel of its column
            ax.set_xlabel("u (px)", fontsize=8)
        if k == 0:
            ax.legend(fontsize=7, loc="center")
        err_ax.plot(r["t"], err, lw=0.8, color=line.get_color(), label=name)
        if fail is not None:
            err_ax.axvline(r["t"][fail[0]], color=line.get_color(), ls=":", lw=0.8)
    err_ax.set_yscale("log")
    err_ax.set_xlabel("t (s)")
    err_ax.set_ylabel("mean image error (px)")
    # below the curves, which sit at the top of the log axis once the run has settled
    err_ax.legend(fontsize=7, ncol=len(names), loc="lower right", framealpha=0.9)
    fig.suptitle(title)
    return fig


@jax.jit
def _kinematics_along(robot, q):
    """forward_kinematics at every row of q (T, n); one compiled program per
    robot shape and T (a closure per call would retrace every time)."""
    from jdvs import dynamics as dyn

    return jax.vmap(dyn.forward_kinematics, in_axes=(None, 0))(robot, q)


def _arm_points(robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The arm as the figures draw it, at each joint position of q (T, n) rad:
    the world points (T, n + 2, 3) m of its polyline (the base, the origins of
    link frames 1..n, the camera frame's origin) and the camera poses
    T_world_camera (T, 4, 4). A non-finite q gives non-finite points (not drawn)."""
    kin = _kinematics_along(robot, jnp.asarray(q))
    links, cams = np.asarray(kin.links)[:, :, :3, 3], np.asarray(kin.camera)
    # the base, origin[0]: where the first joint sits (its frame's origin, unless prismatic)
    base = np.broadcast_to(np.asarray(robot.origin[0])[:3, 3], (len(links), 1, 3))
    return np.concatenate([base, links, cams[:, None, :3, 3]], axis=1), cams


def _arm_reach(robot) -> float:
    """The arm's reach (m): the sum of its joint offsets and the tool's, a bound on
    the camera's distance from the base."""
    return float(np.sum(np.linalg.norm(np.asarray(robot.origin)[:, :3, 3], axis=1))
                 + np.linalg.norm(np.asarray(robot.tool)[:3, 3]))


def _arm_plane_axes(ax, robot, plane: tuple[int, int], points: Optional[np.ndarray] = None) -> None:
    """Limits, labels (m) and equal aspect of an arm panel in the world plane
    ``plane`` (two world axes). Limits: the base +- the arm's reach, the same
    for every run and every instant; given ``points`` (..., 3) m, the span of
    their finite ones padded by 10 %, within that box."""
    a, b = plane
    base = np.asarray(robot.origin[0])[:3, 3][[a, b]]
    reach = _arm_reach(robot)
    lo, hi = base - reach, base + reach
    shown = None if points is None else points.reshape(-1, 3)[:, [a, b]]
    if shown is not None and np.isfinite(shown).all(axis=1).any():
        shown = shown[np.isfinite(shown).all(axis=1)]
        pad = 0.1 * np.ptp(shown, axis=0).max() + 0.02 * reach
        lo, hi = np.maximum(lo, shown.min(axis=0) - pad), np.minimum(hi, shown.max(axis=0) + pad)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel(f"{'xyz'[a]} (m)")
    ax.set_ylabel(f"{'xyz'[b]} (m)")


def arm_plane_figure(robot, runs: dict, title: str, window: float, plane=(0, 2),
                     instants: int = 6) -> Figure:
    """The arm in its plane of motion (paper Figs. 4, 5, 8 and 9), one panel
    per run: the paths of the elbow, the wrist and the camera over the last
    ``window`` s of the run, and the arm drawn at ``instants`` times in that
    window. ``plane``: the two world axes drawn (paper_3r moves in x-z). The
    axes span the arm's reach, the same for every call, so that figures with
    and without chaos compensation compare. A failed run: its path ends
    where it failed (x), and the title names the failure."""
    a, b = plane
    fig = Figure(figsize=(4.4 * len(runs), 4.6))
    axes = fig.subplots(1, len(runs), squeeze=False)[0]
    names = ("elbow", "wrist", "camera")
    for ax, (label, r) in zip(axes, runs.items()):
        t = np.asarray(r["t"])
        fail = _failure(r)
        end = fail[0] if fail is not None else len(t) - 1
        sel = np.flatnonzero((t >= t[end] - window) & (np.arange(len(t)) <= end))
        arm, _ = _arm_points(robot, r["q"][sel])
        # links[:, i] is joint i's frame: the base, the elbow, the wrist
        links, cams = arm[:, 1:-1], arm[:, -1]
        points = [links[:, i] for i in range(1, min(links.shape[1], 3))] + [cams]
        for name, p in zip(names[-len(points):], points):
            ax.plot(p[:, a], p[:, b], lw=0.8, label=f"{name} path")
        for j in np.linspace(0, len(sel) - 1, instants).astype(int):
            ax.plot(arm[j, :, a], arm[j, :, b], "-o", color="0.45", lw=1.2, ms=2.5, alpha=0.7)
        if fail is not None:
            ax.plot(cams[-1, a], cams[-1, b], "rx", ms=10, mew=2)
            label += f"\n{fail[1]} at t = {t[fail[0]]:.1f} s"
        _arm_plane_axes(ax, robot, plane)
        ax.set_title(label, fontsize=9)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title)
    return fig


def arm_figure(robot, runs: dict, title: str, instants: int = 8) -> Figure:
    """The arm drawn in 3-D at ``instants`` sampled times, one panel per run
    (paper Figs. 4 and 8): base, joint origins, camera, and the camera's
    optical axis (short line)."""
    fig = Figure(figsize=(5.0 * len(runs), 4.8))
    for k, (label, r) in enumerate(runs.items()):
        ax = fig.add_subplot(1, len(runs), k + 1, projection="3d")
        idx = np.linspace(0, len(r["t"]) - 1, instants).astype(int)
        arm, cams = _arm_points(robot, r["q"][idx])
        colors = matplotlib.colormaps["viridis"](np.linspace(0, 1, instants))
        for j in range(instants):
            pts = arm[j]
            ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", color=colors[j], ms=3, lw=1.5)
            tip, axis = cams[j, :3, 3], cams[j, :3, 2]
            ax.plot(*np.stack([tip, tip + 0.08 * axis]).T, color=colors[j], lw=0.8, ls=":")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.set_title(f"{label}\n(colour: t = {r['t'][0]:.0f} ... {r['t'][-1]:.0f} s)", fontsize=9)
        ax.view_init(elev=15, azim=-80)
    fig.suptitle(title)
    return fig


class ArmImageFrames(NamedTuple):
    """The frames of :func:`arm_and_image_animation`. ``draw(k)`` draws frame
    k into ``figure`` and returns the artists it changed; ``samples[k]`` is the
    trace sample frame k shows (its time; after a failure the state drawn is
    the last finite one). ``artists`` by name, for reading back what a frame
    drew: "arm" (polyline base .. camera), "camera", "camera_trail" (m, the
    plane's two world axes), and per image point i = 1, 2, ..: "feature i",
    "trail i", "desired i" (u, v px); "time" (the image panel's title) and
    "failure" (text, empty before a failure)."""

    figure: Figure
    draw: Callable[[int], list]
    samples: np.ndarray
    artists: dict


def animation_frame_samples(samples: int, frames: int) -> np.ndarray:
    """The trace samples (indices, distinct, ascending) that ``frames`` frames
    of an animation show of a trace of ``samples`` samples: evenly spaced, the
    first and the last included; every sample when the trace is shorter."""
    n = max(1, min(int(frames), int(samples)))
    return np.round(np.linspace(0, samples - 1, n)).astype(int)


def _drawable_span(r: dict) -> tuple[int, int, str]:
    """(the first failed sample, the sample drawn from it on, the note those
    frames show) of a trace. Failed: the member's first failure (its status)
    or its first non-finite q or s, whichever comes first; drawn from then on:
    the last finite sample up to it (-1: none). Not failed: (T, T - 1, "")."""
    t = np.asarray(r["t"])
    finite = np.isfinite(r["q"]).all(axis=1) & np.isfinite(r["s"]).all(axis=1)
    fail = _failure(r)
    stop, status = (len(t), "") if fail is None else fail
    nonfinite = np.flatnonzero(~finite)
    if nonfinite.size and nonfinite[0] < stop:
        stop, status = int(nonfinite[0]), "non-finite state"
    if stop == len(t):
        return stop, stop - 1, ""
    kept = np.flatnonzero(finite[:stop + 1])
    return stop, int(kept[-1]) if kept.size else -1, f"failed at t = {t[stop]:.2f} s ({status})"


def _arm_panel(ax, robot, arm: np.ndarray, plane: tuple[int, int], trail: float) -> dict:
    """The arm panel's fixed parts (labels; limits: the span of the drawn run
    ``arm`` (T, n + 2, 3) m, so that they stay; the camera's path, faint) and
    its moving artists, empty."""
    a, b = plane
    ax.plot(arm[:, -1, a], arm[:, -1, b], color="C3", lw=0.6, alpha=0.35, label="camera path")
    out = {"camera_trail": ax.plot([], [], color="C3", lw=1.5,
                                   label=f"camera, last {trail:g} s")[0],
           "arm": ax.plot([], [], "-o", color="0.3", lw=2.0, ms=4, label="arm (joints)")[0],
           "camera": ax.plot([], [], "s", color="C3", ms=7, label="camera")[0]}
    _arm_plane_axes(ax, robot, plane, arm)
    ax.set_title(f"arm in the {'xyz'[a]}-{'xyz'[b]} plane", fontsize=9)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="lower left")
    return out


def _image_panel(ax, camera: Camera, s_d: np.ndarray, trail: float) -> dict:
    """The image panel's fixed parts (the image's size as limits, v down; the
    desired path of every point, faint) and its moving artists, empty."""
    out = {}
    for i in range(s_d.shape[1] // 2):
        first = i == 0  # one legend entry for all points
        ax.plot(s_d[:, 2 * i], s_d[:, 2 * i + 1], color="0.55", lw=1.0, alpha=0.6,
                label="desired path s_d" if first else None)
        out[f"desired {i + 1}"] = ax.plot([], [], "o", mfc="none", mec="k", ms=8,
                                          label="desired now" if first else None)[0]
        out[f"trail {i + 1}"] = ax.plot([], [], color=f"C{i}", lw=1.5,
                                        label=f"feature, last {trail:g} s" if first else None)[0]
        out[f"feature {i + 1}"] = ax.plot([], [], "o", color=f"C{i}", ms=6,
                                          label="feature s" if first else None)[0]
    ax.set_xlim(0, float(camera.width))
    ax.set_ylim(float(camera.height), 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="center")
    out["time"] = ax.set_title("", fontsize=9)
    out["failure"] = ax.text(0.5, 0.04, "", color="red", ha="center", fontsize=9,
                             transform=ax.transAxes)
    return out


def arm_and_image_frames(robot, camera: Camera, trace: dict, title: str, frames: int = 120,
                         plane: tuple[int, int] = (0, 2), trail: float = 1.0) -> ArmImageFrames:
    """One member as animation frames (:class:`ArmImageFrames`), at most
    ``frames`` of them, evenly spaced in the trace. Left: the arm in the world
    plane ``plane`` (two world axes, m, as :func:`arm_plane_figure`; paper_3r
    moves in x-z; limits: the arm's span over the run), its joints, the
    camera, the camera's path over the run (faint) and over the last
    ``trail`` s. Right: the camera's image (u, v px, v down, the image's
    size): the desired path s_d (faint), the desired point now (ring) and the
    true feature s (dot) with its last ``trail`` s; the time in its title.
    After a failure the last finite state stays and the frames say when it
    failed. 9 x 4 in at 70 dpi (630 x 280 px)."""
    t, s, s_d = (np.asarray(trace[k]) for k in ("t", "s", "s_d"))
    samples = animation_frame_samples(len(t), frames)
    fail_at, last, note = _drawable_span(trace)
    arm, _ = _arm_points(robot, trace["q"])
    # one NaN sample appended: j = -1 (a trace without a finite sample) draws nothing
    arm, s = (np.concatenate([x, np.full_like(x[:1], np.nan)]) for x in (arm, s))
    fig = Figure(figsize=(9, 4), dpi=70)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.12, top=0.84, wspace=0.18)
    # panel widths in the ratio of their equal-aspect boxes: the arm's square, the image's w : h
    ax_arm, ax_img = fig.subplots(1, 2, width_ratios=(1.0, camera.width / camera.height))
    artists = {**_arm_panel(ax_arm, robot, arm[:last + 1], plane, trail),
               **_image_panel(ax_img, camera, s_d, trail)}
    fig.suptitle(title, fontsize=10)
    a, b = plane

    def draw(k: int) -> list:
        i = samples[k]
        j = i if i < fail_at else last  # the state drawn: after a failure, the last finite one
        recent = slice(np.searchsorted(t, t[j] - trail), j + 1)  # the last `trail` s up to j
        artists["arm"].set_data(arm[j, :, a], arm[j, :, b])
        artists["camera"].set_data([arm[j, -1, a]], [arm[j, -1, b]])
        artists["camera_trail"].set_data(arm[recent, -1, a], arm[recent, -1, b])
        for p in range(s.shape[1] // 2):
            u, v = 2 * p, 2 * p + 1
            artists[f"feature {p + 1}"].set_data([s[j, u]], [s[j, v]])
            artists[f"trail {p + 1}"].set_data(s[recent, u], s[recent, v])
            artists[f"desired {p + 1}"].set_data([s_d[i, u]], [s_d[i, v]])
        artists["time"].set_text(f"camera image, t = {t[i]:.2f} s")
        artists["failure"].set_text(note if i >= fail_at else "")
        return list(artists.values())

    draw(0)
    return ArmImageFrames(figure=fig, draw=draw, samples=samples, artists=artists)


def arm_and_image_animation(robot, camera: Camera, trace: dict, title: str, frames: int = 120,
                            fps: int = 10, plane: tuple[int, int] = (0, 2)) -> FuncAnimation:
    """The arm and the camera's image side by side, one member
    (:func:`arm_and_image_frames`: what each panel draws, units, failure), as
    a matplotlib animation of at most ``frames`` frames at ``fps`` frames per
    second (9 x 4 in at 70 dpi: 630 x 280 px); write it with :func:`save_animation`."""
    scene = arm_and_image_frames(robot, camera, trace, title, frames, plane)
    return FuncAnimation(scene.figure, scene.draw, frames=len(scene.samples),
                         interval=1000.0 / fps, blit=False, repeat=False)


def torques_figure(runs: dict, title: str, gravity: dict | None = None) -> Figure:
    """Joint torques over time, one panel per joint, one line per run (paper
    Fig. 7). With ``gravity`` (label -> G(q) along the run): dotted, the
    gravity torque, which no weight can move, and a second column with the
    torque beyond it, tau - G(q), the part the weight distributes."""
    first = next(iter(runs.values()))
    n = first["tau"].shape[1]
    cols = 1 if gravity is None else 2
    fig = Figure(figsize=(7 * cols, 2.3 * n))
    axes = fig.subplots(n, cols, sharex=True, squeeze=False)
    for j in range(n):
        for label, r in runs.items():
            line, = axes[j, 0].plot(r["t"], r["tau"][:, j], lw=0.9, label=label)
            if gravity is not None:
                axes[j, 0].plot(r["t"], gravity[label][:, j], ":", color=line.get_color(), lw=0.9)
                axes[j, 1].plot(r["t"], r["tau"][:, j] - gravity[label][:, j], lw=0.9,
                                color=line.get_color())
        axes[j, 0].set_ylabel(f"tau_{j + 1} (N m)")
        if gravity is not None:
            axes[j, 1].set_ylabel(f"tau_{j + 1} - G_{j + 1} (N m)")
    axes[0, 0].legend(fontsize=8, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    if gravity is not None:
        axes[0, 0].set_title("total (dotted: gravity G(q))", fontsize=9)
        axes[0, 1].set_title("beyond gravity", fontsize=9)
    fig.suptitle(title)
    return fig


def joint_motion_figure(runs: dict, title: str) -> Figure:
    """q(t) of each joint, one panel per run: without chaos compensation the
    joint motion need not repeat although the image path does. A failed run
    ends where it failed (x), with its status in the panel."""
    fig = Figure(figsize=(10, 2.2 * len(runs)))
    axes = fig.subplots(len(runs), 1, sharex=True, squeeze=False)
    for ax, (label, r) in zip(axes[:, 0], runs.items()):
        fail = _failure(r)
        end = len(r["t"]) if fail is None else fail[0] + 1
        for j in range(r["q"].shape[1]):
            ax.plot(r["t"][:end], r["q"][:end, j], lw=0.9, label=f"q{j + 1}")
        if fail is not None:
            ax.plot(r["t"][fail[0]] * np.ones(r["q"].shape[1]), r["q"][fail[0]], "rx", ms=8, mew=2)
            ax.text(0.99, 0.05, f"{fail[1]} at t = {r['t'][fail[0]]:.1f} s", transform=ax.transAxes,
                    ha="right", fontsize=8, color="red")
        ax.set_ylabel(f"{label}\n(rad)")
    axes[0, 0].legend(fontsize=8, ncol=3, loc="upper right")
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle(title)
    return fig


def _dfc_sweep_figure(summary: dict) -> Figure:
    """Residual, Poincare spread and mean error of every DFC member. One gain
    swept upwards: against lambda, as lines. Pairs (lambda, lambda_q): one
    column per member, markers only, with each failed member's status."""
    rows = summary["lambda_sweep"]
    lams = [r["lambda"] for r in rows]
    paired = any(r.get("lambda_q") for r in rows) or any(b <= a for a, b in zip(lams, lams[1:]))
    x = np.arange(len(rows)) if paired else np.asarray(lams)
    style = "" if paired else "-"
    fig = Figure(figsize=(6.5 if not paired else 7.5, 4))
    ax = fig.subplots()
    ax.semilogy(x, [r["periodicity_residual"] for r in rows], "o" + style, label="residual (rad)")
    ax.semilogy(x, [r["poincare_spread"] for r in rows], "s" + style, label="Poincare spread (rad)")
    ax.axhline(summary["without_dfc"]["periodicity_residual"], ls="--", color="C0", lw=0.8,
               label="residual without DFC")
    ax2 = ax.twinx()
    ax2.plot(x, [r["mean_px_error"] for r in rows], "^" + style, color="C3", label="mean px error")
    ax2.set_ylabel("mean image error (px)", color="C3")
    if paired:
        ax.set_xticks(x, [f"{r['lambda']:g} / {r.get('lambda_q', 0.0):g}" for r in rows], fontsize=8)
        ax.set_xlabel("member: DFC gains lambda (1/s) / lambda_q (1/s^2)")
        for xi, r in zip(x, rows):
            if r["status"] != "ok":  # no residual to plot: say why
                ax.text(xi, 0.02, r["status"], transform=ax.get_xaxis_transform(), rotation=90,
                        ha="center", va="bottom", fontsize=8, color="red")
    else:
        ax.set_xlabel("DFC gain lambda (1/s)")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("DFC gain sweep")
    return fig


def chaos_figures(arrays: dict, summary: dict) -> dict:
    """``jdvs chaos`` figures by file name: joint motion, Poincare sections,
    the lambda sweep and the Lyapunov estimate's convergence, without / with
    DFC (``arrays`` and ``summary`` as ``jdvs.chaos_study.run_chaos`` makes them)."""
    best = summary["with_dfc"]
    lq = f", lambda_q = {best['lambda_q']:g} 1/s^2" if best.get("lambda_q") else ""
    labels = ("without DFC", f"with DFC (lambda = {best['lambda']:g} 1/s{lq})")
    runs = {lab: dict(t=arrays["t"][i], q=arrays["q"][i]) for i, lab in enumerate(labels)}
    s = summary["setting"]
    title = f"{s['controller']}, {s['trajectory']}, omega = {s['omega']:g} rad/s, {s['periods']} periods"
    figs = {"chaos_joints.png": joint_motion_figure(runs, title)}

    # stroboscopic map q(j T): a point when periodic, a curve or cloud when not
    T = arrays["period"]
    fig = Figure(figsize=(11, 4.6))
    axes = fig.subplots(1, 2)
    pairs = ((0, 1), (1, 2))
    for ax, (a, b) in zip(axes, pairs):
        for i, lab in enumerate(labels):
            t, q = arrays["t"][i], arrays["q"][i]
            pts = np.asarray(chaos.strobe(jnp.asarray(t), jnp.asarray(q), T, int(t[-1] // T)))
            ax.scatter(pts[:, a], pts[:, b], s=12, c=np.arange(len(pts)), cmap="viridis" if i == 0
                       else "autumn", marker="o" if i == 0 else "^", label=lab)
        ax.set_xlabel(f"q{a + 1}(jT) (rad)")
        ax.set_ylabel(f"q{b + 1}(jT) (rad)")
        ax.legend(fontsize=8)
    fig.suptitle("Poincare sections (stroboscopic, colour = period index)  " + title)
    figs["chaos_poincare.png"] = fig

    figs["chaos_lambda.png"] = _dfc_sweep_figure(summary)

    if "lyap" in arrays:
        fig = Figure(figsize=(6.5, 4))
        ax = fig.subplots()
        for i, lab in enumerate(labels):
            ax.plot(arrays["lyap_t"], arrays["lyap"][i], label=lab)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("running estimate of lambda_1 (1/s)")
        ax.set_ylim(np.nanpercentile(arrays["lyap"], 1) - 0.1, np.nanpercentile(arrays["lyap"], 99) + 0.1)
        ax.legend(fontsize=8)
        ax.set_title("Largest Lyapunov exponent (Benettin, tangent propagation)")
        figs["chaos_lyapunov.png"] = fig
    return figs


def loss_curve_figure(history: list, best_iteration=None) -> Figure:
    """Training objective and validation objective (px) per optimiser step
    (jdvs tune), and each tuned number's path (natural units, log scale)."""
    it = [h["iteration"] for h in history]
    fig = Figure(figsize=(11, 4))
    (ax, bx) = fig.subplots(1, 2)
    ax.plot(it, [h["loss"] for h in history], label="training J")
    ax.plot(it, [h["mean_px_error"] for h in history], lw=0.8, label="training mean error")
    v = [(h["iteration"], h["validation_loss"]) for h in history if "validation_loss" in h]
    if v:
        ax.plot(*zip(*v), "o-", label="validation J")
    if best_iteration is not None:
        ax.axvline(best_iteration, color="k", ls=":", lw=0.8, label="best (validation)")
    ax.set_yscale("log")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("px")
    ax.legend(fontsize=8)
    for name in history[0]["params"]:
        vals = np.asarray([np.atleast_1d(h["params"][name]) for h in history])
        for j in range(vals.shape[1]):
            bx.plot(it, np.abs(vals[:, j]), lw=0.9, label=f"{name}[{j}]" if vals.shape[1] > 1 else name)
    bx.set_yscale("log")
    bx.set_xlabel("optimiser step")
    bx.set_ylabel("value (|a| for a)")
    bx.legend(fontsize=7, ncol=2)
    fig.suptitle("jdvs tune")
    return fig


def image_error_figure(runs_by_omega: dict, title: str) -> Figure:
    """|s_d - s|(t) (px, log scale) of each run, one panel per omega."""
    omegas = sorted(runs_by_omega)
    fig = Figure(figsize=(5.2 * len(omegas), 3.6))
    axes = fig.subplots(1, len(omegas), squeeze=False, sharey=True)
    for ax, w in zip(axes[0], omegas):
        for label, r in runs_by_omega[w].items():
            err = np.linalg.norm(np.asarray(r["e"]).reshape(len(r["t"]), -1, 2), axis=2).mean(axis=1)
            ax.plot(r["t"], np.maximum(err, 1e-3), lw=0.9, label=label)
        ax.set_yscale("log")
        ax.set_xlabel("t (s)")
        ax.set_title(f"omega = {w:.3g} rad/s")
    axes[0][0].set_ylabel("image error (px)")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title)
    return fig


def anytime_figure(summary: dict) -> Figure:
    """jdvs tune's anytime picture from its summary.json: the best training
    loss (px^2) and the held-out mean error (px; a failed member counts as the
    image diagonal) of each method's best point so far, against forward
    rollouts spent; one line per seed, one colour per method."""
    curves = {name: entry["seeds"] for name, entry in summary["baselines"].items()}
    curves[f"tuner ({summary['method']})"] = summary["tuned"]["seeds"]
    budget = summary["budget"]
    fig = Figure(figsize=(11, 4))
    (ax, bx) = fig.subplots(1, 2)
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"]
    for (name, seeds), colour in zip(curves.items(), colours):
        for j, run in enumerate(seeds):
            label = name if j == 0 else None
            c = [p for p in run["curve"] if np.isfinite(p["best_f"])]
            ax.step([p["cost"] for p in c], [p["best_f"] for p in c], where="post", color=colour,
                    lw=0.9, alpha=0.8, label=label)
            a = run["anytime"]
            bx.plot([p["rollouts"] for p in a], [p["heldout_mean_px_error"] for p in a], "o-",
                    color=colour, lw=0.9, ms=3, alpha=0.8, label=label)
    for axis, ylabel in ((ax, "best training loss, px$^2$"), (bx, "held-out mean error, px")):
        axis.set_yscale("log")
        axis.set_xlabel("forward rollouts of the training batch")
        axis.set_ylabel(ylabel)
        axis.set_xlim(0, budget * 1.02)
        axis.legend(fontsize=8)
    ax.set_title("training")
    bx.set_title("held-out (failed member = image diagonal)")
    fig.suptitle("jdvs tune: equal budget, every seed")
    return fig


def budget_figure(cells: list, title: str, order: str = "loop_first") -> Figure:
    """jdvs budget's split of each cell's error (jdvs.budget.split, one
    table's cells) along the chain ``order``: per omega a panel, per
    controller a bar whose segments are the error each removed factor took
    away (px; below zero where removing it raised the error). The black tick
    is the faithful error; a cross marks a cell whose chain passes through a
    failed state, where that step's share is not defined and not drawn."""
    omegas = sorted({cl["omega"] for cl in cells})
    ctrls = list(dict.fromkeys(cl["controller"] for cl in cells))
    steps = [s["removed"] for s in cells[0]["chains"][order]]
    # tab20's dark shades first, then its light ones: neighbours in the chain differ in hue
    palette = matplotlib.colormaps["tab20"].colors
    colours = [palette[i] for i in list(range(0, 20, 2)) + list(range(1, 20, 2))][:len(steps)]
    fig = Figure(figsize=(3.2 * len(omegas) + 2.5, 4.2))
    axes = np.atleast_1d(fig.subplots(1, len(omegas), sharey=True))
    by = {(cl["controller"], cl["omega"]): cl for cl in cells}
    for ax, w in zip(axes, omegas):
        for x, name in enumerate(ctrls):
            cl = by[(name, w)]
            up = down = 0.0
            broken = False
            for s, colour in zip(cl["chains"][order], colours):
                d = s["share"]
                if d is None:
                    broken = True
                    continue
                base = up if d >= 0 else down
                ax.bar(x, d, bottom=base, color=colour, width=0.7, edgecolor="none")
                if d >= 0:
                    up += d
                else:
                    down += d
            f = cl["faithful"]
            if f["status"] in ("ok", "singular"):
                ax.plot([x - 0.4, x + 0.4], [f["mean_px_error"]] * 2, color="k", lw=1.2)
            if broken or f["status"] not in ("ok", "singular"):
                ax.plot(x, 0, "x", color="k", ms=7, mew=1.5)
        ax.axhline(0, color="0.5", lw=0.6)
        ax.set_xticks(range(len(ctrls)), ctrls, rotation=60, fontsize=8)
        ax.set_title(f"omega = {w:g} rad/s", fontsize=9)
    axes[0].set_ylabel("share of the mean image error, px")
    handles = [Patch(color=c, label=s) for s, c in zip(steps, colours)]
    handles.append(Line2D([], [], color="k", lw=1.2, label="faithful error"))
    handles.append(Line2D([], [], color="k", marker="x", lw=0,
                                           label="chain passes a failure"))
    fig.legend(handles=handles, loc="center right", fontsize=8, frameon=False)
    fig.subplots_adjust(right=1 - 2.3 / fig.get_figwidth(), bottom=0.25)
    fig.suptitle(title)
    return fig
