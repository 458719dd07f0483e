"""What made a result: jdvs's version with a hash of its code and data, and
the git commit of the checkout it ran from.

Every JSON result records them (:func:`jdvs.files.write_json` adds
``"provenance"``), resume files are matched on :func:`code_version`, and
``python -m jdvs.docs --check`` lists the quoted results that older code made.
"""

from __future__ import annotations

import functools
import glob
import hashlib
import os
import subprocess
from typing import Optional


def _package_root() -> str:
    import jdvs

    return os.path.dirname(os.path.abspath(jdvs.__file__))


def code_version() -> str:
    """jdvs's version and a hash of its source files and its data (``jdvs/data``:
    the shipped URDFs): any edit of either changes it."""
    return _code_version(_package_root())


@functools.lru_cache(maxsize=8)
def _code_version(root: str) -> str:
    import jdvs

    h = hashlib.sha256()
    paths = (glob.glob(os.path.join(root, "**", "*.py"), recursive=True)
             + glob.glob(os.path.join(root, "data", "**", "*"), recursive=True))
    for path in sorted(p for p in paths if os.path.isfile(p)):
        h.update(os.path.relpath(path, root).encode())
        with open(path, "rb") as fh:
            h.update(fh.read())
    return f"{jdvs.__version__}+{h.hexdigest()[:16]}"


@functools.lru_cache(maxsize=1)
def _commit(root: str) -> tuple[Optional[str], Optional[bool]]:
    """(HEAD commit, whether jdvs/ differs from it) of the git checkout holding
    the package; (None, None) for an installed package or no git."""
    git = lambda *a: subprocess.run(["git", "-C", root, *a], capture_output=True, text=True,
                                    timeout=10)
    try:
        top = git("rev-parse", "--show-toplevel")
        if top.returncode != 0 or os.path.dirname(root) != os.path.realpath(top.stdout.strip()):
            return None, None
        head = git("rev-parse", "HEAD").stdout.strip() or None
        dirty = bool(git("status", "--porcelain", "--", root).stdout.strip())
        return head, dirty
    except (OSError, subprocess.SubprocessError):
        return None, None


def provenance() -> dict:
    """``{"code_version", "commit", "dirty"}`` of the running jdvs: the record
    that every JSON result carries (commit None outside a git checkout; dirty:
    jdvs/ had uncommitted edits, so the code_version, not the commit, says what ran)."""
    root = _package_root()
    commit, dirty = _commit(root)
    return dict(code_version=_code_version(root), commit=commit, dirty=dirty)
