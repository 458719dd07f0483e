"""Any arm, any target from a config: presets and URDF arms with their camera
mounts, k-point patterns and their desired paths, and the per-robot checks."""

import os
import tomllib
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jdvs
from jdvs import batch as bt
from jdvs import camera as cam
from jdvs import config as cfgmod
from jdvs import dynamics as dyn
from jdvs import image_jacobian as ij
from jdvs import robots, runner, sim
from jdvs import trajectories as tr
from jdvs import transforms as tf

from helpers import require_pinocchio

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
URDF_EXAMPLE = os.path.join(ROOT, "configs", "urdf_example.toml")


def _config(text: str) -> cfgmod.Config:
    return cfgmod.loads(text)


PUMA2 = """
[robot]
preset = "puma560"
[target]
points = [[0.0, 0.0, 0.0], [0.06, 0.0, 0.0]]
[controller]
D = [1.0]
[run]
path_scale = 0.6
"""

PANDA3 = """
[robot]
preset = "panda"
[target]
points = [[0.0, 0.0, 0.0], [0.04, 0.0, 0.0], [0.0, 0.04, 0.0]]
[camera]
depth = 0.5
[controller]
D = [1.0]
[run]
path_scale = 0.6
"""


def test_urdf_robot_from_a_config_matches_pinocchio_on_the_same_file():
    """The config's URDF arm (jdvs's own parser, the camera mount and armature
    of the config) against Pinocchio's model of the file, another parser and
    dynamics: mass matrix, gravity torque and camera pose at random poses, and
    the joint limits and efforts."""
    pin = require_pinocchio()
    c = cfgmod.load(URDF_EXAMPLE)
    arm = bt.arm_from_config(c)
    np.testing.assert_array_equal(arm.home, c.robot.home)
    ref = pin.buildModelFromUrdf(os.path.join(ROOT, "jdvs", "data", "panda.urdf"))
    assert tuple(ref.names[1:]) == arm.model.joint_names
    np.testing.assert_array_equal(arm.joint_limits, np.stack(
        [ref.lowerPositionLimit, ref.upperPositionLimit], axis=1))
    np.testing.assert_array_equal(arm.tau_max, ref.effortLimit)
    ref.armature = np.asarray(c.robot.armature, dtype=float)  # rotor inertia, not in the URDF
    data = ref.createData()
    # the camera: panda_link8 (the flange) moved by the config's mount
    mount = tf.np_trans(*c.robot.camera_xyz)
    mount[:3, :3] = tf.np_rpy(*c.robot.camera_rpy)
    flange = ref.getFrameId("panda_link8")
    rng = np.random.default_rng(3)
    qs = np.stack([arm.home] + [rng.uniform(arm.joint_limits[:, 0], arm.joint_limits[:, 1])
                                for _ in range(3)])
    model = arm.model
    M, G, X = jax.jit(jax.vmap(lambda q: (dyn.mass_matrix(model, q), dyn.gravity_forces(model, q),
                                          dyn.camera_pose(model, q))))(jnp.asarray(qs))
    for i, q in enumerate(qs):
        M_ref = pin.crba(ref, data, q)
        M_ref = np.triu(M_ref) + np.triu(M_ref, 1).T  # some versions fill the upper triangle only
        np.testing.assert_allclose(M[i], M_ref, rtol=1e-10, atol=1e-12, err_msg=f"M at {q}")
        np.testing.assert_allclose(G[i], pin.computeGeneralizedGravity(ref, data, q), rtol=1e-10,
                                   atol=1e-10, err_msg=f"G at {q}")
        pin.framesForwardKinematics(ref, data, q)
        np.testing.assert_allclose(X[i], data.oMf[flange].homogeneous @ mount, rtol=0, atol=1e-12,
                                   err_msg=f"camera pose at {q}")


def test_urdf_path_is_relative_to_the_config_file_and_saved_relative_to_the_new_one(tmp_path):
    """The shipped example names the package's URDF (jdvs:data/...); a user's
    relative path is read from the config's folder and saved relative to the new one."""
    c = cfgmod.load(URDF_EXAMPLE)
    assert os.path.samefile(cfgmod.urdf_file(c.robot.urdf), os.path.join(ROOT, "jdvs", "data", "panda.urdf"))
    (tmp_path / "mine").mkdir()
    own = cfgmod.replace(c, "robot", urdf=cfgmod.urdf_file(c.robot.urdf))  # absolute
    cfgmod.save(own, str(tmp_path / "mine" / "arm.toml"))
    assert not tomllib.loads((tmp_path / "mine" / "arm.toml").read_text())["robot"]["urdf"].startswith("/")
    mine = cfgmod.load(str(tmp_path / "mine" / "arm.toml"))
    assert os.path.samefile(mine.robot.urdf, cfgmod.urdf_file(c.robot.urdf))
    saved = cfgmod.save(mine, str(tmp_path / "deep" / "copy.toml"))
    again = cfgmod.load(saved)
    assert os.path.samefile(again.robot.urdf, mine.robot.urdf)
    assert bt.arm_from_config(again).model.n == 7


@pytest.mark.parametrize("k", [2, 3])
def test_k_point_path_keeps_each_offset_and_stacks_u1_v1_u2_v2(k):
    pts = [[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, -0.03, 0.0]][:k]
    c = cfgmod.replace(_config(PANDA3), "target", points=pts)
    camera = bt.camera_from_config(c)
    one = bt.path_from_config(cfgmod.replace(c, "target", points=[[0.0, 0.0, 0.0]]), "circle", 1.5)
    many = bt.path_from_config(c, "circle", 1.5)
    t = jnp.linspace(0.0, 5.0, 11)
    p = np.asarray(jax.vmap(lambda x: tr.desired(one, x)[0])(t))            # (T, 2)
    s = np.asarray(jax.vmap(lambda x: tr.desired(many, x)[0])(t))           # (T, 2k)
    assert s.shape == (11, 2 * k)
    # independent: the offsets by the pinhole model at depth 0.5 m, the target facing the camera
    fu, fv = c.camera.fu, c.camera.fv
    x0 = (p[0] - [c.camera.u0, c.camera.v0]) / [fu, fv]
    for i, P in enumerate(np.asarray(pts)):
        d = np.array([fu, fv]) * ((x0 * 0.5 + P[:2]) / 0.5 - x0)
        np.testing.assert_allclose(s[:, 2 * i:2 * i + 2], p + d, atol=1e-9)
    # the scenario starts every point on its path, in the same stacking, on the arm's camera
    arm = bt.arm_from_config(c)
    scen = bt.scenario_from_config(c, arm, camera, "circle", 1.5)
    f = ij.image_features(arm.model, camera, scen.q0, scen.targets)
    np.testing.assert_allclose(np.asarray(f.s), s[0], atol=1e-9)


def test_rolled_pattern_is_a_camera_motion_in_normalised_coordinates():
    """With a roll the pattern turns about its first point in normalised image
    coordinates: exactly the image of a camera that translates parallel to the
    target plane and turns about its optical axis (checked by projecting the
    points through that camera: an independent construction of the path)."""
    A = 0.4
    c = cfgmod.replace(cfgmod.replace(_config(PANDA3), "target", roll_amplitude=A), "camera", fv=900.0)
    camera = bt.camera_from_config(c)
    path = bt.path_from_config(c, "circle", 1.0)
    ref = bt.path_from_config(cfgmod.replace(c, "target", points=[[0.0, 0.0, 0.0]]), "circle", 1.0)
    K = np.asarray(cam.intrinsic_matrix(camera))
    depth = c.camera.depth
    p0 = np.asarray(tr.desired(ref, 0.0)[0])
    P = depth * np.linalg.solve(K, [*p0, 1.0]) + np.asarray(c.target.points)  # (k, 3), camera at home
    for t in np.linspace(0.0, 6.0, 13):
        theta = A * np.sin(1.0 * t + float(ref.phase))
        Rz = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
        # camera translated by c_t in the plane and turned by -theta: the first point lands on p(t)
        x_t = np.linalg.solve(K, [*np.asarray(tr.desired(ref, t)[0]), 1.0])
        c_t = P[0] - Rz.T @ (depth * x_t)
        seen = (Rz @ (P - c_t).T).T
        uv = (K @ (seen / seen[:, 2:3]).T).T[:, :2]
        np.testing.assert_allclose(np.asarray(tr.desired(path, t)[0]).reshape(-1, 2), uv, atol=1e-9)


def test_pixel_error_is_the_mean_over_points_of_each_points_euclidean_error():
    e = jnp.asarray([3.0, 4.0, 0.0, 0.0, -6.0, 8.0])  # point errors 5, 0, 10 px
    assert float(sim._pixel_error(e)) == pytest.approx(5.0, rel=1e-15)
    # the gradient at a point with zero error is finite (no NaN from the norm)
    g = jax.grad(sim._pixel_error)(e)
    assert np.all(np.isfinite(np.asarray(g)))


def _one_line_error(text_or_config, match: str, fn=None):
    c = _config(text_or_config) if isinstance(text_or_config, str) else text_or_config
    with pytest.raises(cfgmod.ConfigError) as info:
        (fn or (lambda cc: bt.check_task(cc, bt.arm_from_config(cc), bt.camera_from_config(cc))))(c)
    msg = str(info.value)
    assert "\n" not in msg and match in msg, msg
    return msg


@pytest.mark.parametrize("section,key,value,match", [
    ("robot", "home", [0.0, 0.1, 0.2], "[robot] home"),
    ("controller", "D", [1.0, 2.0], "[controller] D"),
    ("realism", "tau_max", [1.0, 2.0, 3.0], "[realism] tau_max"),
    ("realism", "friction_viscous", [0.1, 0.1], "[realism] friction_viscous"),
    ("realism", "friction_coulomb", [0.1, 0.1], "[realism] friction_coulomb"),
    ("robot", "armature", [0.1, 0.1], "[robot] armature"),
    ("start", "offset_px", [1.0, 2.0, 3.0], "[start] offset_px"),
    ("controller", "K_P", [0.1, 0.1, 0.1], "[controller] K_P"),
    ("controller", "K_D", [0.5] * 6, "[controller] K_D"),
])
def test_per_robot_lengths_give_one_line_errors_naming_the_key(section, key, value, match):
    c = cfgmod.replace(_config(PUMA2), section, **{key: value})
    _one_line_error(c, match)


def test_points_out_of_the_image_or_behind_the_camera_are_named():
    far = cfgmod.replace(_config(PUMA2), "target", points=[[0, 0, 0], [0.3, 0, 0]])
    assert "[target] points[1]" in _one_line_error(far, "leaves the")
    behind = cfgmod.replace(_config(PUMA2), "target", points=[[0, 0, 0], [0, 0.01, -1.5]])
    assert "[target] points[1]" in _one_line_error(behind, "behind")


def test_bad_urdf_and_missing_tip_link_name_the_key(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot><link name='a'/>")
    c = _config(f'[robot]\nurdf = "{bad}"\ntip_link = "a"\n')
    _one_line_error(c, "[robot] urdf", fn=bt.arm_from_config)
    urdf = os.path.join(ROOT, "jdvs", "data", "panda.urdf")
    c = _config(f'[robot]\nurdf = "{urdf}"\ntip_link = "flange"\n')
    assert "tip_link 'flange'" in _one_line_error(c, "[robot] urdf", fn=bt.arm_from_config)
    with pytest.raises(cfgmod.ConfigError, match=r"\[robot\] tip_link"):
        _config(f'[robot]\nurdf = "{urdf}"\n')
    with pytest.raises(cfgmod.ConfigError, match="give one of them"):
        _config(f'[robot]\npreset = "panda"\nurdf = "{urdf}"\ntip_link = "panda_link8"\n')


def test_dependent_features_are_a_rank_error_and_no_redundancy_a_warning():
    # the planar 3R arm cannot move two points independently: rank(L_J) = 3 < 4
    c = _config('[target]\npoints = [[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]]\n[robot]\nhome = [-0.3, 2.2, 0.5]')
    assert "rank 3 < 4" in _one_line_error(c, "[target] points")
    # the Puma's 6 joints and 3 points: full rank, nothing left for the null space
    c3 = cfgmod.replace(_config(PUMA2), "target", points=[[0, 0, 0], [0.06, 0, 0], [0, 0.06, 0]])
    with pytest.warns(bt.NoRedundancyWarning, match="redundancy 0"):
        info = bt.check_task(c3, bt.arm_from_config(c3), bt.camera_from_config(c3))
    assert (info.n, info.k, info.rank) == (6, 3, 6)
    with warnings.catch_warnings():
        warnings.simplefilter("error", bt.NoRedundancyWarning)
        info = bt.check_task(_config(PANDA3), bt.arm_from_config(_config(PANDA3)),
                             bt.camera_from_config(_config(PANDA3)))
    assert info.redundancy == 1 and "redundancy 1" in str(info)


def test_every_preset_builds_with_its_own_pose_and_limits():
    for name, preset in robots.PRESETS.items():
        c = cfgmod.replace(_config(""), "robot", preset=name)
        arm = bt.arm_from_config(c)
        assert arm.model.n == len(preset.home) and np.array_equal(arm.home, preset.home)
        assert dyn.mass_matrix(arm.model, jnp.asarray(arm.home)).shape == (arm.model.n,) * 2


def _short(c: cfgmod.Config) -> cfgmod.Config:
    """A few plant steps of two controllers, every step recorded (one compiled program)."""
    return cfgmod.replace(c, "run", duration=0.03, record_dt=0.001, controllers=["M^-2", "I"],
                          omegas=[1.0], trajectories=["circle"], transient_periods=0.0)


def test_urdf_config_runs_the_same_trajectories_as_the_python_robot(tmp_path):
    # the XLA program: it takes the model as data, so that numbers from elsewhere reuse it
    # (the generated kernel writes the model into its code)
    c = cfgmod.replace(_short(cfgmod.load(URDF_EXAMPLE)), "run", engine="xla")
    from_config = bt.build(c)
    mount = tf.np_trans(*c.robot.camera_xyz)
    mount[:3, :3] = tf.np_rpy(*c.robot.camera_rpy)
    python = jdvs.Robot.from_urdf(os.path.join(ROOT, "jdvs", "data", "panda.urdf"),
                                  tip_link="panda_link8", camera=mount,
                                  armature=np.asarray(c.robot.armature))
    by_hand = from_config._replace(model=python, plant=bt.stack([python] * 2))
    a = runner.run(from_config, progress=False)
    b = runner.run(by_hand, progress=False)
    assert b.compilations == 0  # the same program: only the numbers came from elsewhere
    for name in ("q", "qd", "tau", "s"):
        np.testing.assert_allclose(getattr(a.trace, name), getattr(b.trace, name), rtol=0,
                                   atol=1e-12)
    assert np.all(np.asarray(a.metrics.status) == 0)
    # the sweep job on the same program: files, rows, the task line, the pixel error
    s = jdvs.sweep.run_sweep(c, str(tmp_path), progress=False)
    assert s["task"] == dict(robot="panda.urdf", joints=7, points=2, image_rows=4, rank=4,
                             redundancy=3) and s["compilations"] == 0
    rows = jdvs.sweep.read_csv(str(tmp_path / "sweep.csv"))
    assert [r["controller"] for r in rows] == ["M^-2", "I"] and rows[0]["trajectory"] == "circle"
    assert "redundancy 3" in (tmp_path / "sweep.md").read_text()
    assert {"image_paths_circle.png", "arm_circle.png", "sweep.json"} <= set(os.listdir(tmp_path))
    # mean_px_error: over the plant steps, the mean over points of each point's |e_i|
    e = a.trace.e.reshape(2, a.trace.e.shape[1], 2, 2)
    np.testing.assert_allclose(a.metrics.mean_px_error,
                               np.linalg.norm(e, axis=-1).mean(axis=(1, 2)), rtol=1e-12)


def test_cholesky_factor_runs_the_same_loop_as_the_eigendecomposition():
    """Two ways to form R with R R^T = W^-1 (factor independence of Udwadia's
    law): the whole sampled loop gives the same trajectories."""
    c = cfgmod.replace(_config(""), "run", duration=0.05, record_dt=0.01, omegas=[1.0],
                       trajectories=["circle"], controllers=["M^-2", "DM^-2", "M^-1", "I", "D"])
    eigh = runner.run(bt.build(c), progress=False)
    chol = runner.run(bt.build(cfgmod.replace(c, "run", weight_factor="cholesky")), progress=False)
    np.testing.assert_allclose(chol.trace.q, eigh.trace.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(chol.trace.tau, eigh.trace.tau, rtol=1e-9, atol=1e-9)
    with pytest.raises(cfgmod.ConfigError, match=r'\[run\] weight_factor = .cholesky.*use weight_factor = "eigh"') as info:
        bt.build(cfgmod.replace(c, "run", weight_factor="cholesky", controllers=["DM^-1"]))
    assert "\n" not in str(info.value)
