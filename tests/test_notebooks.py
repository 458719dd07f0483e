"""The notebooks are committed executed in quick mode, with small figures,
and a fresh quick execution reproduces their text outputs exactly
(``python -m jdvs.notebooks --execute --quick`` writes them)."""

import base64
import difflib
import io
import pathlib
import re

import nbformat
import pytest
from PIL import Image

from jdvs import notebooks

ROOT = pathlib.Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
# the figures each one shows (image/png outputs)
FIGURES = {"01_reproduce_paper": 5, "02_chaos_and_dfc": 3, "03_gradient_tuning": 2, "04_error_budget": 2}
MAX_PNG_BYTES = 200_000
MAX_NOTEBOOK_BYTES = 1_000_000
REWRITE = "rewrite it with python -m jdvs.notebooks --execute --quick"


def code_cells(book: nbformat.NotebookNode) -> list:
    """The notebook's code cells, in order."""
    return [c for c in book.cells if c.cell_type == "code"]


def png_outputs(book: nbformat.NotebookNode) -> list[bytes]:
    """Every embedded image/png output, decoded from base64."""
    return [base64.b64decode(o.data["image/png"]) for c in code_cells(book) for o in c.outputs
            if "image/png" in o.get("data", {})]


def text_diff(committed: list[str], fresh: list[str], book: nbformat.NotebookNode) -> str:
    """A unified diff of the text outputs, per code cell that differs, headed
    by the cell's number and first source line."""
    parts = []
    for i, (old, new, cell) in enumerate(zip(committed, fresh, code_cells(book))):
        if old != new:
            first = cell.source.splitlines()[0] if cell.source else ""
            parts.append(f"code cell {i} ({first!r}):\n" + "".join(difflib.unified_diff(
                old.splitlines(keepends=True), new.splitlines(keepends=True),
                "committed", "fresh quick execution")))
    if len(committed) != len(fresh):
        parts.append(f"{len(committed)} code cells committed, {len(fresh)} executed")
    return "\n".join(parts)


def test_the_notebooks_are_committed_executed_with_small_figures():
    assert [p.stem for p in NOTEBOOKS] == sorted(FIGURES)
    for path in NOTEBOOKS:
        assert path.stat().st_size < MAX_NOTEBOOK_BYTES, f"{path.name}: {path.stat().st_size} bytes"
        book = nbformat.read(path, as_version=4)
        nbformat.validate(book)
        cells = code_cells(book)
        assert [c.execution_count for c in cells] == list(range(1, len(cells) + 1)), \
            f"{path.name}: not executed top to bottom once; {REWRITE}"
        outputs = [o for c in cells for o in c.outputs]
        assert not [o for o in outputs if o.output_type == "error"], f"{path.name}: an error output"
        assert not [o for o in outputs if o.get("name") == "stderr"], f"{path.name}: stderr; {REWRITE}"
        assert not [c for c in book.cells if "execution" in c.metadata], \
            f"{path.name}: execution timestamps; {REWRITE}"
        images = png_outputs(book)
        assert len(images) >= FIGURES[path.stem], f"{path.name}: {len(images)} figures"
        for raw in images:
            assert len(raw) < MAX_PNG_BYTES, f"{path.name}: a {len(raw)}-byte PNG"
            with Image.open(io.BytesIO(raw)) as image:
                image.verify()  # raises on a PNG that does not decode
                assert image.format == "PNG"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_a_quick_execution_reproduces_the_committed_text_outputs(path):
    committed = nbformat.read(path, as_version=4)
    # raises on an error in a cell
    fresh = notebooks.execute(nbformat.read(path, as_version=4), quick=True, folder=path.parent,
                              timeout_s=600)
    images = len(png_outputs(fresh))
    assert images >= FIGURES[path.stem], f"{path.name}: {images} figures"
    text = notebooks.text_outputs(fresh)
    assert not re.search(r"\bnan\b", "".join(text), flags=re.I), "a NaN reached a printed result"
    expected = notebooks.text_outputs(committed)
    assert text == expected, (f"{path.name}: the text outputs differ from the committed ones "
                              f"({REWRITE} if the change is meant):\n"
                              + text_diff(expected, text, fresh))
