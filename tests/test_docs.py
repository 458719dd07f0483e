"""The docs' generated parts (jdvs.docs): every quoted number equals its
results file, the references equal the code, and a number that moves in
results/ and not in the docs is caught."""

import collections
import csv
import json
import os
import re
import shutil

import pytest

from jdvs import docs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_every_page_is_current():
    assert docs.stale(ROOT) == [], "run python -m jdvs.docs"


def test_the_readme_quotes_numbers_through_markers_and_stays_short():
    with open(os.path.join(ROOT, "README.md")) as fh:
        text = fh.read()
    assert len(text.encode()) <= 12_000
    assert len(docs.VALUE.findall(text)) >= 8
    # every linked page exists
    for link in re.findall(r"\]\(((?:docs/)?[\w./-]+\.md)\)", text):
        assert os.path.isfile(os.path.join(ROOT, link)), link


def _copy(tmp_path, pages):
    """``pages`` and every results file their markers name, into ``tmp_path``."""
    files = set(pages)
    for rel in pages:
        with open(os.path.join(ROOT, rel)) as fh:
            text = fh.read()
        files |= docs.sources(text)
    for rel in files:
        os.makedirs(tmp_path / os.path.dirname(rel), exist_ok=True)
        shutil.copy(os.path.join(ROOT, rel), tmp_path / rel)
    # made current: a rerun's wall time in the checkout is only retimed there (git), and
    # whether the checkout's pages are current is test_every_page_is_current's to say
    docs.write(str(tmp_path))


def test_a_number_changed_in_results_makes_the_check_fail(tmp_path):
    """Copy README.md and its results files, move one number, expect exactly
    that marker to be reported; python -m jdvs.docs then writes it back."""
    _copy(tmp_path, ["README.md"])
    assert docs.stale(str(tmp_path)) == []
    path, key = "results/tune/summary.json", "tuned.heldout_mean_px_error"
    with open(tmp_path / path) as fh:
        data = json.load(fh)
    data["tuned"]["heldout_mean_px_error"] += 0.5
    with open(tmp_path / path, "w") as fh:
        json.dump(data, fh)
    bad = docs.stale(str(tmp_path))
    assert len(bad) == 1 and key in bad[0] and bad[0].startswith("README.md:"), bad
    assert docs.main(["--root", str(tmp_path), "--check"]) == 1
    assert docs.write(str(tmp_path)) == ["README.md"]
    assert docs.stale(str(tmp_path)) == []


def test_a_rerun_wall_time_is_retimed_in_a_rewritten_result_and_stale_in_a_clean_one(tmp_path):
    """README's main job rewrites results/reproduce.json with another wall
    time; the test command after it must pass. In a git checkout whose file
    differs from its commit the quoted duration is a warning, a moved table
    number is still stale, and a committed file's duration must match."""
    import subprocess

    _copy(tmp_path, ["README.md"])
    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True)
    git("init", "-q")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "results")
    path = tmp_path / "results/reproduce.json"
    data = json.loads(path.read_text())
    data["wall_s"] += 25.0
    path.write_text(json.dumps(data))
    assert docs.stale(str(tmp_path)) == []
    assert len(docs.retimed(str(tmp_path))) == 1 and "wall_s" in docs.retimed(str(tmp_path))[0]
    data["members"] += 1  # not a duration: stale even in a rewritten file
    path.write_text(json.dumps(data))
    assert [b for b in docs.stale(str(tmp_path)) if "members" in b]
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-am", "rerun")
    bad = docs.stale(str(tmp_path))  # committed: the duration must be quoted as it is
    assert any("wall_s" in b for b in bad) and docs.retimed(str(tmp_path)) == []


def test_a_changed_results_table_or_config_doc_makes_the_check_fail(tmp_path, monkeypatch):
    _copy(tmp_path, ["docs/paper-experiments.md", "docs/config-reference.md"])
    assert docs.stale(str(tmp_path)) == []
    with open(tmp_path / "results/table1.md") as fh:
        table = fh.read()
    with open(tmp_path / "results/table1.md", "w") as fh:
        fh.write(table.replace("| M^-2 |", "| M^-2 (moved) |", 1))
    monkeypatch.setitem(docs.BLOCKS, "config-reference", lambda: "another reference\n")
    bad = docs.stale(str(tmp_path))
    assert sorted(b.split(": ", 1)[1] for b in bad) == ["block config-reference",
                                                         "block table:results/table1.md"], bad


def test_a_marker_naming_a_missing_key_is_reported(tmp_path):
    (tmp_path / "README.md").write_text(
        "<!-- value results/x.json a.b .1f -->1<!-- /value -->\n")
    os.makedirs(tmp_path / "results")
    (tmp_path / "results" / "x.json").write_text('{"a": {"c": 1}}')
    assert docs.stale(str(tmp_path)) == ["README.md:1: results/x.json: no key 'a.b'"]
    with pytest.raises(docs.DocsError, match="no key 'a.b'"):
        docs.write(str(tmp_path))


def test_a_rows_block_renders_its_records_and_notices_a_change(tmp_path):
    os.makedirs(tmp_path / "results")
    (tmp_path / "results" / "r.json").write_text(json.dumps(
        {"cases": [{"case": "a", "x": 1.23456, "s": ["ok", "ok"], "e": "inf"},
                   {"case": "b", "x": None, "s": ["ok", "diverged"], "e": 0.5}]}))
    spec = "rows:results/r.json cases | name=case | x (px)=x:.2f | status=s | e=e:.1f"
    (tmp_path / "README.md").write_text(f"<!-- generated {spec} -->\n<!-- /generated -->\n")
    assert docs.write(str(tmp_path)) == ["README.md"]
    assert (tmp_path / "README.md").read_text() == (
        f"<!-- generated {spec} -->\n"
        "| name | x (px) | status | e |\n|---|---:|---|---:|\n"
        "| a | 1.23 | ok / ok | inf |\n| b | - | ok / diverged | 0.5 |\n"
        "<!-- /generated -->\n")
    (tmp_path / "results" / "r.json").write_text(json.dumps(
        {"cases": [{"case": "a", "x": 1.5, "s": ["ok"], "e": 1.0}]}))
    assert docs.stale(str(tmp_path)) == [f"README.md:1: block {spec}"]


def test_the_example_arms_table_matches_their_sweeps():
    """docs/your-robot.md's table of the example configs against
    results/examples/*/sweep.csv: the status counts, the largest mean error
    of the ok members and the ideal loop's largest mean error."""
    with open(os.path.join(ROOT, "docs", "your-robot.md")) as fh:
        rows = {line.split("|")[1].strip(): line for line in fh if line.startswith("| `configs/")}
    for name in ("puma560", "panda", "urdf_example"):
        line = rows[f"`configs/{name}.toml`"]
        folder = os.path.join(ROOT, "results", "examples", name)
        with open(os.path.join(folder, "sweep.csv")) as fh:
            members = list(csv.DictReader(fh))
        with open(os.path.join(folder, "ideal", "sweep.csv")) as fh:
            ideal = max(float(r["mean_px_error"]) for r in csv.DictReader(fh))
        counts = collections.Counter(r["status"] for r in members)
        for status, n in counts.items():
            assert re.search(rf"(?<![\d.]){n} {status}\b", line), (name, status, n, line)
        assert re.search(rf"(?<![\d.]){re.escape(f'{ideal:.1e}')} px", line), (name, ideal, line)
        if len(counts) == 1:  # all ok: the row quotes their largest error
            worst = max(float(r["mean_px_error"]) for r in members)
            assert re.search(rf"<= {re.escape(f'{worst:.2f}')} px", line), (name, worst, line)


def test_results_made_by_other_code_are_listed(tmp_path):
    """A quoted result whose provenance names other code (or none) is listed;
    one written by this code through files.write_json is not."""
    from jdvs import files
    from jdvs.provenance import code_version

    (tmp_path / "README.md").write_text(
        "<!-- value results/new.json x .1f -->1.0<!-- /value --> "
        "<!-- value results/old.json x .1f -->2.0<!-- /value -->\n")
    files.write_json(str(tmp_path / "results" / "new.json"), {"x": 1.0})
    (tmp_path / "results" / "old.json").write_text(
        json.dumps({"x": 2.0, "provenance": {"code_version": "0.0.1+0123456789abcdef"}}))
    assert json.loads((tmp_path / "results" / "new.json").read_text())["provenance"][
        "code_version"] == code_version()
    assert docs.stale(str(tmp_path)) == []
    old = docs.outdated(str(tmp_path))
    assert len(old) == 1 and old[0].startswith("results/old.json: made by 0.0.1+0123456789abcdef"), old
