"""How much image error each non-ideality costs with the paper's gains.

One vmapped batch (one compilation): the default paper loop (1 kHz joint
loop, 200 Hz camera, 1 frame latency, finite-difference image velocity), M^-1
weight, circle at omega = 1 rad/s, 20 s, each non-ideality switched on alone
at a few sizes. Also prints the steady-state sensitivity |L_J M^-1|/K_P at
the start pose (px per N m of unmodelled joint torque). Writes
results/sensitivity.json.  Usage: python benchmarks/sensitivity.py
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import config, sweep
from jdvs import dynamics as dyn
from jdvs import image_jacobian as ij
from jdvs import metrics as met
from jdvs import realism as rl
from jdvs.cpu import configure_cpu

configure_cpu()  # jdvs's XLA CPU flags, as the jdvs command sets them


def main() -> None:
    c = config.load("configs/paper.toml")
    c = config.replace(c, "run", duration=20.0, omegas=[1.0], trajectories=["circle"],
                       controllers=["M^-1"])
    c = config.replace(c, "realism", pixel_noise_std=0.0, depth_scale=1.0)
    base = sweep.build(c)
    n = base.model.n
    ideal = rl.Realism.ideal(n)
    cases = [("none", ideal, None)]
    for s in (0.2, 0.5, 1.0):
        cases.append((f"pixel noise {s} px", ideal.replace(pixel_noise_std=jnp.asarray(s)), None))
    for d in (1.02, 1.05, 1.2):
        cases.append((f"depth scale {d}", ideal.replace(depth_scale=jnp.asarray(d)), None))
    for b in (0.0002, 0.002, 0.02):
        cases.append((f"viscous friction {b} N m s/rad", ideal.replace(
            friction_viscous=jnp.full(n, b)), None))
    for f in (0.0005, 0.005, 0.05):
        cases.append((f"Coulomb friction {f} N m", ideal.replace(
            friction_coulomb=jnp.full(n, f)), None))
    for r in (0.001, 0.01, 0.05):
        cases.append((f"mass/inertia/armature error {r:.1%}", ideal,
                      rl.perturbed_robot(base.model, jax.random.PRNGKey(1), mass_rel=r,
                                         inertia_rel=r, armature_rel=r)))
    for tm in (8.0, 6.5):
        cases.append((f"tau_max {tm} N m (joint 1; gravity ~6.2)", ideal.replace(
            tau_max=jnp.asarray([tm, 12.0, 4.0])), None))
    k = len(cases)
    take = lambda tree: jax.tree.map(lambda x: jnp.repeat(x[:1], k, axis=0), tree)
    plants = jax.tree.map(lambda *x: jnp.stack(x), *[p if p is not None else base.model
                                                     for _, _, p in cases])
    realisms = jax.tree.map(lambda *x: jnp.stack(x), *[r for _, r, _ in cases])
    fn, _ = sweep.batched_rollout(base.settings, 1)
    t0 = time.perf_counter()
    _, m = fn(plants, base.model, base.camera, take(base.params), take(base.scenario), realisms)
    m = jax.block_until_ready(m)
    wall = time.perf_counter() - t0
    q0 = base.scenario.q0[0]
    L = ij.image_jacobian(base.model, base.camera, q0, base.scenario.targets[0])
    S = np.asarray(L @ jnp.linalg.inv(dyn.mass_matrix(base.model, q0)))
    out = dict(
        setting="paper loop, M^-1, circle omega = 1 rad/s, 20 s",
        steady_px_per_Nm=(np.linalg.norm(S, axis=0) / c.controller.K_P).tolist(),
        cases=[dict(case=name, mean_px_error=float(m.mean_px_error[i]),
                    max_px_error=float(m.max_px_error[i]), status=met.status_name(m.status[i]))
               for i, (name, _, _) in enumerate(cases)],
        wall_s=wall)
    print(json.dumps(out, indent=1))
    sweep.write_json("results/sensitivity.json", out)


if __name__ == "__main__":
    main()
