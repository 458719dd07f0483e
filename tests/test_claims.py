"""The paper's claims are verdicts of rules on the tables: the paper's own
numbers give the verdicts its text states, and changing one cell of a table
changes the verdict that reads it."""

import copy

from jdvs import claims as cl
from jdvs.reproduce import PAPER_OMEGAS, PAPER_TABLES

OMEGAS = (0.5, 1.0, 2.0, 3.0)


def _rows():
    """Our tables as the paper's numbers, with a 3 rad/s column of 7 px,
    torques where DM^-2 is lower, and periodic joint motion."""
    rows = cl.paper_rows(PAPER_TABLES, PAPER_OMEGAS)
    rows += [dict(controller=r["controller"], omega=3.0, trajectory=r["trajectory"], status="ok",
                  mean_px_error=7.0, mean_px_error_std=0.0)
             for r in rows if r["omega"] == 2.0]
    for r in rows:
        r.update(periodicity_residual=1e-3, failure_time=None,
                 rms_torque_1=2.0 if r["controller"] == "DM^-2" else 3.0,
                 rms_torque_minus_gravity_1=0.2 if r["controller"] == "DM^-2" else 0.3)
    ablation = [dict(r, omega=1.0, periodicity_residual=0.5) for r in rows if r["omega"] == 1.0]
    return rows, ablation


def _verdicts(rows, ablation, compensated=True):
    out = cl.claims(rows, ablation, PAPER_TABLES, PAPER_OMEGAS, OMEGAS, compensated=compensated)
    return {c["claim"][:3]: c["verdict"] for c in out}, out


def _cell(rows, controller, omega, trajectory="circle"):
    return next(r for r in rows if (r["controller"], r["omega"], r["trajectory"])
                == (controller, omega, trajectory))


def test_the_papers_numbers_give_the_papers_verdicts():
    rows, ablation = _rows()
    v, out = _verdicts(rows, ablation)
    assert v == {"(a)": "holds", "(b)": "holds", "(c)": "holds", "(d)": "holds", "(e)": "holds",
                 "(f)": "partly"}
    # (f) is partly for the paper too: Table 2, omega 0.5, M^-2 1.54 > previous 1.5
    f = next(c for c in out if c["claim"].startswith("(f)"))
    assert f["paper_verdict"] == "partly" and "Experiment 2 omega 0.5: M^-2" in f["paper"]
    assert [c["paper_verdict"] for c in out] == ["holds"] * 5 + ["partly"]
    assert all(set(c) == {"claim", "measure", "ours", "paper", "verdict", "paper_verdict"} for c in out)


def test_a_changed_cell_changes_the_verdict_that_reads_it():
    base, ablation = _rows()

    rows = copy.deepcopy(base)
    _cell(rows, "I", 1.0).update(status="out_of_view", failure_time=12.0)
    assert _verdicts(rows, ablation)[0]["(a)"] == "partly"

    rows = copy.deepcopy(base)
    for w in OMEGAS:  # I best everywhere: no column is won by M^-1 or M^-2
        for traj in ("circle", "rounded_square"):
            _cell(rows, "I", w, traj)["mean_px_error"] = 0.5
    assert _verdicts(rows, ablation)[0]["(b)"] == "does not hold"
    # a difference within the seed spread is a tie, and a tie with M^-1 counts
    rows = copy.deepcopy(base)
    _cell(rows, "I", 1.0).update(mean_px_error=2.0, mean_px_error_std=0.2)  # M^-2 2.12: tie
    assert _verdicts(rows, ablation)[0]["(b)"] == "holds"
    _cell(rows, "I", 1.0).update(mean_px_error_std=0.05)                    # now I wins
    assert _verdicts(rows, ablation)[0]["(b)"] == "partly"

    rows = copy.deepcopy(base)
    _cell(rows, "DM^-2", 1.0, "rounded_square")["rms_torque_1"] = 9.0
    assert _verdicts(rows, ablation)[0]["(c)"] == "partly"

    rows = copy.deepcopy(base)
    _cell(rows, "M^-2", 2.0)["periodicity_residual"] = 0.02
    assert _verdicts(rows, ablation)[0]["(d)"] == "partly"
    periodic_ablation = [dict(r, periodicity_residual=1e-3) for r in ablation]
    assert _verdicts(base, periodic_ablation)[0]["(d)"] == "partly"

    rows = copy.deepcopy(base)
    for r in rows:
        if r["omega"] == 3.0:
            r["mean_px_error"] = 20.0
    assert _verdicts(rows, ablation)[0]["(e)"] == "does not hold"

    rows = copy.deepcopy(base)
    _cell(rows, "M^-2", 0.5, "rounded_square")["mean_px_error"] = 1.0
    assert _verdicts(rows, ablation)[0]["(f)"] == "holds"


def test_an_ablation_config_measures_only_the_second_half_of_d():
    base, _ = _rows()
    rows = [dict(r, periodicity_residual=0.5) for r in base]
    v, out = _verdicts(rows, None, compensated=False)
    assert v["(d)"] == "holds"
    d = next(c for c in out if c["claim"].startswith("(d)"))
    assert d["ours"].startswith("with: 0 of 0 ok members periodic")


def test_the_ablation_is_the_paper_config_without_chaos_compensation():
    import os

    from jdvs import config
    from jdvs import reproduce as rp

    c = config.load(os.path.join(os.path.dirname(__file__), "..", "configs", "paper.toml"))
    assert rp.compensated(c)
    a = rp.ablation_config(c)
    assert not rp.compensated(a) and a.run.omegas == (1.0,) == (rp.figure_omega(c),)
    # everything else is the paper's experiment
    assert config.replace(a, "controller", dfc_gain=c.controller.dfc_gain,
                          alpha_r=c.controller.alpha_r) == config.replace(c, "run", omegas=(1.0,))
