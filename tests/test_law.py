"""The direct visual law: the image task is met exactly whatever the weight and
null-space terms; controllers batch as data."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jdvs import camera as cam
from jdvs import law as ctl
from jdvs import dynamics as dyn
from jdvs import image_jacobian as ij
from jdvs import robots
from helpers import targets_seen, assert_rel, rel_err

CAMERA = cam.Camera()
WEIGHTS = ("M^-2", "DM^-2", "M^-1", "DM^-1", "I", "D")


# The helpers below are compiled once per robot and shape (and ``which``, static),
# with the robot, the controller's numbers and the state as traced arguments: eager,
# each of their operations would compile and run on its own.


def _setup(name, k):
    robot = {"paper_3r": robots.paper_3r, "puma560": robots.puma560}[name]()
    q0 = jnp.asarray({"paper_3r": [0.4, 1.0, -0.6],
                      "puma560": [0.2, -0.6, 0.4, 0.3, 0.7, -0.2]}[name])
    pix = jnp.asarray([[320.0, 265.0], [200.0, 150.0], [450.0, 330.0]])[:k]
    targets = targets_seen(CAMERA, robot, q0, pix, jnp.asarray([1.0, 0.9, 1.2])[:k])
    return robot, q0, targets


@functools.partial(jax.jit, static_argnames="which")
def _torque(robot, p, inp, targets, which="image"):
    return ctl.direct_visual_torque(robot, CAMERA, p, inp, targets, manipulability_jacobian=which)


@functools.partial(jax.jit, static_argnames="which")
def _manipulability_gradient(robot, q, targets, which):
    return ctl.manipulability_gradient(robot, CAMERA, q, targets, which)


@functools.partial(jax.jit, static_argnames="which")
def _manipulability(robot, q, targets, which):
    return ctl.manipulability(ctl.task_jacobian(robot, CAMERA, q, targets, which))


@jax.jit
def _image_jacobian(robot, q, targets):
    return ij.image_jacobian(robot, CAMERA, q, targets)


@jax.jit
def _model(robot, q, qd, targets):
    """M, C qd + G, L_J and L_J' qd at (q, qd)."""
    L, Ldot_qd = ij.image_jacobian_and_bias(robot, CAMERA, q, qd, targets)
    return dyn.mass_matrix(robot, q), dyn.bias_forces(robot, q, qd), L, Ldot_qd


def _inputs(robot, q0, m, rng, dfc_on=True):
    n = robot.n
    return ctl.ControlInput(
        q=q0 + 0.1 * jnp.asarray(rng.normal(size=n)), qd=jnp.asarray(rng.normal(size=n)),
        e=jnp.asarray(rng.normal(scale=10, size=m)), e_dot=jnp.asarray(rng.normal(scale=20, size=m)),
        sdd_desired=jnp.asarray(rng.normal(scale=100, size=m)),
        qd_delayed=jnp.asarray(rng.normal(size=n)), dfc_available=jnp.asarray(dfc_on),
        q_delayed=q0 + 0.1 * jnp.asarray(rng.normal(size=n)))


@jax.jit
def _law_and_task(robot, p, inp, targets):
    """The law's torque, its singular flag, and the image acceleration it gives
    (L qdd) with the bias L' qd. Compiled once per robot and image size: the
    weights, gains and inputs are traced numbers, so the 6 x 3 x 4 evaluations
    of each (robot, k) reuse one program instead of running op by op."""
    out = ctl.direct_visual_torque(robot, CAMERA, p, inp, targets, manipulability_jacobian="image")
    qdd = dyn.forward_dynamics(robot, inp.q, inp.qd, out.tau)
    L, Ldot_qd = ij.image_jacobian_and_bias(robot, CAMERA, inp.q, inp.qd, targets)
    return out.tau, out.singular, L @ qdd, Ldot_qd


@pytest.mark.parametrize("name,k", [("paper_3r", 1), ("puma560", 2), ("puma560", 3)])
@pytest.mark.parametrize("weight", WEIGHTS)
def test_image_task_met_for_every_weight_and_null_space_term(name, k, weight):
    robot, q0, targets = _setup(name, k)
    rng = np.random.default_rng(11)
    m = 2 * k
    # a manipulability gain that makes |alpha grad w| ~ 1 N m on this robot
    _, g = _manipulability_gradient(robot, q0, targets, "image")
    unit = 1.0 / float(jnp.linalg.norm(g))
    for trial in range(3):
        inp = _inputs(robot, q0, m, rng)
        q_rest = q0 + jnp.asarray(rng.normal(size=robot.n))  # a posture away from the pose
        taus = []
        # the last adds the posture and delayed-position terms (ours) to Eq. 22 and 23
        for k_dr, alpha, lam, projected, k_pr in [(0.0, 0.0, 0.0, True, 0.0), (0.5, 0.0, 0.0, True, 0.0),
                                                   (0.5, 2 * unit, 0.0, True, 0.0),
                                                   (0.2, unit, 3.0, True, 2.0)]:
            p = ctl.make_controller(weight, n=robot.n, m=m, D=np.linspace(2, 1, robot.n), k_Dr=k_dr,
                                    alpha_r=alpha, dfc_gain=lam, dfc_projected=projected, k_Pr=k_pr,
                                    q_rest=q_rest, dfc_position_gain=1.5 * k_pr)
            tau, singular, L_qdd, Ldot_qd = _law_and_task(robot, p, inp, targets)
            assert not bool(singular)
            s_r = inp.sdd_desired + p.K_D * inp.e_dot + p.K_P * inp.e
            assert_rel(L_qdd, s_r - Ldot_qd, 1e-9, what=f"{weight} task")
            taus.append(tau)
        if m < robot.n:  # redundant: the null-space terms do change the torque
            assert rel_err(taus[0], taus[1]) > 1e-6 and rel_err(taus[1], taus[2]) > 1e-6
            assert rel_err(taus[2], taus[3]) > 1e-6


def test_dfc_as_printed_disturbs_the_task_and_projected_does_not():
    robot, q0, targets = _setup("paper_3r", 1)
    inp = _inputs(robot, q0, 2, np.random.default_rng(2))
    M, _, L, Ldot_qd = _model(robot, inp.q, inp.qd, targets)
    res, acc = {}, {}
    for projected in (True, False):
        p = ctl.make_controller("M^-1", n=3, dfc_gain=5.0, dfc_projected=projected)
        acc[projected] = _law_and_task(robot, p, inp, targets)[2]  # L qdd
        s_r = inp.sdd_desired + p.K_D * inp.e_dot + p.K_P * inp.e
        res[projected] = rel_err(acc[projected], s_r - Ldot_qd)
    assert res[True] < 1e-9 and res[False] > 1e-3
    # as printed (Eq. 24), tau_DFC adds exactly L_J M^-1 tau_DFC to the image acceleration
    tau_dfc = M @ (5.0 * (inp.qd_delayed - inp.qd))
    assert bool(inp.dfc_available)
    assert_rel(acc[False] - acc[True], L @ jnp.linalg.solve(M, tau_dfc), 1e-9)


def test_previous_is_image_space_computed_torque_with_joint_damping():
    """``previous_undamped`` is tau = M L^+ (s_r'' - L' qd) + C qd + G (closed
    form with a pseudo-inverse); ``previous`` adds M (I - L^+ L) M^-1 (-k_Dr qd)
    (Eq. 25's projector) and equals M^-2 with DFC, posture and manipulability
    off, whatever they are set to."""
    robot, q0, targets = _setup("paper_3r", 1)
    inp = _inputs(robot, q0, 2, np.random.default_rng(5))
    kw = dict(n=3, k_Dr=1.0, k_Pr=0.3, alpha_r=0.2, dfc_gain=2.0)
    torque = lambda name, **k: _torque(robot, ctl.make_controller(name, **{**kw, **k}), inp, targets,
                                       which=(0, 2, 4)).tau
    M, bias, L, Ldot_qd = _model(robot, inp.q, inp.qd, targets)
    p = ctl.make_controller("previous", **kw)
    s_r = inp.sdd_desired + p.K_D * inp.e_dot + p.K_P * inp.e
    Lp = jnp.linalg.pinv(L)
    undamped = M @ Lp @ (s_r - Ldot_qd) + bias
    assert_rel(torque("previous_undamped"), undamped, 1e-10)
    null = M @ (jnp.eye(3) - Lp @ L) @ jnp.linalg.solve(M, -1.0 * inp.qd)
    assert_rel(torque("previous"), undamped + null, 1e-10)
    assert rel_err(null, jnp.zeros(3)) > 1e-3  # the damping acts at this state
    m2 = torque("M^-2", k_Pr=0.0, alpha_r=0.0, dfc_gain=0.0)
    np.testing.assert_allclose(torque("previous"), m2, rtol=1e-12, atol=1e-12 * float(jnp.abs(m2).max()))


@pytest.mark.parametrize("which", ["image", (0, 2, 4)])
def test_manipulability_gradient_matches_finite_differences(which):
    robot, q0, targets = _setup("paper_3r", 1)
    rng = np.random.default_rng(4)
    for _ in range(3):
        q = q0 + 0.2 * jnp.asarray(rng.normal(size=3))
        w, g = _manipulability_gradient(robot, q, targets, which)
        wf = lambda x: _manipulability(robot, x, targets, which)
        assert_rel(w, wf(q), 1e-12)
        h = 1e-6
        fd = jnp.array([(wf(q + h * e) - wf(q - h * e)) / (2 * h) for e in jnp.eye(3)])
        assert_rel(g, fd, 1e-6, what="grad w")


def test_robot_jacobian_manipulability_is_a1_a2_sin_q2_and_its_sign_acts():
    """On paper_3r's in-plane rows (0, 2, 4) of J_r, w = a1 a2 |sin q2|
    (analytic), and with W = M^-1 (where M^-1 P is positive semi-definite) the
    projected term +alpha_r grad w raises w's rate (grad w . delta qdd > 0),
    the printed sign (-1) lowers it."""
    from jdvs import robots
    robot, q0, targets = _setup("paper_3r", 1)
    a1, a2 = robots.PAPER_3R["a"][:2]
    rng = np.random.default_rng(11)
    for q in [q0, q0 + 0.4 * jnp.asarray(rng.normal(size=3)), jnp.asarray([0.2, -1.1, 0.7])]:
        w, g = _manipulability_gradient(robot, q, targets, (0, 2, 4))
        assert_rel(w, a1 * a2 * abs(np.sin(float(q[1]))), 1e-12)
        assert_rel(g, jnp.asarray([0.0, a1 * a2 * np.cos(float(q[1])) * np.sign(np.sin(float(q[1]))),
                                   0.0]), 1e-6, what="grad w")
        inp = _inputs(robot, q, 2, rng)  # at a state near q: the sign is checked there
        _, g = _manipulability_gradient(robot, inp.q, targets, (0, 2, 4))
        M = _model(robot, inp.q, inp.qd, targets)[0]
        tau = lambda alpha, sign: _torque(
            robot, ctl.make_controller("M^-1", n=3, alpha_r=alpha, manipulability_sign=sign),
            inp, targets, which=(0, 2, 4)).tau
        for sign in (1.0, -1.0):
            dqdd = jnp.linalg.solve(M, tau(0.5, sign) - tau(0.0, sign))
            assert sign * float(g @ dqdd) > 1e-9 * float(jnp.linalg.norm(g) * jnp.linalg.norm(dqdd))


def test_manipulability_gradient_finite_at_singularity():
    robot, _, targets = _setup("paper_3r", 1)
    q_sing = jnp.asarray([0.3, 0.0, 0.0])  # stretched planar arm: planar rows lose rank
    w, g = _manipulability_gradient(robot, q_sing, targets, (0, 2, 4))
    assert float(w) < 1e-8 and bool(jnp.all(jnp.isfinite(g)))
    # and the whole law stays finite with the gradient term on, even differentiated
    p = ctl.make_controller("M^-2", n=3, alpha_r=1.0)
    inp = ctl.ControlInput(q_sing, jnp.ones(3), jnp.ones(2), jnp.ones(2), jnp.ones(2), jnp.zeros(3),
                           jnp.asarray(False))

    def summed_torque(q):
        tau = ctl.direct_visual_torque(robot, CAMERA, p, inp._replace(q=q), targets,
                                       manipulability_jacobian=(0, 2, 4)).tau
        return jnp.sum(tau), tau

    # the torque and its gradient in q from one compiled program (eager: op by op)
    (_, tau), gq = jax.jit(jax.value_and_grad(summed_torque, has_aux=True))(q_sing)
    assert bool(jnp.all(jnp.isfinite(tau)))
    assert bool(jnp.all(jnp.isfinite(gq)))


def test_singular_image_jacobian_flagged_and_finite():
    """Stretched arm (q2 = q3 = 0) cannot translate along its line; with the
    feature on the image row v = v0 (the camera's x axis, along the arm) the
    remaining twists move it along one image direction only: rank L_J = 1."""
    robot, _, _ = _setup("paper_3r", 1)
    q = jnp.asarray([0.3, 0.0, 0.0])
    targets = targets_seen(CAMERA, robot, q, jnp.asarray([[400.0, 225.0]]), jnp.asarray([1.0]))
    sv = jnp.linalg.svd(_image_jacobian(robot, q, targets), compute_uv=False)
    assert float(sv[-1] / sv[0]) < 1e-12
    p = ctl.make_controller("M^-2", n=3)
    inp = ctl.ControlInput(q, jnp.zeros(3), jnp.ones(2), jnp.ones(2), jnp.ones(2), jnp.zeros(3),
                           jnp.asarray(False))
    out = _torque(robot, p, inp, targets)
    assert bool(out.singular) and bool(jnp.all(jnp.isfinite(out.tau)))
    # slightly away from it the exact law is back
    q_ok = q.at[1].set(0.3)
    out_ok = _torque(robot, p, inp._replace(q=q_ok), targets)
    assert not bool(out_ok.singular)


def test_all_controllers_in_one_vmapped_call_equal_separate_calls():
    robot, q0, targets = _setup("paper_3r", 1)
    inp = _inputs(robot, q0, 2, np.random.default_rng(9))
    names = ctl.CONTROLLER_NAMES
    ps = [ctl.make_controller(nm, n=3, k_Dr=0.3, alpha_r=1e-6, dfc_gain=1.5) for nm in names]
    batch = ctl.stack_controllers(ps)
    f = jax.jit(jax.vmap(lambda p: ctl.direct_visual_torque(robot, CAMERA, p, inp, targets).tau))
    taus = f(batch)
    for i, p in enumerate(ps):
        single = _law_and_task(robot, p, inp, targets)[0]  # one at a time, not vmapped
        np.testing.assert_allclose(taus[i], single, rtol=1e-12, atol=1e-12 * float(jnp.abs(single).max()))
    # they are genuinely different controllers
    assert min(rel_err(taus[i], taus[j]) for i in range(len(names)) for j in range(i)) > 1e-6


def test_bad_controller_parameters_are_named():
    with pytest.raises(ValueError, match="K_P"):
        ctl.make_controller("M^-2", n=3, K_P=-1.0)
    with pytest.raises(ValueError, match="controller"):
        ctl.make_controller("M^-3", n=3)
    with pytest.raises(ValueError, match="dfc_delay"):
        ctl.make_controller("M^-2", n=3, dfc_delay=-1.0)
