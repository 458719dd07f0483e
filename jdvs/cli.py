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

    summary = reproduce(args.config, args.out, progress=not args.quiet)
    print(f"jdvs reproduce: {summary['members']} runs, {summary['compilations']} compilation(s), "
          f"{summary['wall_s']:.0f} s; wrote {len(summary['files']) + 1} files to {args.out}/")
    for name in ("table1.md", "table2.md"):
        path = os.path.join(args.out, name)
        if name in summary["files"]:
            with open(path, encoding="utf-8") as fh:
                print(fh.read().split("\n\nJoint-1")[0])
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jdvs", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="print the paper arm's dynamics at a pose")
    demo.add_argument("--q", type=float, nargs="+", default=[0.4, 1.0, -0.6], help="joint angles, rad")
    demo.set_defaults(func=_demo)
    rep = sub.add_parser("reproduce", help="the paper's Experiments 1 and 2: tables and figures")
    rep.add_argument("--config", default="configs/paper.toml", help="TOML config (default: %(default)s)")
    rep.add_argument("--out", default="results", help="output folder (default: %(default)s)")
    rep.add_argument("--quiet", action="store_true", help="no progress bar")
    rep.set_defaults(func=_reproduce)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"jdvs {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
