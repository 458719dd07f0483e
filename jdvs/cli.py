"""Command line: ``jdvs <command>`` (``jdvs --help``). Input errors (a bad
flag, a bad or misspelt config key, a bad URDF or resume file, a missing or
unwritable path: :class:`jdvs.errors.InputError` and ``OSError``) end with
one line on stderr and exit code 2; an interrupted ``jdvs tune`` exits 130.
Any other exception is a bug in jdvs and keeps its traceback."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile

import numpy as np

from jdvs import distributed
from jdvs.cpu import compilation_cache_dir
from jdvs.errors import InputError


def _demo(args) -> int:
    import jax.numpy as jnp

    import jdvs
    from jdvs import dynamics as dyn

    robot = jdvs.robots.paper_3r()
    q = jnp.asarray(args.q, dtype=jnp.float64)
    qd = jnp.zeros(robot.n)
    if q.shape != (robot.n,):
        raise InputError(f"--q: expected {robot.n} joint angles, got {q.shape[0]}")
    np.set_printoptions(precision=4, suppress=True)
    print(f"paper_3r at q = {np.asarray(q)} rad")
    print("mass matrix M (kg m^2):\n", np.asarray(dyn.mass_matrix(robot, q)))
    print("gravity torque G (N m):", np.asarray(dyn.gravity_forces(robot, q)))
    print("camera pose T_world_camera:\n", np.asarray(dyn.camera_pose(robot, q)))
    print("camera-frame Jacobian (6 x 3):\n", np.asarray(dyn.jacobian(robot, q, "camera")))
    print("potential energy (J):", float(dyn.potential_energy(robot, q)),
          " kinetic energy at rest (J):", float(dyn.kinetic_energy(robot, q, qd)))
    return 0


def _budget(args) -> int:
    from jdvs.budget import budget, resummarize

    if args.from_rows:
        s = resummarize(args.out)
    else:
        s = budget(_job_config(args), args.out, progress=not args.quiet, devices=args.devices,
                   source=args.config)
    end = s["image_end"]
    worst = "-" if end["max_mean_px_error_low"] is None else f"{end['max_mean_px_error_low']:.3g}"
    comps = "compilations not recorded" if s["compilations"] is None else f"{s['compilations']} compiled"
    print(f"jdvs budget: {len(s['variants'])} variants, {s['members']} runs in "
          f"{len(s['programs'])} programs ({comps}, {s['programs_run_s']:.0f} s running); "
          f"at the image end (Eq. 18's point) the largest mean error is {worst} px "
          f"at omega <= {end['low_omega']:g} ({end['ok']} of {end['cells']} cells tracked); "
          f"wrote {args.out}/budget.md")
    for claim in s.get("limit_claims_changed", []):
        print(f"  with a continuous last joint this claim changes: {claim}")
    return 0


def _score(args) -> int:
    from jdvs import scoring
    from jdvs.files import atomic_write, write_json

    for folder in args.folders:
        if ".json:" in folder:  # a variant of a jdvs budget run
            if not os.path.isfile(folder.split(".json:", 1)[0] + ".json"):
                raise InputError(f"{folder}: no such budget.json")
            continue
        for table in ("table1.json", "table2.json"):
            if not os.path.isfile(os.path.join(folder, table)):
                raise InputError(f"{folder}: no {table}; give folders written by jdvs reproduce "
                                 "(or DIR/budget.json:VARIANT)")
    try:
        summary = scoring.score_folders(args.folders)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    write_json(os.path.join(args.out, "hypotheses.json"), summary)
    atomic_write(os.path.join(args.out, "hypotheses.md"), scoring.markdown(summary))
    print(scoring.markdown(summary), end="")
    return 0


def _reproduce(args) -> int:
    from jdvs.reproduce import reproduce

    summary = reproduce(_job_config(args), args.out, progress=not args.quiet, devices=args.devices,
                        source=args.config)
    abl = summary["ablation_members"]
    print(f"jdvs reproduce: {summary['members']} runs" + (f" (+ {abl} without chaos compensation)"
                                                          if abl else "")
          + f", {summary['compilations']} compilation(s), {summary['wall_s']:.0f} s; wrote "
          f"{len(summary['files']) + 1} files to {args.out}/")
    if not distributed.is_writer():
        return 0  # process 0 wrote the files below
    for name in ("table1.md", "table2.md"):
        path = os.path.join(args.out, name)
        if name in summary["files"]:
            with open(path, encoding="utf-8") as fh:
                print(fh.read().split("\n\nJoint-1")[0])
    with open(os.path.join(args.out, "claims.json"), encoding="utf-8") as fh:
        for claim in json.load(fh):
            print(f"{claim['claim']}: {claim['verdict']} (paper: {claim['paper_verdict']})")
    return 0


def _sweep(args) -> int:
    from jdvs.sweep import ideal_check_config, run_sweep

    c = _job_config(args)
    if args.ideal:
        c = ideal_check_config(c)
    s = run_sweep(c, args.out, progress=not args.quiet, devices=args.devices, source=args.config,
                  resume=args.resume)
    t = s["task"]
    print(f"jdvs sweep: {t['robot']}, {t['joints']} joints, {t['points']} point(s), redundancy "
          f"{t['redundancy']}: {s['members']} runs, {s['compilations']} compilation(s), "
          f"{s['wall_s']:.0f} s; wrote {len(s['files'])} files to {args.out}/")
    if not distributed.is_writer():
        return 0  # process 0 wrote sweep.md
    with open(os.path.join(args.out, "sweep.md"), encoding="utf-8") as fh:
        print(fh.read())
    return 0


def _chaos(args) -> int:
    from jdvs.chaos_study import run_chaos, run_search

    if args.search:
        out = run_search(_job_config(args), args.out, progress=not args.quiet, devices=args.devices)
        print(f"jdvs chaos --search: {len(out['rows'])} settings, {out['wall_s']:.0f} s; "
              f"{len(out['non_periodic'])} tracked with non-periodic joints; wrote search.json, "
              f"search.csv to {args.out}/")
        for r in out["non_periodic"]:
            print(f"  {r['controller']:8s} omega {r['omega']:g} {r['trajectory']:14s} scale "
                  f"{r['path_scale']:g} centre {r['path_centre']} k_Dr {r['k_Dr']:g}: residual "
                  f"{r['periodicity_residual']:.3g} rad, {r['mean_px_error']:.2f} px, "
                  f"subharmonic order {r['subharmonic_order']}")
        return 0

    out = run_chaos(_job_config(args), args.out, progress=not args.quiet, devices=args.devices)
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
    """The flags every job shares: --config, --out, --seed, --dtype, --devices, --quiet."""
    parser.add_argument("--config", default=config, help=CONFIG_HELP)
    parser.add_argument("--out", default=out, help="output folder (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=None,
                        help="first noise / model-mismatch seed (overrides [run] seed)")
    parser.add_argument("--dtype", choices=("float64", "float32"), default=None,
                        help="simulation precision (overrides [run] dtype; float32 is the measured "
                             "speed mode)")
    _add_devices(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress output")


CONFIG_HELP = ("TOML config file, or the name of a config shipped with jdvs (jdvs config --list) "
               "(default: %(default)s)")


def _job_config(args):
    """The --config file loaded, with --seed / --dtype applied (validated like
    the file; a bad one fails here with its one-line message naming the flag)."""
    from jdvs import config as cfgmod

    c = cfgmod.load(args.config)
    return _with_flags(c, {"seed": ("--seed", args.seed), "dtype": ("--dtype", args.dtype)})


def _with_flags(c, flags: dict, check=None):
    """The config with [run] keys set from command-line flags ``{key: (flag,
    value)}`` (None: not given), each validated as the file's key would be
    (and by ``check(config)``, if given); an error names the flag."""
    from jdvs import config as cfgmod

    for key, (flag, value) in flags.items():
        if value is None:
            continue
        try:
            c = cfgmod.replace(c, "run", **{key: value})
            if check is not None:
                check(c)
        except cfgmod.ConfigError as exc:
            reason = str(exc).split(": ", 1)[-1]
            shown = value[0] if isinstance(value, (list, tuple)) and len(value) == 1 else value
            raise cfgmod.ConfigError(f"{flag} {shown}: {reason} (it sets [run] {key})") from None
    return c


def _check_out(path: str) -> None:
    """--out must be a folder that exists or can be made: checked before any
    simulation, so that a long run does not end in an OSError."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise InputError(f"--out {path}: is a file; give a folder (it is made if missing)")
    parent = os.path.abspath(path)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise InputError(f"--out {path}: {parent} is a file, so the folder cannot be made")
    if not os.access(parent, os.W_OK):
        raise InputError(f"--out {path}: {parent} is not writable; give another folder")


def _add_devices(parser) -> None:
    parser.add_argument("--devices", type=int, default=None,
                        help="JAX devices that share the batch (default: on CPU one host device "
                             "per core, on GPU all GPUs)")


def _add_distributed(parser) -> None:
    parser.add_argument("--distributed", action="store_true",
                        help="one of several processes (jax.distributed): from a SLURM or Open MPI "
                             "allocation, or JDVS_COORDINATOR=host:port, JDVS_NUM_PROCESSES, "
                             "JDVS_PROCESS_ID; process 0 writes OUT")


def _start_distributed() -> None:
    """``--distributed``: join the other processes; all but process 0 compute silently."""
    distributed.initialize()
    if not distributed.is_writer():
        sys.stdout = open(os.devnull, "w")


def _use_devices(n) -> None:
    """jdvs's XLA CPU flags and, on CPU, n host devices (default: one per
    core), so that sweeps shard their members over all cores
    (:func:`jdvs.configure_cpu`). In a process that already ran JAX (a
    notebook, a test) an explicit n that differs from the running count is an
    error, and the defaults are left alone."""
    import jax

    from jdvs.cpu import backend_started, configure_cpu

    if n is not None and not 1 <= n <= MAX_DEVICES:
        raise InputError(f"--devices {n}: must be in 1 .. {MAX_DEVICES}")
    if not backend_started():
        configure_cpu(devices=n or 0)
    elif n is not None and n != jax.device_count():
        raise InputError(f"--devices {n}: JAX already started with {jax.device_count()} "
                         f"device(s) in this process")


MAX_DEVICES = 1024  # host devices jdvs may ask XLA for (each holds its own buffers)


class _Parser(argparse.ArgumentParser):
    """Usage mistakes end with one line (and exit code 2), as config errors do."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


_EXAMPLES = {
    "run": "jdvs run --config configs/paper.toml --controller DM^-2 --omega 1 --duration 10 "
           "--out results/run",
    "reproduce": "jdvs reproduce --config configs/paper.toml --out results",
    "sweep": "jdvs sweep --config configs/panda.toml --out results/examples/panda",
    "chaos": "jdvs chaos --config configs/chaos.toml --out results/chaos",
    "tune": "jdvs tune --config configs/tune.toml --out results/tune "
            "(then: jdvs reproduce --config results/tune/tuned.toml --out results/tuned)",
    "budget": "jdvs budget --config configs/paper.toml --out results/budget",
    "score": "jdvs score results results/geared results/horizontal --out results/hypotheses",
    "bench": "jdvs bench --quick --out results/bench",
    "config": "jdvs config --config configs/paper.toml   (or: jdvs config --reference)",
    "demo": "jdvs demo --q 0.4 1.0 -0.6",
}


def _command(sub, name: str, help: str):
    return sub.add_parser(name, help=help, description=f"{help}.\n\nExample: {_EXAMPLES[name]}",
                          formatter_class=argparse.RawDescriptionHelpFormatter)


def build_parser() -> argparse.ArgumentParser:
    """The ``jdvs`` argument parser: one subcommand per job, each with an example in its help."""
    parser = _Parser(prog="jdvs", formatter_class=argparse.RawDescriptionHelpFormatter,
                     description="jdvs: direct visual servoing of redundant arms, simulated in JAX.",
                     epilog="Examples:\n" + "\n".join(f"  {e}" for e in _EXAMPLES.values())
                     + "\n\nEach command's own help: jdvs COMMAND --help")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = _command(sub, "run", "one simulation of a config: its trace (CSV), metrics and figures")
    _add_job_arguments(run, "paper", "results/run")
    run.add_argument("--controller", default=None,
                     help="controller name (default: the first of [run] controllers)")
    run.add_argument("--omega", type=float, default=None,
                     help="path speed, rad/s (default: the first of [run] omegas)")
    run.add_argument("--trajectory", default=None,
                     help="image path (default: the first of [run] trajectories)")
    run.add_argument("--duration", type=float, default=None, help="simulated time, s ([run] duration)")
    run.add_argument("--animate", action="store_true",
                     help="also write animation.gif: the arm and the camera's image side by side "
                          "(at most 120 frames, 10 per second)")
    run.set_defaults(func=_run)
    rep = _command(sub, "reproduce", "the paper's Experiments 1 and 2: tables and figures")
    _add_job_arguments(rep, "paper", "results")
    _add_distributed(rep)
    rep.set_defaults(func=_reproduce)
    swp = _command(sub, "sweep", "any config's sweep (any robot and target): tables and figures")
    _add_job_arguments(swp, "puma560", "results/sweep")
    swp.add_argument("--ideal", action="store_true",
                     help="instead: the config's ideal loop (no non-idealities, continuous law, "
                          "started on the path) for every weight over 5 s: Eq. 18 on this arm")
    swp.add_argument("--resume", action="store_true",
                     help="continue a killed sweep from OUT/manifest.json: finished chunks are kept")
    _add_distributed(swp)
    swp.set_defaults(func=_sweep)
    cha = _command(sub, "chaos", "joint-motion periodicity without and with DFC")
    _add_job_arguments(cha, "chaos", "results/chaos")
    cha.add_argument("--search", action="store_true",
                     help="instead: the search over controllers, speeds, paths and damping")
    _add_distributed(cha)
    cha.set_defaults(func=_chaos)
    tun = _command(sub, "tune", "gradient-based tuning of gains, D, a and DFC through the loop")
    _add_job_arguments(tun, "tune", "results/tune")
    tun.add_argument("--resume", action="store_true",
                     help="continue from OUT/checkpoint.json (written after each run of a method and seed)")
    _add_distributed(tun)
    tun.set_defaults(func=_tune)
    bud = _command(sub, "budget", "where each table cell's error comes from: every non-ideality "
                   "removed one at a time and cumulatively, and the claims under each joint-limit "
                   "assumption")
    _add_job_arguments(bud, "paper", "results/budget")
    bud.add_argument("--from-rows", action="store_true",
                     help="no simulation: rewrite OUT's analysis, tables and figures from the rows "
                          "its budget.json holds (after a change to the analysis code)")
    bud.set_defaults(func=_budget)
    sco = _command(sub, "score", "arm hypotheses scored against the paper's tables by the stated "
                   "rules (jdvs.scoring), and the primary model they pick")
    sco.add_argument("folders", nargs="+", help="jdvs reproduce output folders, one per hypothesis, "
                     "or DIR/budget.json:VARIANT (one variant of a jdvs budget run)")
    sco.add_argument("--out", default="results/hypotheses", help="output folder (default: %(default)s)")
    sco.set_defaults(func=_score)
    ben = _command(sub, "bench", "throughput, gradient cost and FLOPs against a NumPy loop")
    _add_job_arguments(ben, "paper", "results/bench")
    ben.add_argument("--quick", action="store_true", help="small batches and horizons (<= 2 min)")
    ben.set_defaults(func=_bench)
    con = _command(sub, "config", "check a config and print it in full (every key, defaults filled in)")
    con.add_argument("--config", default="paper", help=CONFIG_HELP)
    con.add_argument("--changed", action="store_true", help="only the keys that differ from the defaults")
    con.add_argument("--reference", action="store_true",
                     help="instead: every key's default, allowed values and meaning (markdown)")
    con.add_argument("--list", action="store_true", help="instead: the names of the shipped configs")
    con.add_argument("--show", metavar="NAME", default=None,
                     help="instead: a shipped config's file as it is, comments included")
    con.set_defaults(func=_config)
    demo = _command(sub, "demo", "print the paper arm's dynamics at a pose")
    demo.add_argument("--q", type=float, nargs="+", default=[0.4, 1.0, -0.6], help="joint angles, rad")
    demo.set_defaults(func=_demo)
    return parser


def _run(args) -> int:
    from jdvs.batch import check_sweep
    from jdvs.run import one_member, run_job

    # the member is checked (names, ranges, flags) before any progress line or compilation;
    # each flag sets the first of its [run] list, which one_member then takes
    config = one_member(_with_flags(_job_config(args), {
        "controllers": ("--controller", None if args.controller is None else [args.controller]),
        "omegas": ("--omega", None if args.omega is None else [args.omega]),
        "trajectories": ("--trajectory", None if args.trajectory is None else [args.trajectory]),
        "duration": ("--duration", args.duration)}, check=check_sweep))
    check_sweep(config)  # a config whose first controller is ibvs, with no --controller
    if not args.quiet:
        print("  run: compiling and simulating (one member) ...", file=sys.stderr, flush=True)
    s = run_job(config, args.out, animate=args.animate)
    m, r = s["member"], s["metrics"]
    print(f"jdvs run: {m['controller']} on {m['trajectory']} at omega = {m['omega']:g} rad/s, seed "
          f"{m['seed']}: mean image error {r['mean_px_error']:.3g} px (max {r['max_px_error']:.3g}), "
          f"RMS torque {', '.join(f'{r[k]:.3g}' for k in r if k.startswith('rms_torque_'))} N m, "
          f"status {r['status']}; {s['wall_s']:.0f} s; wrote {', '.join(s['files'])} and "
          f"summary.json to {args.out}/")
    return 0


def _config(args) -> int:
    from jdvs import config as cfgmod

    if args.reference:
        print(cfgmod.describe(markdown=True), end="")
        return 0
    shipped = cfgmod.shipped_configs()
    if args.list:
        print("\n".join(f"{name:18s} {path}" for name, path in shipped.items()))
        return 0
    if args.show is not None:
        name = args.show.removesuffix(".toml")
        if name not in shipped:
            raise InputError(f"--show {args.show}: not a shipped config; those are {', '.join(shipped)}")
        with open(shipped[name], encoding="utf-8") as fh:
            print(fh.read(), end="")
        return 0
    path = cfgmod.locate(args.config)
    # a URDF path is printed relative to the config's folder: the text is valid saved beside it
    print(cfgmod.dumps(cfgmod.load(path), only_changed=args.changed,
                       where=os.path.dirname(os.path.abspath(path))), end="")
    return 0


def _tune(args) -> int:
    from jdvs.tune import run_tune

    try:
        s = run_tune(_job_config(args), args.out, resume=args.resume, progress=not args.quiet,
                     source=args.config,
                     devices=args.devices)
    except KeyboardInterrupt:
        print(f"jdvs tune: interrupted; continue with --resume (checkpoint in {args.out}/)",
              file=sys.stderr)
        return 130
    b, tu, bl = s["baseline"], s["tuned"], s["baselines"]
    med = lambda e: f"{e['heldout_mean_px_error']:.3g} px"
    print(f"jdvs tune: {s['method']}, budget {s['budget']} rollouts per run, {s['wall_s']:.0f} s; "
          f"held-out mean error (median over seeds; a failed member counts "
          f"{s['heldout_failure_px']:.0f} px): start gains {med(b)}, "
          + ", ".join(f"{name} {med(e)}" for name, e in bl.items())
          + f", tuned {med(tu)}; tuned / best baseline {s['ratios']['tuned_over_best_baseline']:.2f}; "
          f"grad check {s['grad_check']['max_rel_err']:.1e}; wrote summary.json and tuned.toml "
          f"to {args.out}/")
    return 0


def _bench(args) -> int:
    from jdvs.bench import run_bench

    if args.seed is not None or args.dtype is not None:
        raise InputError("--seed / --dtype: jdvs bench times float64 and float32 side by side on "
                         "fixed members; leave them out")
    _job_config(args)  # checked here: a bad file ends with one line
    try:
        r = run_bench(args.config, args.out, quick=args.quick, devices=args.devices,
                      progress=not args.quiet)
    finally:
        if getattr(args, "bench_cache", None):
            shutil.rmtree(args.bench_cache, ignore_errors=True)
    ra = r["ratios"]
    cpp = r["compiled_reference"]
    against_cpp = (f"; against the C++ loop: {cpp['ratios']['best_over_cpp']:.2f}x at batch "
                   f"{cpp['ratios']['best_batch']} ({cpp['ratios']['threads']} threads), "
                   f"{cpp['ratios']['batch1_over_cpp_1thread']:.2f}x at batch 1 (1 thread)"
                   if cpp["available"] else f"; C++ loop skipped ({cpp['reason'].splitlines()[0]})")
    print(f"jdvs bench: best {ra['best_over_reference']:.0f}x the NumPy + Pinocchio loop "
          f"(batch {ra['best_batch']}), {ra['batch1_over_reference']:.1f}x at batch 1"
          f"{against_cpp}; wrote {args.out}/bench.json in {r['wall_s']:.0f} s")
    return 0


def main(argv=None) -> int:
    """Entry point of ``jdvs``; returns the exit code (0 done, 2 a user mistake, 130 interrupted tune)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if getattr(args, "out", None) is not None:
            _check_out(args.out)
        if args.command == "bench" and compilation_cache_dir() is not None:
            # cold compiles: the bench's own, empty cache (whose hits it reports), removed after
            os.environ["JDVS_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jdvs-bench-xla-")
            args.bench_cache = os.environ["JDVS_COMPILATION_CACHE_DIR"]
        _use_devices(getattr(args, "devices", None))
        if getattr(args, "distributed", False):
            _start_distributed()
            args.quiet = args.quiet or not distributed.is_writer()
        return args.func(args)
    except (InputError, OSError) as exc:  # ConfigError is an InputError; OSError: a path
        print(f"jdvs {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2


def _one_line(exc: BaseException) -> str:
    """An input error's message on one line (an OSError without text: its class)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 2000 else text[:1997] + "..."


if __name__ == "__main__":
    sys.exit(main())
