"""Execute the analysis notebooks in ``notebooks/`` in place, with small,
reproducible outputs: ``python -m jdvs.notebooks --execute [--quick] [names...]``.

The notebooks are committed executed in quick mode (``--quick`` sets
``JDVS_NOTEBOOK_QUICK=1`` for the kernel: short runs, the same code path), so
that a reader sees their tables and figures and ``tests/test_notebooks.py``
can re-execute them and compare. What changes from run to run is left out of
the files: the cells' execution timestamps and the stderr streams (progress
bars, warnings). :func:`text_outputs` gives what a re-execution must
reproduce exactly, cell by cell: every text output, figures excepted.

Each notebook is executed by nbclient in a fresh ``python3`` kernel whose
working directory is ``notebooks/`` and written atomically
(:func:`jdvs.files.atomic_write`).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
from typing import Optional, Sequence

import nbformat
from nbclient import NotebookClient

from jdvs import files
from jdvs.errors import InputError

# the checkout's notebooks/ as seen from the working directory (the repository root): the
# executor is a developer tool and reads the checkout, never the installed package
NOTEBOOK_DIR = pathlib.Path("notebooks")
QUICK_ENV = "JDVS_NOTEBOOK_QUICK"
# an output's text representations, compared in this order (an image's text/plain
# "<Figure size ...>" is left out with the image)
TEXT_MIMETYPES = ("text/plain", "text/markdown", "text/html")


def notebook_paths(names: Sequence[str] = (), folder: pathlib.Path = NOTEBOOK_DIR) -> list[pathlib.Path]:
    """The notebooks of ``folder`` named by ``names`` (stems or file names; none: all), sorted."""
    found = sorted(folder.glob("*.ipynb"))
    if not names:
        return found
    by_stem = {p.stem: p for p in found}
    wanted = [pathlib.Path(n).stem for n in names]
    unknown = [n for n in wanted if n not in by_stem]
    if unknown:
        raise InputError(f"no notebook {unknown} in {folder}; there are {sorted(by_stem)}")
    return [by_stem[n] for n in sorted(set(wanted))]


def kernel_environment(quick: bool) -> dict:
    """The kernel's environment: this process's, with ``JDVS_NOTEBOOK_QUICK``
    set to 1 (quick) or removed (full)."""
    env = dict(os.environ)
    env.pop(QUICK_ENV, None)
    if quick:
        env[QUICK_ENV] = "1"
    return env


def clear_outputs(book: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """``book`` with every code cell's outputs and execution count removed (in place)."""
    for cell in book.cells:
        if cell.cell_type == "code":
            cell.outputs = []
            cell.execution_count = None
    return book


def _is_stderr(output: nbformat.NotebookNode) -> bool:
    return output.output_type == "stream" and output.get("name") == "stderr"


def tidy(book: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """``book`` without what changes from run to run or machine to machine
    (in place): the cells' ``execution`` timestamps, stderr streams (progress
    bars, warnings), widget state and the kernel's Python version."""
    book.metadata.pop("widgets", None)
    book.metadata.get("language_info", {}).pop("version", None)
    for cell in book.cells:
        cell.metadata.pop("execution", None)
        if cell.cell_type == "code":
            cell.outputs = [o for o in cell.outputs if not _is_stderr(o)]
    return book


def execute(book: nbformat.NotebookNode, quick: bool, folder: pathlib.Path = NOTEBOOK_DIR,
            timeout_s: int = 1800) -> nbformat.NotebookNode:
    """Run every cell of ``book`` (in place, outputs cleared first) in a fresh
    python3 kernel started in ``folder``, in quick mode or full; returns it
    tidied (:func:`tidy`). An error in a cell raises
    ``nbclient.exceptions.CellExecutionError``."""
    client = NotebookClient(clear_outputs(book), timeout=timeout_s, kernel_name="python3",
                            record_timing=False, resources={"metadata": {"path": str(folder)}})
    client.execute(env=kernel_environment(quick))
    return tidy(book)


def output_text(output: nbformat.NotebookNode) -> str:
    """One output's comparable text: a stream's text, an error's name and
    value, a result's text representations; empty for a figure."""
    if output.output_type == "stream":
        return output.text
    if output.output_type == "error":
        return f"{output.ename}: {output.evalue}\n"
    data = output.get("data", {})
    if any(key.startswith("image/") for key in data):
        return ""
    return "".join(f"[{m}]\n{data[m]}\n" for m in TEXT_MIMETYPES if m in data)


def text_outputs(book: nbformat.NotebookNode) -> list[str]:
    """Per code cell, its text outputs joined (stdout, results' text/plain,
    text/markdown and text/html, errors), figures and stderr excepted: what
    a re-execution must reproduce exactly."""
    return ["".join(output_text(o) for o in cell.outputs if not _is_stderr(o))
            for cell in book.cells if cell.cell_type == "code"]


def write_notebook(book: nbformat.NotebookNode, path: pathlib.Path) -> None:
    """``book`` to ``path`` in nbformat's JSON layout (validated), atomically."""
    nbformat.validate(book)
    text = nbformat.writes(book)
    files.atomic_write(str(path), text if text.endswith("\n") else text + "\n")


def execute_in_place(path: pathlib.Path, quick: bool) -> nbformat.NotebookNode:
    """Execute the notebook at ``path`` and write it back with its outputs; returns it."""
    book = execute(nbformat.read(path, as_version=4), quick, folder=path.parent)
    write_notebook(book, path)
    return book


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m jdvs.notebooks --execute [--quick] [names...]``; returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m jdvs.notebooks", description=(
        "Execute the notebooks in place, with their outputs (figures as small PNGs, no "
        "timestamps, no stderr)."))
    parser.add_argument("--execute", action="store_true", required=True,
                        help="execute the notebooks and write them back with their outputs")
    parser.add_argument("--quick", action="store_true",
                        help=f"quick mode ({QUICK_ENV}=1: short runs); the committed notebooks use it")
    parser.add_argument("--folder", type=pathlib.Path, default=NOTEBOOK_DIR,
                        help="the notebooks' folder (default: %(default)s)")
    parser.add_argument("names", nargs="*", help="notebooks by stem or file name (default: all)")
    args = parser.parse_args(argv)
    try:
        paths = notebook_paths(args.names, args.folder)
    except ValueError as exc:
        print(f"python -m jdvs.notebooks: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(f"executing {path.name} ({'quick' if args.quick else 'full'} mode)", flush=True)
        execute_in_place(path, args.quick)
        print(f"  wrote {path} ({path.stat().st_size} bytes)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
