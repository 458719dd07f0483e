"""Command line: ``jdvs <command>``. User errors exit with code 2 and one line."""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np


def _demo(args) -> int:
    import jax.numpy as jnp

    import jdvs
    from jdvs import dynamics as dyn

    robot = jdvs.robots.paper_3r()
    q = jnp.asarray(args.q, dtype=jnp.float64)
    qd = jnp.zeros(robot.n)
    if q.shape != (robot.n,):
        raise ValueError(f"--q: expected {robot.n} joint angles, got {q.shape[0]}")
    np.set_printoptions(precision=4, suppress=True)
    print(f"paper_3r at q = {np.asarray(q)} rad")
    print("mass matrix M (kg m^2):\n", np.asarray(dyn.mass_matrix(robot, q)))
    print("gravity torque G (N m):", np.asarray(dyn.gravity_forces(robot, q)))
    print("camera pose T_world_camera:\n", np.asarray(dyn.camera_pose(robot, q)))
    print("camera-frame Jacobian (6 x 3):\n", np.asarray(dyn.jacobian(robot, q, "camera")))
    print("potential energy (J):", float(dyn.potential_energy(robot, q)),
          " kinetic energy at rest (J):", float(dyn.kinetic_energy(robot, q, qd)))
    return 0


def _reproduce(args) -> int:
    from jdvs.reproduce import reproduce

    summary = reproduce(args.config, args.out, progress=not args.quiet, devices=args.devices)
    print(f"jdvs reproduce: {summary['members']} runs, {summary['compilations']} compilation(s), "
          f"{summary['wall_s']:.0f} s; wrote {len(summary['files']) + 1} files to {args.out}/")
    for name in ("table1.md", "table2.md"):
        path = os.path.join(args.out, name)
        if name in summary["files"]:
            with open(path, encoding="utf-8") as fh:
                print(fh.read().split("\n\nJoint-1")[0])
    return 0


def _chaos(args) -> int:
    from jdvs.chaos_study import run_chaos, run_search

    if args.search:
        out = run_search(args.config, args.out, progress=not args.quiet, devices=args.devices)
        print(f"jdvs chaos --search: {len(out['rows'])} settings, {out['wall_s']:.0f} s; "
              f"{len(out['non_periodic'])} tracked with non-periodic joints; wrote search.json, "
              f"search.csv to {args.out}/")
        for r in out["non_periodic"]:
            print(f"  {r['controller']:8s} omega {r['omega']:g} {r['trajectory']:14s} scale "
                  f"{r['path_scale']:g} centre {r['path_centre']} k_Dr {r['k_Dr']:g}: residual "
                  f"{r['periodicity_residual']:.3g} rad, {r['mean_px_error']:.2f} px, "
                  f"subharmonic order {r['subharmonic_order']}")
        return 0

    out = run_chaos(args.config, args.out, progress=not args.quiet, devices=args.devices)
    s = out["setting"]
    print(f"jdvs chaos: {s['controller']} on {s['trajectory']} at omega = {s['omega']:g} rad/s, "
          f"{s['periods']} periods, {out['wall_s']:.0f} s; wrote chaos.json and "
          f"{len(out['files'])} figures to {args.out}/")
    for key in ("without_dfc", "with_dfc"):
        r = out[key]
        lyap = r.get("lyapunov_exponent")
        print(f"  {key:12s} lambda = {r['lambda']:<5g} residual {r['periodicity_residual']:.3g} rad, "
              f"Poincare spread {r['poincare_spread']:.3g} rad, mean error {r['mean_px_error']:.2f} px"
              + (f", lambda_1 {lyap:.3g} 1/s" if lyap is not None else "") + f" ({r['status']})")
    return 0


def _add_job_arguments(parser, config: str, out: str) -> None:
    """--config, --out, --quiet and --devices, the flags every job shares."""
    parser.add_argument("--config", default=config, help="TOML config (default: %(default)s)")
    parser.add_argument("--out", default=out, help="output folder (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress output")
    _add_devices(parser)


def _add_devices(parser) -> None:
    parser.add_argument("--devices", type=int, default=None,
                        help="JAX devices that share the batch (default: on CPU one host device "
                             "per core, on GPU all GPUs)")


def _usable_cores() -> int:
    """Cores this process may run on (affinity and cgroup-pinned sets respected)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _use_devices(n) -> None:
    """On CPU, n host devices (default: one per core), so that sweeps shard
    their members over all cores. JAX reads this when its backend starts: in
    a process that already ran JAX (a notebook, a test) an explicit n is an
    error and the default is left alone."""
    import jax

    if n is not None and n < 1:
        raise ValueError(f"--devices {n}: must be >= 1")
    try:
        jax.config.update("jax_num_cpu_devices", n or _usable_cores())
    except RuntimeError:
        if n is not None and n != jax.device_count():
            raise ValueError(f"--devices {n}: JAX already started with {jax.device_count()} "
                             f"device(s) in this process") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jdvs", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="print the paper arm's dynamics at a pose")
    demo.add_argument("--q", type=float, nargs="+", default=[0.4, 1.0, -0.6], help="joint angles, rad")
    demo.set_defaults(func=_demo)
    rep = sub.add_parser("reproduce", help="the paper's Experiments 1 and 2: tables and figures")
    _add_job_arguments(rep, "configs/paper.toml", "results")
    rep.set_defaults(func=_reproduce)
    cha = sub.add_parser("chaos", help="joint-motion periodicity without and with DFC",
                         description="Example: jdvs chaos --config configs/chaos.toml --out results/chaos")
    _add_job_arguments(cha, "configs/chaos.toml", "results/chaos")
    cha.add_argument("--search", action="store_true",
                     help="instead: the search over controllers, speeds, paths and damping")
    cha.set_defaults(func=_chaos)
    tun = sub.add_parser("tune", help="gradient-based tuning of gains, D, a and DFC through the loop",
                         description="Example: jdvs tune --config configs/tune.toml --out results/tune "
                                     "(then: jdvs reproduce --config results/tune/tuned.toml)")
    _add_job_arguments(tun, "configs/tune.toml", "results/tune")
    tun.add_argument("--resume", action="store_true",
                     help="continue from OUT/checkpoint.json (written every [tune] checkpoint_every steps)")
    tun.set_defaults(func=_tune)
    ben = sub.add_parser("bench", help="throughput, gradient cost and FLOPs against a NumPy loop",
                         description="Example: jdvs bench --quick --out results/bench")
    _add_job_arguments(ben, "configs/paper.toml", "results/bench")
    ben.add_argument("--quick", action="store_true", help="small batches and horizons (<= 2 min)")
    ben.set_defaults(func=_bench)
    return parser


def _tune(args) -> int:
    from jdvs.tune import run_tune

    try:
        s = run_tune(args.config, args.out, resume=args.resume, progress=not args.quiet,
                     devices=args.devices)
    except KeyboardInterrupt:
        print(f"jdvs tune: interrupted; continue with --resume (checkpoint in {args.out}/)",
              file=sys.stderr)
        return 130
    b, r, tu = s["baseline"], s["search_baseline"], s["tuned"]
    print(f"jdvs tune: {tu['iterations']} steps ({s['mode']} mode, {s['stopped']}), {s['wall_s']:.0f} s; "
          f"held-out mean error: start gains {b['heldout_mean_px_error']:.2f} px, random search "
          f"{r['heldout_mean_px_error']:.2f} px ({r['rollouts']} rollouts), tuned "
          f"{tu['heldout_mean_px_error']:.2f} px ({tu['rollouts']:.0f} rollouts); grad check "
          f"{s['grad_check']['max_rel_err']:.1e}; wrote summary.json and tuned.toml to {args.out}/")
    return 0


def _bench(args) -> int:
    from jdvs.bench import run_bench

    r = run_bench(args.config, args.out, quick=args.quick, devices=args.devices,
                  progress=not args.quiet)
    ra = r["ratios"]
    print(f"jdvs bench: best {ra['best_over_reference']:.0f}x the NumPy + Pinocchio loop "
          f"(batch {ra['best_batch']}), {ra['batch1_over_reference']:.1f}x at batch 1; "
          f"wrote {args.out}/bench.json in {r['wall_s']:.0f} s")
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _use_devices(getattr(args, "devices", None))
        return args.func(args)
    except ValueError as exc:
        print(f"jdvs {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
