"""How the digital loop departs from Eq. 18: mean image error (px) of the
ideal continuous loop vs sampled loops at the paper's 200 Hz camera.

Perfect model, no noise, M^-1 weight, paper gains, start on the path.
Writes results/loop_rates.json and prints it. Usage:
    python benchmarks/loop_rates.py [--duration 20]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import camera as cam
from jdvs import law as ctl
from jdvs import metrics as met
from jdvs import robots, sim
from jdvs import trajectories as tr
from jdvs.files import write_json
from jdvs.cpu import configure_cpu

configure_cpu()  # jdvs's XLA CPU flags, as the jdvs command sets them

HOME = (-0.5, 2.0, 1.0)
OMEGAS = (0.5, 1.0, 2.0)

CASES = {
    "continuous (Eq. 18)": dict(control="continuous", camera_every=1, camera_latency=0),
    "1 kHz ZOH, 1 kHz camera, no latency": dict(camera_every=1, camera_latency=0),
    "1 kHz ZOH, 1 kHz camera, no latency, hold prediction":
        dict(camera_every=1, camera_latency=0, hold_prediction=True),
    "1 kHz ZOH, 200 Hz camera, no latency": dict(camera_every=5, camera_latency=0),
    "1 kHz ZOH, 200 Hz camera, 1 frame latency (default)": dict(camera_every=5, camera_latency=1),
    "1 kHz ZOH, 200 Hz camera, 1 frame latency, hold prediction":
        dict(camera_every=5, camera_latency=1, hold_prediction=True),
    "1 kHz ZOH, 200 Hz camera, 1 frame latency, true image velocity":
        dict(camera_every=5, camera_latency=1, image_velocity="true"),
    "1 kHz ZOH, 200 Hz camera, 1 frame latency, error vs s_d(now)":
        dict(camera_every=5, camera_latency=1, error_timing="control"),
    "200 Hz ZOH (whole law at the camera rate), 1 frame latency":
        dict(camera_every=5, camera_latency=1, control_every=5),
    "0.5 ms ZOH, 200 Hz camera, 1 frame latency": dict(dt=5e-4, camera_every=10, camera_latency=1,
                                                       dfc_every=10, record_every=20),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--out", default="results/loop_rates.json")
    args = ap.parse_args()
    robot, camera = robots.paper_3r(), cam.Camera()
    params = ctl.stack_controllers([ctl.make_controller("M^-1", n=3, k_Dr=1.0)] * len(OMEGAS))
    scen = [sim.initial_scenario(robot, camera, tr.circle(w), jnp.asarray(HOME)) for w in OMEGAS]
    scen = jax.tree.map(lambda *x: jnp.stack(x), *scen)
    rows = []
    for name, kw in CASES.items():
        kw = dict(dict(duration=args.duration, manipulability=None, record_every=10), **kw)
        st = sim.SimSettings(**kw).validate()
        t0 = time.perf_counter()
        f = jax.jit(jax.vmap(lambda p, s: met.compute_metrics(
            sim.rollout(robot, robot, camera, p, s, st), s.path.period, 1)))
        m = jax.block_until_ready(f(params, scen))
        rows.append(dict(case=name, omegas=list(OMEGAS),
                         mean_px_error=[float(x) for x in np.asarray(m.mean_px_error)],
                         max_px_error=[float(x) for x in np.asarray(m.max_px_error)],
                         status=[met.status_name(s) for s in np.asarray(m.status)],
                         wall_s=time.perf_counter() - t0))
        print(json.dumps(rows[-1]), flush=True)
    write_json(args.out, dict(robot="paper_3r", controller="M^-1", home=HOME,
                              duration_s=args.duration, cases=rows))


if __name__ == "__main__":
    main()
