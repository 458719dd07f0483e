"""Figures (matplotlib, Agg backend): each function writes one PNG and returns its path."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jdvs import trajectories as tr  # noqa: E402
from jdvs.camera import Camera  # noqa: E402


def _save(fig, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)  # atomic: a reader sees the old or the new figure
    return path


def trajectories_figure(path: str, omega: float = 1.0, camera: Camera = Camera()) -> str:
    """The two paper paths in the image, and the speed and acceleration of the
    Experiment 2 path over one period (its corners are sharp but C2)."""
    paths = {"Experiment 1 (Eq. 28 circle)": tr.circle(omega),
             "Experiment 2 (rounded square)": tr.rounded_square(omega)}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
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
    return _save(fig, path)
