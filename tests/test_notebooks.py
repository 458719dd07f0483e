"""The notebooks run top to bottom in quick mode and make their figures, and
are committed without outputs."""

import pathlib
import re

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = pathlib.Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
# the figures each one shows (image/png outputs)
FIGURES = {"01_reproduce_paper": 5, "02_chaos_and_dfc": 3, "03_gradient_tuning": 2}


def test_the_three_notebooks_are_there_without_outputs():
    assert [p.stem for p in NOTEBOOKS] == sorted(FIGURES)
    for path in NOTEBOOKS:
        book = nbformat.read(path, as_version=4)
        nbformat.validate(book)
        for cell in book.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, \
                    f"{path.name}: commit it without outputs (Kernel > Restart & Clear Output)"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_in_quick_mode_and_shows_its_figures(path, monkeypatch):
    monkeypatch.setenv("JDVS_NOTEBOOK_QUICK", "1")  # the kernel inherits the environment
    book = nbformat.read(path, as_version=4)
    NotebookClient(book, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()  # raises on error
    outputs = [o for c in book.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = sum("image/png" in o.get("data", {}) for o in outputs)
    assert images >= FIGURES[path.stem], f"{path.name}: {images} figures"
    text = "".join(o.get("text", "") + o.get("data", {}).get("text/markdown", "") for o in outputs)
    assert not re.search(r"\bnan\b", text, flags=re.I), "a NaN reached a printed result"
