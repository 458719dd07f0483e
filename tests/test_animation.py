"""The arm-and-image animation (jdvs.plots.arm_and_image_animation, ``jdvs
run --animate``): the GIF has the frames and the pixel size asked for, each
frame draws the trace's own state (the feature s, the arm's forward
kinematics), a failed member keeps its last finite state and says when it
failed, and ``jdvs run --animate`` writes animation.gif (and only with the flag)."""

import io
import json
import os

import numpy as np
import pytest
from PIL import Image

import jdvs
from jdvs import config as cfgmod
from jdvs import dynamics, plots
from jdvs.cli import main
from jdvs.metrics import STATUSES

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, "configs/paper.toml")
PLANE = (0, 2)  # the paper arm moves in the world x-z plane, the animation's default
# the paper's loop for 1 s with semi-implicit Euler (a cheap compile: what is tested is the
# drawing) and its metrics from t = 0 (paper.toml skips 2 periods, longer than the run)
SHORT = cfgmod.replace(cfgmod.load(PAPER), "run", integrator="semi_implicit_euler",
                       transient_periods=0.0, duration=1.0)
MEMBER = dict(controller="DM^-2", omega=2.0)


@pytest.fixture(scope="module")
def member():
    return jdvs.simulate(SHORT, **MEMBER)


def _frames(member, trace=None, frames=12, trail=0.3):
    trace = member.trace._asdict() if trace is None else trace
    return plots.arm_and_image_frames(member.model, member.camera, trace, "test", frames=frames,
                                      trail=trail)


def _camera_in_plane(member, q):
    """The camera frame's origin (m) in the drawn plane, from the dynamics' own kinematics."""
    return np.asarray(dynamics.camera_pose(member.model, q))[list(PLANE), 3]


def _point(artist):
    """The (x, y) a one-point artist draws."""
    return np.ravel(artist.get_data())


def _arm_end(artist):
    """The last point of the arm's polyline (the camera), and the polyline's length."""
    x, y = artist.get_data()
    return np.array([x[-1], y[-1]]), len(x)


def _save_gif(member, trace, path, frames, fps=5):
    anim = plots.arm_and_image_animation(member.model, member.camera, trace, "test", frames=frames,
                                         fps=fps)
    plots.save_animation(anim, str(path))
    return Image.open(path)


def test_gif_has_the_frames_and_pixel_size_asked_for(member, tmp_path):
    trace = member.trace._asdict()
    assert len(trace["t"]) == 50  # 1 s at record_dt 0.02 s
    gif = _save_gif(member, trace, tmp_path / "a.gif", frames=12)
    fig = _frames(member).figure
    assert gif.format == "GIF" and gif.n_frames == 12
    assert gif.size == tuple(np.round(fig.get_size_inches() * fig.dpi).astype(int))
    assert gif.info["duration"] == 200  # ms per frame at 5 fps
    assert os.listdir(tmp_path) == ["a.gif"]  # no temporary file left beside it
    # a trace shorter than the frames asked for: one frame per sample
    short = {k: v[:7] for k, v in trace.items()}
    assert _save_gif(member, short, tmp_path / "b.gif", frames=50).n_frames == 7


def test_frame_samples_are_even_and_end_at_the_last_sample():
    s = plots.animation_frame_samples(751, 120)
    assert len(s) == 120 and s[0] == 0 and s[-1] == 750 and np.all(np.diff(s) >= 6)
    assert list(plots.animation_frame_samples(5, 120)) == [0, 1, 2, 3, 4]


def test_frames_draw_the_traces_state(member):
    tr = member.trace
    scene = _frames(member)
    for k in (5, len(scene.samples) - 1):  # a middle frame and the last one
        i = scene.samples[k]
        scene.draw(k)
        a = scene.artists
        np.testing.assert_allclose(_point(a["feature 1"]), tr.s[i, :2], rtol=0, atol=1e-9)
        np.testing.assert_allclose(_point(a["desired 1"]), tr.s_d[i, :2], rtol=0, atol=1e-9)
        end, points = _arm_end(a["arm"])
        np.testing.assert_allclose(end, _camera_in_plane(member, tr.q[i]), rtol=0, atol=1e-12)
        assert points == tr.q.shape[1] + 2  # base, the origins of links 1..n, camera
        assert a["time"].get_text() == f"camera image, t = {tr.t[i]:.2f} s"
        assert a["failure"].get_text() == ""
    assert scene.samples[-1] == len(tr.t) - 1
    # the trail ends at the drawn point and spans the last 0.3 s
    trail_u, _ = a["trail 1"].get_data()
    assert trail_u[-1] == tr.s[-1, 0]
    assert len(trail_u) == np.sum(tr.t >= tr.t[-1] - 0.3) < len(tr.t)


def test_failed_member_keeps_its_last_finite_state(member):
    tr = member.trace._asdict()
    k = 30
    failed = {n: np.array(v) for n, v in tr.items()}  # copies
    failed["failure"][k:] = STATUSES.index("diverged")
    failed["q"][k + 1:] = np.nan  # the state at the failed sample is frozen, after it NaN
    failed["s"][k + 1:] = np.nan
    scene = _frames(member, failed, frames=len(tr["t"]))
    scene.draw(len(scene.samples) - 1)
    a = scene.artists
    np.testing.assert_allclose(_point(a["feature 1"]), tr["s"][k, :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(_arm_end(a["arm"])[0], _camera_in_plane(member, tr["q"][k]),
                               rtol=0, atol=1e-12)
    assert a["failure"].get_text() == f"failed at t = {tr['t'][k]:.2f} s (diverged)"
    assert a["time"].get_text() == f"camera image, t = {tr['t'][-1]:.2f} s"
    scene.figure.savefig(io.BytesIO(), format="png")  # NaN samples draw without error
    scene.draw(k - 1)
    assert a["failure"].get_text() == ""
    # NaN without a failure status: the last finite sample before it, named as non-finite
    nan_only = dict(tr, q=failed["q"], s=failed["s"], failure=np.zeros(len(tr["t"]), int))
    scene = _frames(member, nan_only, frames=len(tr["t"]))
    scene.draw(len(scene.samples) - 1)
    note = f"failed at t = {tr['t'][k + 1]:.2f} s (non-finite state)"
    assert scene.artists["failure"].get_text() == note
    np.testing.assert_allclose(_point(scene.artists["feature 1"]), tr["s"][k, :2], rtol=0,
                               atol=1e-9)


def test_jdvs_run_animate_writes_the_gif(member, tmp_path, capsys):
    config = tmp_path / "short.toml"
    config.write_text(cfgmod.dumps(SHORT, only_changed=True))
    # the fixture's member (its compiled program, from the cache)
    flags = ["--config", str(config), "--controller", MEMBER["controller"], "--omega",
             str(MEMBER["omega"]), "--duration", "1", "--quiet"]
    out = tmp_path / "run"
    assert main(["run", *flags, "--animate", "--out", str(out)]) == 0
    gif = Image.open(out / "animation.gif")
    assert gif.format == "GIF" and gif.n_frames == 50  # 1 s at record_dt 0.02 s: < 120 frames
    assert gif.size == (630, 280) and os.path.getsize(out / "animation.gif") < 2e6
    assert "animation.gif" in json.loads((out / "summary.json").read_text())["files"]
    assert "animation.gif and summary.json" in capsys.readouterr().out
    assert not [f for f in os.listdir(out) if ".tmp" in f]
    # without the flag: no GIF
    plain = tmp_path / "plain"
    assert main(["run", *flags, "--out", str(plain)]) == 0
    assert not (plain / "animation.gif").exists()
    assert "animation.gif" not in json.loads((plain / "summary.json").read_text())["files"]
    with pytest.raises(SystemExit) as done:
        main(["run", "--help"])
    assert done.value.code == 0
    assert "--animate" in capsys.readouterr().out
