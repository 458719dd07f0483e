"""The README's quick start, run as written in a fresh virtual environment:
install from this checkout (dependencies from PyPI), one simulation, its
figures on disk."""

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
        if rel.startswith(("results/", "notebooks/", "benchmarks/")) or not os.path.isfile(
                os.path.join(ROOT, rel)):
            continue
        os.makedirs(os.path.join(dest, os.path.dirname(rel)), exist_ok=True)
        shutil.copy2(os.path.join(ROOT, rel), os.path.join(dest, rel))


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
