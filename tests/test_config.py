"""Configs: the shipped files load, bad keys and values are caught with a
clear one-line message (that ideal.toml is the Eq. 18 loop: test_sim)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from jdvs import config, sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, "configs", "paper.toml")
ABLATION = os.path.join(ROOT, "configs", "paper_no_dfc.toml")
IDEAL = os.path.join(ROOT, "configs", "ideal.toml")


def _write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return str(p)


def test_shipped_configs_load_with_the_paper_values():
    c = config.load(PAPER)
    assert (c.controller.K_P, c.controller.K_D) == ((0.1,), (0.5,))
    assert c.controller.D == (2.0, 1.0, 1.0)
    assert c.run.omegas == (0.5, 1.0, 2.0, 3.0)
    assert len(c.run.controllers) == 7
    # the paper's experiment: chaos compensation (DFC as printed, Eq. 21 on J_r) and
    # at least 20 periods of the slowest speed
    cr = c.controller
    assert cr.dfc_gain > 0 and cr.alpha_r > 0 and not cr.dfc_projected
    assert (cr.manipulability_jacobian, cr.manipulability_rows) == ("robot", (0, 2, 4))
    assert c.run.duration >= 20 * 2 * np.pi / min(c.run.omegas) and c.robot.joint_limits
    a = config.load(ABLATION)
    assert a.controller.dfc_gain == a.controller.alpha_r == 0.0
    assert "previous_undamped" in a.run.controllers
    assert (c.camera.fu, c.camera.fv, c.camera.u0, c.camera.v0) == (1082.3, 1073.7, 298.0, 225.0)
    assert c.camera.rate_hz == 200.0
    i = config.load(IDEAL)
    assert i.run.control == "continuous"
    assert i.realism == config.RealismConfig()  # every non-ideality at its (off) default


def test_misspelt_key_suggests_the_right_one(tmp_path):
    path = _write(tmp_path, "[controller]\nK_p = 0.1\n")
    with pytest.raises(config.ConfigError) as err:
        config.load(path)
    msg = str(err.value)
    assert "'K_p'" in msg and "did you mean 'K_P'" in msg and "\n" not in msg
    with pytest.raises(config.ConfigError, match="did you mean 'realism'"):
        config.from_dict({"realsim": {}})


@pytest.mark.parametrize("text, key", [
    ("[controller]\nK_P = -1.0\n", r"\[controller\] K_P = -1.0: must be >= 0"),
    ("[controller]\nD = [2.0, 0.0, 1.0]\n", r"\[controller\] D = 0.0: must be > 0"),
    ("[run]\nintegrator = 'euler'\n", r"\[run\] integrator = 'euler': use one of"),
    ("[run]\nseeds = 1.5\n", r"\[run\] seeds = 1.5: expected an integer"),
    ("[camera]\nrate_hz = 300.0\n", r"\[camera\] rate_hz = 300.0: its period must be a whole number"),
    ("[run]\nomegas = []\n", r"\[run\] omegas: must not be empty"),
    ("[realism]\npixel_noise_std = 'big'\n", r"\[realism\] pixel_noise_std = 'big': expected a number"),
    ("[run]\ntransient = 30.0\nduration = 20.0\n", r"transient = 30.0: must be < duration"),
])
def test_bad_values_name_the_key_and_the_range(tmp_path, text, key):
    with pytest.raises(config.ConfigError, match=key):
        config.load(_write(tmp_path, text))


def test_manipulability_rows_that_are_identically_singular_are_refused():
    """paper_3r moves in its x-z plane: v_y (1), w_x (3), w_z (5) are zero at
    every pose, and four rows exceed the three joints."""
    c = config.load(PAPER)
    for rows in [(1, 3, 5), (0, 2, 3), (0, 2, 4, 1), (0, 0, 2)]:
        bad = config.replace(c, "controller", manipulability_rows=rows)
        with pytest.raises(config.ConfigError, match=r"\[controller\] manipulability_rows = "):
            sweep.build(bad)
    with pytest.raises(config.ConfigError, match=r"manipulability_rows = 6: must be <= 5"):
        config.from_dict({"controller": {"manipulability_rows": [0, 2, 6]}})
    ok = sweep.build(config.replace(c, "controller", manipulability_rows=(0, 2)),
                     trajectories=["circle"])
    assert ok.settings.manipulability == (0, 2)


def test_per_joint_lengths_are_checked_when_building(tmp_path):
    c = config.load(_write(tmp_path, "[realism]\ntau_max = [1.0, 2.0]\n"))
    with pytest.raises(config.ConfigError, match=r"tau_max: expected 1 or 3 values"):
        sweep.build(c)


def test_config_round_trips_through_its_echo():
    c = config.load(PAPER)
    assert config.from_echo(config.to_dict(c)) == c
    c2 = config.replace(c, "controller", K_P=0.3)
    assert c2.controller.K_P == (0.3,) and c2.run == c.run
