"""Mutation checks of the suite's own tests: each breaks the code a test guards,
runs that test (it must fail) and puts the file back. Not collected by pytest;
run ``python tests/mutation_checks.py [INDEX ...]`` from a clean working tree
(it edits jdvs/ while it runs: start nothing else on the tree meanwhile).
Pinocchio's check: ``python -c "import sys; sys.modules['pinocchio'] = None;
import pytest; sys.exit(pytest.main(['-n', '0', 'tests/test_urdf.py', '-k', 'pinocchio']))"``
must fail where jdvs[test] is installed."""
import os
import subprocess
import sys
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PY = sys.executable
MUTATIONS = [
    ("smooth saturation test: a tanh at every torque (no knee)", "jdvs/realism.py",
     "        return jnp.where(finite & (size > knee), above, tau)",
     "        return jnp.where(finite, L * jnp.tanh(tau / L), tau)",
     "tests/test_realism.py", "smooth_saturation_is_exact_below_its_knee"),
    ("kill test: atomic_write writes in place (no temporary file + rename)", "jdvs/files.py",
     '    tmp = f"{path}.tmp-{os.getpid()}"', '    tmp = path',
     "tests/test_reproduce.py", "between_a_write_and_its_rename"),
    ("kill test: the rename happens before the data is written", "jdvs/files.py",
     '    with open(tmp, "wb" if binary else "w"', '    open(path, "w").close()\n    with open(tmp, "wb" if binary else "w"',
     "tests/test_reproduce.py", "between_a_write_and_its_rename"),
    ("README quick start: pivot drops the last controller", "jdvs/tables.py",
     '        return Table([{index: k, **{h: row.get(h) for h in heads}} for k, row in out.items()])',
     '        return Table([{index: k, **{h: row.get(h) for h in heads}} for k, row in list(out.items())[:-1]])',
     "tests/test_readme.py", "promises"),
    ("README camera block: back_project off by 1e-6 m", "jdvs/camera.py",
     "def back_project(", "def back_project_unused(",
     "tests/test_readme.py", "promises"),
    ("chaos test: 'with DFC' picks the least periodic member", "jdvs/chaos_study.py",
     "    best = min(ok or range(1, len(rows)), key=residual)",
     "    best = max(ok or range(1, len(rows)), key=residual)",
     "tests/test_chaos_study.py", "documented_json"),
    ("config test: mean image error over count + 1 steps", "jdvs/metrics.py",
     "        mean_px_error=some(tot.err_sum / count),", "        mean_px_error=some(tot.err_sum / (count + 1)),",
     "tests/test_sim.py", "ideal_config_is_the_eq18_loop"),
    ("reproduce table test: md shows the RMS error as 'ours'", "jdvs/reproduce.py",
     "            ours = f\"{r['mean_px_error']:.2f}\"", "            ours = f\"{r['rms_px_error']:.2f}\"",
     "tests/test_reproduce.py", "one_compilation"),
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
    ("Eq. 18 test: the law's reference acceleration has 0.98 K_D", "jdvs/law.py",
     "    s_r_dd = inp.sdd_desired + params.K_D * inp.e_dot + params.K_P * inp.e",
     "    s_r_dd = inp.sdd_desired + 0.98 * params.K_D * inp.e_dot + params.K_P * inp.e",
     "tests/test_sim.py", "eq18_error_dynamics"),
    ("singular-A test: the damping schedule is differentiated (no stop_gradient)", "jdvs/optimal.py",
     "    r, s_max = smallmat.singular_value_ratio(jax.lax.stop_gradient(B))",
     "    r, s_max = smallmat.singular_value_ratio(B)",
     "tests/test_optimal.py", "singular_A"),
    ("Cholesky gradient test: L = chol(M) held constant in M", "jdvs/optimal.py",
     "    L = smallmat.cholesky(M)\n", "    L = smallmat.cholesky(jax.lax.stop_gradient(M))\n",
     "tests/test_optimal.py", "cholesky_factor_gradient"),
    ("tune FD test: d M^p / dp 0.1 % off in the weight's power", "jdvs/optimal.py",
     "    d_eig = G * dM_eig + jnp.diag(lam_p * log_lam * dp)",
     "    d_eig = G * dM_eig + jnp.diag(1.001 * lam_p * log_lam * dp)",
     "tests/test_tune.py", "central_differences"),
]
only = sys.argv[1:]
for k, (what, path, old, new, test, sel) in enumerate(MUTATIONS):
    if only and str(k) not in only:
        continue
    full = os.path.join(ROOT, path)
    text = open(full).read()
    assert text.count(old) >= 1, (what, "pattern not found")
    if "back_project_unused" in new:  # shift the back-projected point instead of renaming
        text2 = text.replace("def back_project(", "def _back_project_exact(", 1) + (
            "\n\ndef back_project(*a, **k):\n    return _back_project_exact(*a, **k) + 1e-6\n")
    else:
        text2 = text.replace(old, new, 1)
    open(full, "w").write(text2)
    try:
        cmd = [PY, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider", "-x", test] + (["-k", sel] if sel else [])
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
        tail = [l for l in r.stdout.splitlines() if " failed" in l or " passed" in l]
        print(f"[{k}] {what}: exit {r.returncode} -> {'FAILS (good)' if r.returncode == 1 else 'NOT CAUGHT'}; {tail[-1] if tail else r.stdout[-300:] + r.stderr[-300:]}", flush=True)
    finally:
        open(full, "w").write(text)
subprocess.run(["git", "status", "--short", "jdvs"], cwd=ROOT)
