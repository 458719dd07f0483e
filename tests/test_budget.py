"""jdvs budget (jdvs.budget): each factor's removal touches only its own keys,
the loop side ends at ideal_variant, a removal changes only the members that
have the factor, a zero gain in the shared program equals its own program,
the image end (every factor that enters the image error removed) tracks to
rounding, the per-cell split is exact on synthetic rows whose error is a sum
of known parts, and a finished budget is re-analysed from its rows."""

import json
import math

import numpy as np
import pytest

from jdvs import budget as bd
from jdvs import config as cfgmod

PAPER = cfgmod.load("configs/paper.toml")
# 3 s: the DFC delay at omega 1 (6.3 s) is never reached, at omega 3 (2.1 s) it is
SMALL = cfgmod.replace(PAPER, "run", duration=3.0, transient_periods=0.0, controllers=["M^-2", "I"],
                       omegas=[1.0, 3.0], trajectories=["circle"], periods_for_residual=1)
# joint 1's limit below what M^-2 asks at omega 3 and above what the others ask
SMALL = cfgmod.replace(SMALL, "realism", tau_max=[13.0, 12.0, 8.0])

# the keys each factor may change ([section] key)
KEYS = {"camera_rate": {"camera.rate_hz"}, "latency": {"camera.latency_frames"},
        "image_velocity": {"camera.image_velocity"},
        "pixel_noise": {"realism.pixel_noise_std", "realism.quantize"},
        "depth_error": {"realism.depth_scale"}, "hold": {"run.control"},
        "saturation": {"realism.tau_max"}, "dfc_projector": {"controller.dfc_projected"},
        "dfc": {"controller.dfc_gain", "controller.dfc_position_gain"},
        "manipulability": {"controller.alpha_r"}, "joint_limits": {"robot.joint_limits"}}


def _changed(a, b) -> set:
    da, db = cfgmod.to_dict(a), cfgmod.to_dict(b)
    return {f"{s}.{k}" for s in da for k in da[s] if da[s][k] != db[s][k]}


def test_each_factor_changes_only_its_own_keys():
    assert bd.present_factors(PAPER) == list(KEYS)
    for name in KEYS:
        without = bd.remove(PAPER, [name])
        changed = _changed(PAPER, without)
        assert changed and changed <= KEYS[name], (name, changed)
        assert name not in bd.present_factors(without)


@pytest.mark.parametrize("name", ["paper", "paper_geared", "paper_horizontal", "puma560", "tune"])
def test_the_loop_side_ends_at_ideal_variant_and_the_bare_end_is_ideal(name):
    c = cfgmod.load(cfgmod.locate(name))
    assert cfgmod.to_dict(bd.remove(c, bd.LOOP)) == cfgmod.to_dict(cfgmod.ideal_variant(c))
    end = bd.bare(c)
    assert bd.present_factors(end) == []
    assert cfgmod.to_dict(cfgmod.ideal_variant(end)) == cfgmod.to_dict(end)
    # the image end is a step of loop_first: the one before the first workspace factor
    chain = bd.chain(c, "loop_first")
    names = {bd._config_key(v.config): v.name for v in bd.variants(c)}
    at = next((i for i, (f, _) in enumerate(chain) if f in bd.WORKSPACE), len(chain))
    assert names[bd._config_key(bd.image_end(c))] == chain[at - 1][1]


def test_variants_chains_and_programs():
    vs = bd.variants(PAPER)
    keys = [cfgmod.to_dict(v.config) for v in vs]
    assert all(keys[i] != keys[j] for i in range(len(keys)) for j in range(i))
    names = {v.name: v for v in vs}
    have = bd.present_factors(PAPER)
    ends = set()
    for order, factors in bd.ORDERS.items():
        steps = bd.chain(PAPER, order)
        assert [s for s, _ in steps[1:]] == [f for f in factors if f in have]
        for k, (_, name) in enumerate(steps):
            assert cfgmod.to_dict(names[name].config) == cfgmod.to_dict(
                bd.remove(PAPER, [s for s, _ in steps[1:k + 1]]))
        ends.add(steps[-1][1])
    assert len(ends) == 1  # both orders end at the same (bare) loop
    groups = bd.programs(vs, PAPER)
    shared = next(g for _, _, g in groups if g[0].name == "faithful")
    assert {"-" + n for n in bd.LAW} <= {v.name for v in shared}  # traced: one program
    assert len(groups) == len({(s.control, s.camera_every, s.camera_latency, s.image_velocity,
                                s.hold_prediction) for s, _, _ in groups})


@pytest.fixture(scope="module")
def law_rows():
    vs = {v.name: v for v in bd.variants(SMALL)}
    group = [vs[n] for n in ("faithful", "-saturation", "-dfc", "-joint_limits")]
    settings = bd.program_settings(SMALL, SMALL)
    rows, _, _ = bd.run_program(settings, group, SMALL)
    key = lambda r: (r["controller"], r["omega"])
    return {name: {key(r): r for r in rs} for name, rs in rows.items()}, vs


def _same(a: dict, b: dict) -> bool:
    return a == b  # every number bit for bit, and the status


def test_removing_a_factor_changes_only_the_members_that_have_it(law_rows):
    rows, _ = law_rows
    faithful = rows["faithful"]
    tau_max = SMALL.realism.tau_max
    saturated = {k for k, r in faithful.items()
                 if any(r[f"peak_torque_{j + 1}"] >= tau_max[j] * (1 - 1e-12) for j in range(3))}
    assert 0 < len(saturated) < len(faithful)
    for k, r in faithful.items():
        assert _same(rows["-saturation"][k], r) == (k not in saturated), k
    # DFC acts one path period after the start: within 3 s at omega 3 only
    for k, r in faithful.items():
        assert _same(rows["-dfc"][k], r) == (k[1] == 1.0), k
    limited = {k for k, r in faithful.items() if r["status"] == "joint_limit"}
    assert limited
    for k, r in faithful.items():
        assert _same(rows["-joint_limits"][k], r) == (k not in limited), k


def test_a_zero_gain_in_the_shared_program_equals_its_own_program(law_rows):
    rows, vs = law_rows
    own = bd.program_settings(vs["-dfc"].config, vs["-dfc"].config)
    assert own.dfc_max_delay == 0.0  # its own program has no DFC buffer
    alone, _, _ = bd.run_program(own, [vs["-dfc"]], SMALL)
    for r in alone["-dfc"]:
        shared = rows["-dfc"][(r["controller"], r["omega"])]
        assert r["status"] == shared["status"]
        assert r["mean_px_error"] == pytest.approx(shared["mean_px_error"], rel=1e-12, abs=1e-12)


def test_the_image_end_tracks_to_rounding():
    end = bd.image_end(SMALL)
    assert set(bd.present_factors(end)) == set(bd.WORKSPACE)
    rows, _, _ = bd.run_program(bd.program_settings(end, SMALL),
                                [bd.Variant("image_end", (), end)], SMALL)
    assert all(r["status"] == "ok" for r in rows["image_end"] if r["controller"] == "M^-2")
    for r in rows["image_end"]:
        if r["status"] == "ok":  # Eq. 18: the continuous law of an exact model
            assert r["mean_px_error"] < 1e-3, r


def _synthetic(c):
    """Rows whose error is the sum of known parts, one per factor still
    present (controller- and omega-dependent), so every share is known."""
    part = lambda f, ctrl, w: (1 + bd.present_factors(c).index(f)) * (2.0 if ctrl == "I" else 1.0) * w
    out = {}
    for v in bd.variants(c):
        left = bd.present_factors(v.config)
        rows = []
        for ctrl in c.run.controllers:
            for w in c.run.omegas:
                err = sum(part(f, ctrl, w) for f in left if f in bd.present_factors(c))
                if v.name == "+hold_prediction":
                    err = 0.5
                fail = ctrl == "I" and w == 3.0 and "joint_limits" in left
                rows.append(dict(controller=ctrl, omega=w, trajectory="circle", mean_px_error=err,
                                 status="joint_limit" if fail else "ok",
                                 failure_time=1.0 if fail else None))
        out[v.name] = rows
    return out, part


def test_the_split_of_a_sum_of_parts_is_exact():
    rows, part = _synthetic(SMALL)
    cells = bd.split(rows, SMALL)
    assert len(cells) == 4
    for cell in cells:
        ctrl, w = cell["controller"], cell["omega"]
        failed = ctrl == "I" and w == 3.0
        for f, r in cell["one_at_a_time"].items():
            if f.startswith("+"):
                continue
            # removing DFC also removes the question of its projector
            gone = set(bd.present_factors(SMALL)) - set(bd.present_factors(bd.remove(SMALL, [f])))
            expect = -sum(part(g, ctrl, w) for g in gone)
            if failed:
                assert r["change"] is None  # a failed faithful cell has no change
            else:
                assert r["change"] == pytest.approx(expect, abs=1e-12)
        for order, steps in cell["chains"].items():
            shares = [s["share"] for s in steps]
            if not failed:
                assert shares == pytest.approx([part(s["removed"], ctrl, w) for s in steps], abs=1e-12)
                assert math.fsum(shares) == pytest.approx(cell["faithful"]["mean_px_error"])
            else:  # shares are defined only between tracked states (after joint_limits goes)
                at = [s["removed"] for s in steps].index("joint_limits")
                assert all(x is None for x in shares[:at + 1])
                assert shares[at + 1:] == pytest.approx(
                    [part(s["removed"], ctrl, w) for s in steps[at + 1:]], abs=1e-12)
    summary = dict(config_path="test", factors=[], orders={o: [] for o in bd.ORDERS}, cells=cells,
                   raises=bd.raises(cells), by_factor=bd.factor_summary(cells), ideal_variant=None,
                   bare_end=dict(variant="loop_first:11", max_mean_px_error_low=0.0,
                                 max_mean_px_error=None, low_omega=2.0, ok=3, cells=4))
    assert bd.raises(cells) == []  # every removal lowers a sum of positive parts
    text = bd.markdown(summary)
    assert "| I @ 3 | JL |" in text and "Nowhere." in text
    assert "| every factor removed | `loop_first:11` | 0 | - | 3 of 4 |" in text
    by = {(r["factor"]): r for r in summary["by_factor"]}
    assert by["joint_limits"]["status_changes"] == 1 and by["camera_rate"]["status_changes"] == 0
    assert by["camera_rate"]["mean_without"] == pytest.approx(
        np.mean([sum(part(f, c, w) for f in bd.present_factors(SMALL) if f != "camera_rate")
                  for c, w in (("M^-2", 1.0), ("I", 1.0), ("M^-2", 3.0))]))


def test_a_budget_is_resummarized_from_its_rows(tmp_path):
    rows, _ = _synthetic(SMALL)
    summary = bd.summarize(SMALL, rows, "test", str(tmp_path))
    assert summary["cells"] == bd.split(rows, SMALL)
    chain = bd.chain(SMALL, "loop_first")
    assert summary["bare_end"]["variant"] == chain[-1][1]
    # along loop_first the image end is the step before the first off-image factor
    first_off = min(i for i, (f, _) in enumerate(chain) if f in bd.WORKSPACE)
    assert summary["image_end"]["variant"] == chain[first_off - 1][1]
    worst = max(r["mean_px_error"] for r in rows[chain[first_off - 1][1]] if r["omega"] <= 2.0)
    assert summary["image_end"]["max_mean_px_error_low"] == worst
    log = [dict(variants=["faithful"], cells=4, run_s=5.0, compilations=1),
           dict(variants=["-dfc"], cells=4, run_s=7.0, compilations=None)]  # a resumed old part
    summary.update(bd._program_totals(log), wall_s=12.0, limit_claims_changed=["(d)"],
                   provenance=dict(code_version="measured"))
    assert summary["programs_run_s"] == 12.0 and summary["compilations"] is None
    bd.write_summary(summary, str(tmp_path), figures=False)
    # a changed analysis: rewrite from the rows, keep what the run measured
    again = bd.resummarize(str(tmp_path), figures=False)
    assert again["cells"] == summary["cells"] and again["wall_s"] == 12.0
    assert again["programs"] == log and again["programs_run_s"] == 12.0
    assert again["limit_claims_changed"] == ["(d)"]
    assert again["measured_provenance"] == dict(code_version="measured")
    assert (tmp_path / "budget.md").read_text().startswith("# Error budget: test")
    # the command: the same files again, no simulation
    from jdvs import cli

    assert cli.main(["budget", "--out", str(tmp_path), "--from-rows"]) == 0
    # rows stored under a name the code now gives to another variant are refused
    data = json.loads((tmp_path / "budget.json").read_text())
    data["variants"][1]["removed"] = ["dfc"]
    (tmp_path / "budget.json").write_text(json.dumps(data))
    with pytest.raises(bd.InputError, match=rf"no rows for the variants \['{data['variants'][1]['name']}'\]"):
        bd.resummarize(str(tmp_path), figures=False)


def test_an_end_counts_statuses_and_skips_failed_cells():
    rows = [dict(trajectory="circle", omega=1.0, mean_px_error=0.5, status="ok", failure_time=None),
            dict(trajectory="circle", omega=2.0, mean_px_error=9.0, status="diverged",
                 failure_time=40.0),
            dict(trajectory="circle", omega=3.0, mean_px_error=2.0, status="ok", failure_time=None),
            dict(trajectory="square", omega=1.0, mean_px_error=None, status="joint_limit",
                 failure_time=3.0)]
    end = bd._end(rows, "x")
    assert end["max_mean_px_error_low"] == 0.5 and end["max_mean_px_error"] == 2.0
    assert end["mean_px_error"] == {"circle": 1.25, "square": None}
    assert (end["ok"], end["cells"]) == (2, 4)
    assert end["statuses"]["diverged"] == 1 and end["statuses"]["joint_limit"] == 1
    assert end["failure_times"] == [3.0, 40.0]
    none = bd._end(rows[1:2], "y")
    assert none["max_mean_px_error_low"] is None and none["failure_times"] == [40.0, 40.0]


def test_raises_finds_a_higher_error_and_a_new_failure():
    rows, _ = _synthetic(SMALL)
    raised = {"-depth_error": ("M^-2", 1.0), "-saturation": ("I", 1.0)}
    for name, (ctrl, w) in raised.items():
        for r in rows[name]:
            if (r["controller"], r["omega"]) == (ctrl, w):
                if name == "-depth_error":
                    r["mean_px_error"] *= 1.5
                else:
                    r["status"], r["failure_time"] = "out_of_view", 1.0
    up = bd.raises(bd.split(rows, SMALL))
    assert {(r["factor"], r["controller"], r["omega"], r["status"]) for r in up} == {
        ("depth_error", "M^-2", 1.0, "ok"), ("saturation", "I", 1.0, "out_of_view")}
