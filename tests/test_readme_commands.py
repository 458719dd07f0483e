"""The README's quick start, run as written in a fresh virtual environment:
install from this checkout (dependencies from PyPI), one simulation, its
figures on disk. Then the install that works anywhere: a wheel built from the
checkout, installed (not editable) in place of it, runs a sweep of a shipped
config found by name from an empty folder."""

import os
import re
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _quick_start() -> str:
    with open(os.path.join(ROOT, "README.md")) as fh:
        section = fh.read().split("## Quick start", 1)[1].split("\n## ", 1)[0]
    return re.search(r"```bash\n(.*?)```", section, flags=re.S).group(1)


def _copy_checkout(dest: str) -> None:
    """The tracked files only (no .venv, no results, no caches), as a clean clone has them."""
    try:
        files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, check=True,
                               capture_output=True, text=True).stdout.split("\n")
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: copy the package parts
        files = [os.path.relpath(os.path.join(d, f), ROOT) for top in ("jdvs", "configs")
                 for d, _, fs in os.walk(os.path.join(ROOT, top)) for f in fs] + ["pyproject.toml",
                                                                                   "README.md"]
    for rel in filter(None, files):
        src = os.path.join(ROOT, rel)
        if rel.startswith(("results/", "notebooks/", "benchmarks/")) or not (
                os.path.isfile(src) or os.path.islink(src)):
            continue
        os.makedirs(os.path.join(dest, os.path.dirname(rel)), exist_ok=True)
        if os.path.islink(src):  # jdvs/configs -> ../configs: a link in git, as in a clone
            os.symlink(os.readlink(src), os.path.join(dest, rel))
        else:
            shutil.copy2(src, os.path.join(dest, rel))


# After the quick start, in its venv: a wheel of the checkout replaces the editable install,
# and an empty folder elsewhere runs a shortened sweep of the shipped paper config by name.
WHEEL_SCRIPT = """
. .venv/bin/activate
python -m pip wheel -q --no-deps -w dist .
python -m pip install -q --no-deps --force-reinstall dist/jdvs-*.whl
mkdir -p "$ELSEWHERE" && cd "$ELSEWHERE"
python - <<'PY'
import jdvs, os
assert "site-packages" in jdvs.__file__, jdvs.__file__  # the wheel, not the checkout
c = jdvs.config.replace(jdvs.load_config("paper"), "run", duration=0.2, controllers=["M^-2"],
                        omegas=[1.0], trajectories=["circle"], transient=0.0,
                        transient_periods=0.0)
jdvs.config.save(c, "short_paper.toml")
arm = jdvs.load_config("urdf_example")
assert os.path.isfile(jdvs.config.urdf_file(arm.robot.urdf)), arm.robot.urdf
PY
jdvs config --show paper | grep -q "The paper.s experiments"
jdvs sweep --config short_paper.toml --out swept --quiet
"""


@pytest.mark.clean_venv
def test_readme_quick_start_in_a_fresh_venv_reaches_its_figures(tmp_path):
    script = _quick_start()
    assert "pip install" in script and "jdvs run" in script
    work = tmp_path / "checkout"
    _copy_checkout(str(work))
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    # the interpreter running the tests, outside any virtual environment, is "python3"
    base = os.path.dirname(getattr(sys, "_base_executable", sys.executable))
    venv_bins = {os.path.join(sys.prefix, "bin")}
    env["PATH"] = os.pathsep.join([base] + [p for p in env.get("PATH", "").split(os.pathsep)
                                            if p not in venv_bins])
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    # pip's byte-compilation of every installed module is the install's largest part;
    # Python compiles what the run imports anyway (the README's command is unchanged)
    # (PIP_COMPILE=0 is --no-compile: pip reads PIP_NO_COMPILE=1 as "compile = true")
    env["PIP_COMPILE"] = "0"
    proc = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=work, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert (work / ".venv" / "bin" / "jdvs").exists()
    out = work / "results" / "run"
    for name in ("image_path.png", "image_error.png", "joint_motion.png", "torques.png"):
        assert (out / name).stat().st_size > 5000, name
    assert "jdvs run: DM^-2 on circle at omega = 1 rad/s" in proc.stdout
    assert "status ok" in proc.stdout
    elsewhere = tmp_path / "elsewhere"
    proc = subprocess.run(["bash", "-euo", "pipefail", "-c", WHEEL_SCRIPT], cwd=work,
                          env=dict(env, ELSEWHERE=str(elsewhere)), capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "jdvs sweep: paper_3r, 3 joints" in proc.stdout, proc.stdout
    assert (elsewhere / "swept" / "sweep.csv").is_file()
