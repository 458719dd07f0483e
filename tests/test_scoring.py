"""The hypothesis scoring rules (jdvs.scoring): each gives its ideal value on
the paper's own numbers and moves the stated way when a cell fails, is off
by a known factor or is ranked in reverse; the pick follows the rank sum."""

import math

import numpy as np
import pytest

from jdvs import scoring as sc


def _paper():
    return [dict(r) for r in sc.paper_rows()]


def test_each_rule_gives_its_ideal_value_on_the_papers_numbers():
    rows = _paper()
    assert len(rows) == 49  # Tables 1 and 2 (42 cells) and Experiment 1 at omega 3 (7)
    got = sc.score(rows)
    for rule in sc.RULES:
        assert got[rule] == pytest.approx(sc.IDEAL[rule], abs=1e-12), rule


def test_log_error_is_the_mean_log_factor():
    rows = _paper()
    for r in rows:
        r["mean_px_error"] *= 2.0  # every cell twice the paper's
    assert sc.log_error(rows) == pytest.approx(math.log(2.0), rel=1e-12)
    assert sc.rank(rows) == pytest.approx(1.0)  # the ordering is unchanged


def test_a_failed_cell_scores_the_image_diagonal_and_ranks_last():
    rows = _paper()
    cell = next(r for r in rows if r["controller"] == "M^-2" and r["omega"] == 1.0
                and r["trajectory"] == "circle")
    cell["status"], cell["mean_px_error"] = "joint_limit", 0.5  # its pre-failure error is small
    assert sc.log_error(rows) == pytest.approx(math.log(sc.FAILED_PX / 2.12) / 49, rel=1e-12)
    assert sc.ok_share(rows) == pytest.approx(48 / 49)
    assert sc.rank(rows) < 1.0  # ranked last, not by its small pre-failure error


def test_an_exact_cell_counts_min_px():
    rows = _paper()
    cell = next(r for r in rows if r["controller"] == "M^-2" and r["omega"] == 1.0
                and r["trajectory"] == "circle")
    cell["mean_px_error"] = 0.0  # an exact loop: ln(0) would be -inf
    assert sc.log_error(rows) == pytest.approx(math.log(2.12 / sc.MIN_PX) / 49, rel=1e-12)


def test_rank_is_minus_one_for_a_reversed_ordering():
    rows = _paper()
    for col in {(r["trajectory"], r["omega"]) for r in rows if r["omega"] != 3.0}:
        mine = sorted((r for r in rows if (r["trajectory"], r["omega"]) == col),
                      key=lambda r: r["mean_px_error"])
        for r, v in zip(mine, reversed([r["mean_px_error"] for r in mine])):
            r["mean_px_error"] = v
    # columns with tied paper values (2.12 twice in Table 1 at 0.5) cannot reverse exactly
    assert -1.0 <= sc.rank(rows) < -0.95


def test_spearman_against_numpy_on_ranks():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=9), rng.normal(size=9)
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    assert sc.spearman(a, b) == pytest.approx(np.corrcoef(ra, rb)[0, 1], rel=1e-12)


def test_missing_cells_are_refused():
    with pytest.raises(ValueError, match="lack"):
        sc.score(_paper()[:-1])


def test_pick_is_the_lowest_rank_sum():
    scores = {"a": dict(log_error=0.5, rank=0.2, ok_share=0.5),
              "b": dict(log_error=0.9, rank=0.8, ok_share=0.9),
              "c": dict(log_error=0.4, rank=0.1, ok_share=0.4)}
    best, total, ranks = sc.pick(scores)
    assert ranks["b"] == dict(log_error=3, rank=1, ok_share=1)
    assert (best, total) == ("b", 5)
    tie = {"a": dict(log_error=0.5, rank=0.9, ok_share=0.5),
           "b": dict(log_error=0.4, rank=0.8, ok_share=0.5)}
    assert sc.pick(tie)[0] == "b"  # equal sums (4 and 4): the lower log_error


def test_jdvs_score_on_the_committed_tables(tmp_path, capsys):
    """The command on three reproductions: each hypothesis is named from its
    echoed config, the files are written, a folder without tables is refused
    with one line."""
    from jdvs.cli import main

    assert main(["score", "results", "results/horizontal", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "hypotheses.md").read_text()
    assert "| paper_3r" in text and "| paper_3r_horizontal" in text and "(primary)" in text
    assert main(["score", str(tmp_path), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no table1.json" in err


def test_a_budget_variant_is_scored_like_a_reproduction(tmp_path):
    """DIR/budget.json:VARIANT reads that variant's rows; an unknown variant is refused."""
    import json

    from jdvs import config as cfgmod

    echo = cfgmod.to_dict(cfgmod.load("configs/paper.toml"))
    path = tmp_path / "budget.json"
    path.write_text(json.dumps(dict(config=echo, variants=[dict(name="+hold_prediction",
                                                                 rows=_paper())])))
    name, rows = sc.read_rows(f"{path}:+hold_prediction")
    assert name == "paper_3r +hold_prediction"
    assert sc.score(rows) == pytest.approx(sc.IDEAL)
    with pytest.raises(ValueError, match="no variant 'faithful'"):
        sc.read_rows(f"{path}:faithful")
