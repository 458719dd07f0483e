"""Mutation checks of the suite's own tests: each entry of MUTATIONS breaks the
code that one test guards and runs that test, which must fail.

Each mutation is applied in its own temporary copy of the checkout (the files
``git ls-files -co --exclude-standard`` lists, committed results included, as
they are in the working tree), never in the tree itself: the guarding test runs
there as ``python -m pytest -n 0 -x -p no:cacheprovider -p no:hypothesispytest
FILE -k SELECTION`` (hypothesis's plugin off: 1.5 s less at each start), with
the same interpreter, the copy as its working directory and first on
PYTHONPATH, so that the copy's jdvs is the one imported, not the editable
install's (the tests' own subprocesses inherit PYTHONPATH). A sanity step
checks ``jdvs.__file__`` in a copy before the mutations run. The copies are
made from one snapshot of the tree, taken at the start. Two mutations run at a
time (``--jobs N`` to change it), those guarded by the suite's longest test
files first (tests/conftest.py's SLOW_FIRST); the guarding tests share the
suite's persistent compilation cache (``$JDVS_TEST_CACHE_DIR``,
tests/conftest.py).

Usage: ``python tests/mutation_checks.py [--jobs N] [INDEX ...]`` (not
collected by pytest; CI runs it after the suite, .ci/run). It prints one line
per mutation as it ends (caught, NOT CAUGHT or ERROR; wall and CPU seconds,
the CPU seconds of the test's subprocesses included; pytest's count and cache
lines) and a final summary line (JSON), also when stopped by SIGTERM (CI's
``timeout``), with the entries that did not run. The exit status is 1 unless
every chosen entry is caught: a mutation not caught, a guarding test that
selects nothing or errors out (a fixture or collection error is no catch), or
an entry whose ``old`` text is no longer in its file (stale: mend it to the
code's present form, never drop it; the list only grows).

Pinocchio's check: ``python -c "import sys; sys.modules['pinocchio'] = None;
import pytest; sys.exit(pytest.main(['-n', '0', 'tests/test_urdf.py', '-k', 'pinocchio']))"``
must fail where jdvs[test] is installed."""
import argparse
import ast
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PY = sys.executable
JOBS = 2  # the CI machine's cores
TEST_TIMEOUT_S = 900  # one guarding test's limit
SKIP = (".git", ".venv", "__pycache__", ".pytest_cache", "build")  # when git is not there
# (what, file, old text, new text, guarding test file, -k selection)
MUTATIONS = [
    ("tuned.toml test: the 'tuned' row takes [controller] k_Pr, not [tuned]'s", "jdvs/batch.py",
     "                      k_Dr=tu.k_Dr, k_Pr=tu.k_Pr, alpha_r=tu.alpha_r, dfc_gain=tu.dfc_gain)",
     "                      k_Dr=tu.k_Dr, k_Pr=cr.k_Pr, alpha_r=tu.alpha_r, dfc_gain=tu.dfc_gain)",
     "tests/test_tune.py", "tuned_toml_loads_and_gives_the_tuned_controller"),
    ("smooth saturation test: a tanh at every torque (no knee)", "jdvs/realism.py",
     "        return jnp.where(finite & (size > knee), above, tau)",
     "        return jnp.where(finite, L * jnp.tanh(tau / L), tau)",
     "tests/test_realism.py", "smooth_saturation_is_exact_below_its_knee"),
    ("atomic_write test: it writes in place (no temporary file + rename)", "jdvs/files.py",
     '    tmp = f"{path}.tmp-{os.getpid()}"', '    tmp = path',
     "tests/test_reproduce.py", "old_file_whole_until_one_rename"),
    ("atomic_write test: the old file is emptied before the new data is written", "jdvs/files.py",
     '    with open(tmp, "wb" if binary else "w"', '    open(path, "w").close()\n    with open(tmp, "wb" if binary else "w"',
     "tests/test_reproduce.py", "old_file_whole_until_one_rename"),
    ("README quick start: pivot drops the last controller", "jdvs/tables.py",
     '        return Table([{index: k, **{h: row.get(h) for h in heads}} for k, row in out.items()])',
     '        return Table([{index: k, **{h: row.get(h) for h in heads}} for k, row in list(out.items())[:-1]])',
     "tests/test_readme.py", "promises and quickstart"),
    ("README camera block: back_project off by 1e-6 m", "jdvs/camera.py",
     "def back_project(", "def back_project_unused(",
     "tests/test_readme.py", "promises and camera"),
    ("chaos test: 'with DFC' picks the least periodic member", "jdvs/chaos_study.py",
     "    best = min(ok or range(1, len(rows)), key=residual)",
     "    best = max(ok or range(1, len(rows)), key=residual)",
     "tests/test_chaos_study.py", "documented_json"),
    ("metrics test: mean image error over count + 1 steps", "jdvs/metrics.py",
     "        mean_px_error=some(tot.err_sum / count),", "        mean_px_error=some(tot.err_sum / (count + 1)),",
     "tests/test_sim.py", "means_over_the_counted_steps"),
    ("scoring test: a failed cell scores its pre-failure error", "jdvs/scoring.py",
     '    return max(r["mean_px_error"], MIN_PX) if _tracked(r) else FAILED_PX',
     '    return max(r["mean_px_error"], MIN_PX)',
     "tests/test_scoring.py", "failed_cell"),
    ("budget split test: a chain step's share measured from the faithful loop, not the step before",
     "jdvs/budget.py",
     '                share = prev["mean_px_error"] - r["mean_px_error"] if _ok(r) and _ok(prev) else None',
     '                share = f["mean_px_error"] - r["mean_px_error"] if _ok(r) and _ok(prev) else None',
     "tests/test_budget.py", "split_of_a_sum"),
    ("budget end test: an end's largest error counts failed cells' pre-failure errors",
     "jdvs/budget.py",
     '    worst = lambda rs: max((r["mean_px_error"] for r in rs if _ok(r)), default=None)',
     '    worst = lambda rs: max((r["mean_px_error"] for r in rs if r["mean_px_error"] is not None), default=None)',
     "tests/test_budget.py", "end_counts_statuses"),
    ("budget resummarize test: rows are matched by variant name only",
     "jdvs/budget.py",
     '    stale = [v.name for v in variants(c) if removed.get(v.name) != v.removed]',
     '    stale = [v.name for v in variants(c) if v.name not in removed]',
     "tests/test_budget.py", "resummarized"),
    ("reproduce md test: md shows the RMS error as 'ours'", "jdvs/reproduce.py",
     "            ours = _num(r[\"mean_px_error\"], \".2f\")", "            ours = _num(r[\"rms_px_error\"], \".2f\")",
     "tests/test_reproduce.py", "table_cells_from_hand_made_rows"),
    ("image-Jacobian test: the bias depends on the link masses", "jdvs/image_jacobian.py",
     "    return Ls @ J, Ls_rate @ xi + Ls @ xi_rate",
     "    return Ls @ J, Ls_rate @ xi + Ls @ xi_rate + 1e-9 * jnp.sum(robot.mass)",
     "tests/test_image_jacobian.py", "test_jit_vmap_grad_multi_point"),
    ("URDF triangle test: the triangle inequality is not checked", "jdvs/validate.py",
     "    if check_triangle and eig[0] + eig[1] < eig[2] - tol:", "    if False:",
     "tests/test_urdf.py", "check_triangle_off"),
    ("XLA flags test: import jdvs sets XLA_FLAGS again", "jdvs/__init__.py",
     "import jax\n", "import os\nos.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') + ' --xla_cpu_multi_thread_eigen=false').strip()\nimport jax\n",
     "tests/test_api.py", "xla_flags_alone"),
    ("law task test: the law's reference acceleration has 0.98 K_D", "jdvs/law.py",
     "    s_r_dd = inp.sdd_desired + params.K_D * inp.e_dot + params.K_P * inp.e",
     "    s_r_dd = inp.sdd_desired + 0.98 * params.K_D * inp.e_dot + params.K_P * inp.e",
     "tests/test_law.py", "dfc_as_printed_disturbs_the_task"),
    ("singular-A test: the damping schedule is differentiated (no stop_gradient)", "jdvs/optimal.py",
     "    r, s_max = smallmat.singular_value_ratio(jax.lax.stop_gradient(B))",
     "    r, s_max = smallmat.singular_value_ratio(B)",
     "tests/test_optimal.py", "singular_A"),
    ("Cholesky gradient test: L = chol(M) held constant in M", "jdvs/optimal.py",
     "    L = smallmat.cholesky(M)\n", "    L = smallmat.cholesky(jax.lax.stop_gradient(M))\n",
     "tests/test_optimal.py", "cholesky_factor_gradient"),
    ("M^p test: d M^p / dp 0.1 % off in the weight's power", "jdvs/optimal.py",
     "    d_eig = G * dM_eig + jnp.diag(lam_p * log_lam * dp)",
     "    d_eig = G * dM_eig + jnp.diag(1.001 * lam_p * log_lam * dp)",
     "tests/test_optimal.py", "spd_power_value_and_gradient"),
    ("camera test: back_project off by 1e-6 m", "jdvs/camera.py",
     "def back_project(", "def back_project_unused(",
     "tests/test_camera.py", "back_projection_gives_the_generated_points"),
    ("kernel in-place test: an in-memory array's older version may be read", "jdvs/kernel.py",
     "        if self.version != self.clock[0]:", "        if False:",
     "tests/test_kernel.py", "in_memory_carry_array"),
    ("kernel eigh test: the vectors are not sorted with their values", "jdvs/kernel.py",
     "        for (int r = 0; r < n; ++r) { x = v[r * n + i]; v[r * n + i] = v[r * n + k]; v[r * n + k] = x; }",
     "        ;", "tests/test_kernel.py", "eigh_by_jacobi"),
    ("kernel reverse-mode test: a window's cotangent is subtracted from the ring buffer's",
     "jdvs/kernel.py",
     '                self.line(f"L LN({x.name}[LN({pos.name})]) += LN({val.name});")',
     '                self.line(f"L LN({x.name}[LN({pos.name})]) -= LN({val.name});")',
     "tests/test_kernel.py", "reverse_mode_through_the_kernel"),
    ("kernel index test: the entry's key leaves the lanes out (a 4-lane build serves 8 lanes)",
     "jdvs/kernel.py",
     "    what = repr((code_version(), jax.__version__, _toolchain(), settings, layout, lanes, MEM_MIN,",
     "    what = repr((code_version(), jax.__version__, _toolchain(), settings, layout, MEM_MIN,",
     "tests/test_kernel.py", "later_process_finds_the_built_kernel"),
    ("DFC buffer test: a short run's buffer holds half its pushes (reads wrap round)", "jdvs/sim.py",
     "    return max(min(longest, pushes), 2)", "    return max(min(longest, pushes // 2), 2)",
     "tests/test_sim.py", "shorter_than_its_longest_delay"),
]


_RUNNING = set()  # the guarding tests' processes, ended if this script is stopped


def checkout_files() -> list:
    """The checkout's files as a clone of the working tree has them: tracked and
    untracked-but-not-ignored, deleted ones left out."""
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                             check=True, capture_output=True, text=True).stdout.split("\0")
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: all but SKIP
        out = []
        for folder, dirs, names in os.walk(ROOT):
            dirs[:] = [d for d in dirs if d not in SKIP and not d.endswith(".egg-info")]
            out += [os.path.relpath(os.path.join(folder, n), ROOT) for n in names]
    # a link counts as a file (jdvs/configs links to configs/: the shipped configs by name)
    return [rel for rel in out if rel and (os.path.isfile(os.path.join(ROOT, rel))
                                           or os.path.islink(os.path.join(ROOT, rel)))]


def snapshot(dest: str) -> None:
    """The checkout's files copied to dest, once: the mutations' copies are made
    from it, so that edits to the tree while the checks run do not reach them."""
    for rel in checkout_files():
        os.makedirs(os.path.join(dest, os.path.dirname(rel)), exist_ok=True)
        src = os.path.join(ROOT, rel)
        try:
            if os.path.islink(src):  # a link stays a link (copytree keeps it: symlinks=True)
                os.symlink(os.readlink(src), os.path.join(dest, rel))
            else:
                shutil.copy2(src, os.path.join(dest, rel))
        except FileNotFoundError:  # removed since it was listed (a run writing results/)
            pass


def mutated(text: str, old: str, new: str) -> str:
    """text with the entry's old text replaced by its new one (once)."""
    if "back_project_unused" in new:  # shift the back-projected point instead of renaming
        return text.replace("def back_project(", "def _back_project_exact(", 1) + (
            "\n\ndef back_project(*a, **k):\n    return _back_project_exact(*a, **k) + 1e-6\n")
    return text.replace(old, new, 1)


def stale_entries(chosen: list, base: str) -> list:
    """The chosen entries whose old text is not in their file (in the snapshot)."""
    out = []
    for k in chosen:
        what, path, old = MUTATIONS[k][:3]
        full = os.path.join(base, path)
        if not os.path.isfile(full) or old not in open(full, encoding="utf-8").read():
            out.append(k)
            print(f"[{k}] STALE: {what}: its old text is not in {path}", flush=True)
    return out


def copy_env(copy: str) -> dict:
    """This environment with the copy first on PYTHONPATH; the compilation cache
    (JDVS_TEST_CACHE_DIR) is the suite's. JDVS_TEST_PROFILE is dropped: a
    guarding run would overwrite the suite's profile with its own."""
    env = {k: v for k, v in os.environ.items() if k != "JDVS_TEST_PROFILE"}
    rest = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join([copy] + rest)  # the copy's jdvs for the tests' subprocesses too
    return env


def run(cmd: list, copy: str) -> tuple:
    """(exit status, output, CPU seconds of the process and the subprocesses it
    waited for) of cmd run in the copy; killed after TEST_TIMEOUT_S."""
    proc = subprocess.Popen(cmd, cwd=copy, env=copy_env(copy), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    _RUNNING.add(proc)
    t0 = time.time()
    timer = threading.Timer(TEST_TIMEOUT_S, proc.kill)
    timer.start()
    try:
        out = proc.stdout.read()
        _, status, usage = os.wait4(proc.pid, 0)  # wait() with the CPU time
        proc.returncode = os.waitstatus_to_exitcode(status)
    finally:
        timer.cancel()
        _RUNNING.discard(proc)
        proc.stdout.close()
    if proc.returncode == -signal.SIGKILL and time.time() - t0 >= TEST_TIMEOUT_S:
        out += f"\n(killed after {TEST_TIMEOUT_S} s)"
    return proc.returncode, out, usage.ru_utime + usage.ru_stime


def sanity(base: str, tmp: str) -> str:
    """'' if a process started as the guarding tests are imports the copy's jdvs,
    else what it imported."""
    copy = shutil.copytree(base, os.path.join(tmp, "sanity"), symlinks=True)
    status, out, _ = run([PY, "-c", "import jdvs, os; print(os.path.realpath(jdvs.__file__))"], copy)
    got = (out.strip().splitlines() or [""])[-1]
    inside = status == 0 and got.startswith(os.path.realpath(copy) + os.sep)
    return "" if inside else got or out[-500:] or f"exit {status}"


def check(k: int, base: str, tmp: str) -> dict:
    """Mutation k in a copy of its own, and its guarding test run there."""
    try:
        return _check(k, base, tmp)
    except Exception as exc:  # reported as an error, not a crash of the other checks
        return {"index": k, "what": MUTATIONS[k][0], "verdict": f"ERROR ({type(exc).__name__})",
                "seconds": 0.0, "cpu_s": 0.0, "detail": str(exc)}


def _check(k: int, base: str, tmp: str) -> dict:
    what, path, old, new, test, sel = MUTATIONS[k]
    t0 = time.time()
    copy = shutil.copytree(base, os.path.join(tmp, f"m{k}"), symlinks=True)
    full = os.path.join(copy, path)
    with open(full, encoding="utf-8") as fh:
        text = fh.read()
    with open(full, "w", encoding="utf-8") as fh:
        fh.write(mutated(text, old, new))
    cmd = [PY, "-m", "pytest", "-n", "0", "-x", "-r", "fE", "-p", "no:cacheprovider",
           "-p", "no:randomly", "-p", "no:hypothesispytest", test] + (["-k", sel] if sel else [])
    status, out, cpu = run(cmd, copy)
    shutil.rmtree(copy, ignore_errors=True)
    out = out.splitlines()
    failed = [line for line in out if line.startswith("FAILED ")]
    if status == 1 and failed and not any(line.startswith("ERROR ") for line in out):
        verdict = "caught"  # a test failed (an error in a fixture or at collection is no catch)
    else:  # 0: the test passed; 5: it selected nothing; else an error (1 with errors, 2, 3, 4, killed)
        verdict = "NOT CAUGHT" if status == 0 else f"ERROR (exit {status})"
    # pytest's count line and the suite's cache line (tests/conftest.py), else the output's end
    stats = [line.strip("= ") for line in out if re.search(r"(\d+ \w+|no tests ran) in [\d.]+s", line)]
    cache = [m.group(1) for line in out for m in [re.search(r"cache: (\d+ hits of \d+)", line)] if m]
    detail = "; ".join(stats[-1:] + [f"{c} compilations from the cache" for c in cache[-1:]])
    if verdict.startswith("ERROR") or not stats:
        detail += "\n" + "\n".join(out[-25:])
    return {"index": k, "what": what, "verdict": verdict, "seconds": time.time() - t0,
            "cpu_s": cpu, "detail": detail}


def _stop(signum, frame):
    raise SystemExit(128 + signum)  # (timeout's SIGTERM) the finally blocks end the tests


def report(r: dict, summary: dict) -> None:
    print(f"[{r['index']}] {r['verdict']}, {r['seconds']:.1f} s ({r['cpu_s']:.0f} CPU s): {r['what']}"
          f" ({r['detail']})", flush=True)
    if r["verdict"] == "caught":
        summary["caught"].append(r["index"])
    else:
        summary["not_caught" if r["verdict"] == "NOT CAUGHT" else "errors"].append(r["index"])


def longest_first(chosen: list) -> list:
    """The entries in the order of their test files in tests/conftest.py's
    SLOW_FIRST (the suite's longest files first; the others after, in list
    order), so that the long guarding tests do not come last."""
    try:
        with open(os.path.join(ROOT, "tests", "conftest.py"), encoding="utf-8") as fh:
            tree = ast.parse(fh.read())
        slow = next(ast.literal_eval(n.value) for n in tree.body if isinstance(n, ast.Assign)
                    and any(getattr(t, "id", "") == "SLOW_FIRST" for t in n.targets))
    except (OSError, SyntaxError, ValueError, StopIteration):
        slow = ()
    rank = {f"tests/{name}.py": i for i, name in enumerate(slow)}
    return sorted(chosen, key=lambda k: rank.get(MUTATIONS[k][4], len(rank)))


def run_all(chosen: list, jobs: int, summary: dict) -> None:
    """The chosen mutations, jobs at a time, each reported as it ends."""
    with tempfile.TemporaryDirectory(prefix="jdvs-mutations-") as tmp:
        base = os.path.join(tmp, "tree")
        snapshot(base)
        summary["stale"] = stale_entries(chosen, base)
        chosen = [k for k in chosen if k not in summary["stale"]]
        wrong = sanity(base, tmp)
        if wrong:
            print(f"sanity: the copy's jdvs is not the one imported ({wrong})", flush=True)
            summary["errors"].append("sanity")
            return
        pool = ThreadPoolExecutor(max_workers=jobs)
        try:
            futures = [pool.submit(check, k, base, tmp) for k in longest_first(chosen)]
            for fut in as_completed(futures):
                report(fut.result(), summary)
        finally:
            for proc in list(_RUNNING):  # (os.kill: Popen.kill could reap a worker's child)
                try:
                    os.kill(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            pool.shutdown(wait=True, cancel_futures=True)


def main(argv: list) -> int:
    parser = argparse.ArgumentParser(description="Mutation checks of the suite's tests (see the "
                                                 "module's docstring).")
    parser.add_argument("index", nargs="*", type=int, help="the entries to check (default: all)")
    parser.add_argument("--jobs", type=int, default=JOBS, help=f"mutations at a time (default {JOBS})")
    args = parser.parse_args(argv)
    chosen = args.index or list(range(len(MUTATIONS)))
    if not all(0 <= k < len(MUTATIONS) for k in chosen):
        parser.error(f"an index is out of 0..{len(MUTATIONS) - 1}")
    t0 = time.time()
    summary = {"mutations": len(chosen), "caught": [], "not_caught": [], "errors": [], "stale": []}
    signal.signal(signal.SIGTERM, _stop)
    try:
        run_all(chosen, args.jobs, summary)
    finally:  # also when stopped: what ran, and what did not
        done = set(summary["caught"] + summary["not_caught"] + summary["errors"] + summary["stale"])
        summary.update(not_run=[k for k in chosen if k not in done], caught=len(summary["caught"]),
                       jobs=args.jobs, wall_s=round(time.time() - t0, 1))
        print("mutation checks: " + json.dumps(summary), flush=True)
    return 0 if summary["caught"] == len(chosen) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
