"""Dynamics checked against independent routes (autodiff of energies,
Christoffel symbols, RNEA vs CRBA, energy conservation)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jdvs
from jdvs import dynamics as dyn
from jdvs import integrators, reference, robots
from helpers import assert_rel, random_dh_robot, random_state

TOL = 1e-10


def _cases():
    rng = np.random.default_rng(1234)
    cases = [("paper_3r", robots.paper_3r()), ("puma560", robots.puma560())]
    for n in range(3, 8):
        cases.append((f"random{n}", random_dh_robot(rng, n)))
    return cases


CASES = _cases()
IDS = [c[0] for c in CASES]


def _states(robot, count=4, seed=0):
    rng = np.random.default_rng(seed + robot.n)
    return [random_state(rng, robot.n) for _ in range(count)]


def _per_state(f):
    """f(robot, q, qd, qdd) at every state of a list from _states, as NumPy arrays
    with one row per state. Jitted and vmapped: one compiled program per robot
    (the robot a traced argument) instead of thousands of eager operations, each
    dispatched and compiled on its own, too briefly for the persistent cache."""
    program = jax.jit(jax.vmap(f, in_axes=(None, 0, 0, 0)))

    def run(robot, states):
        stacked = (jnp.asarray(np.stack(x)) for x in zip(*states))
        return jax.tree.map(np.asarray, program(robot, *stacked))

    return run


FRAMES = ("world", "camera")


@_per_state
def _model(robot, q, qd, qdd):
    """The terms under test at one state: one program per robot shared by the tests
    below (compiled once, C and forward_dynamics the costliest); each test adds a
    program for its independent route."""
    kin = dyn.forward_kinematics(robot, q)
    tau = dyn.inverse_dynamics(robot, q, qd, qdd)
    return dict(M=dyn.mass_matrix(robot, q), C=dyn.coriolis_matrix(robot, q, qd),
                G=dyn.gravity_forces(robot, q), bias=dyn.bias_forces(robot, q, qd),
                T=dyn.kinetic_energy(robot, q, qd), tau=tau,
                qdd=dyn.forward_dynamics(robot, q, qd, tau),
                J={f: dyn.jacobian(robot, q, f) for f in FRAMES},
                twist_bias={f: dyn.camera_twist_bias(robot, kin, qd, f) for f in FRAMES})


@_per_state
def _kinetic_hessian(robot, q, qd, qdd):
    return jax.hessian(lambda v: dyn.kinetic_energy(robot, q, v))(qd)


@pytest.mark.parametrize("name,robot", CASES, ids=IDS)
def test_mass_matrix_is_hessian_of_kinetic_energy(name, robot):
    states = _states(robot)
    t, H = _model(robot, states), _kinetic_hessian(robot, states)
    for i, (_, qd, _) in enumerate(states):
        assert_rel(t["M"][i], H[i], TOL, what=f"{name} M vs d2T/dqd2")
        assert_rel(0.5 * qd @ t["M"][i] @ qd, t["T"][i], TOL, what="T")


@pytest.mark.parametrize("name,robot", CASES, ids=IDS)
def test_mass_matrix_symmetric_positive_definite(name, robot):
    for M in _model(robot, _states(robot))["M"]:
        assert_rel(M, M.T, 1e-14, what="symmetry")
        assert np.linalg.eigvalsh(M).min() > 0.0


@_per_state
def _potential_gradient(robot, q, qd, qdd):
    return jax.grad(lambda x: dyn.potential_energy(robot, x))(q)


@pytest.mark.parametrize("name,robot", CASES, ids=IDS)
def test_gravity_is_gradient_of_potential(name, robot):
    states = _states(robot)
    for G, dV in zip(_model(robot, states)["G"], _potential_gradient(robot, states)):
        assert_rel(G, dV, TOL, what=f"{name} G vs dV/dq")


@_per_state
def _mass_matrix_jacobian(robot, q, qd, qdd):
    return jax.jacfwd(lambda x: dyn.mass_matrix(robot, x))(q)  # dM[i, j, k] = dM_ij/dq_k


@pytest.mark.parametrize("name,robot", CASES, ids=IDS)
def test_coriolis_matrix_christoffel_and_bias(name, robot):
    states = _states(robot)
    t, dMs = _model(robot, states), _mass_matrix_jacobian(robot, states)
    for i, ((_, qd, _), dM) in enumerate(zip(states, dMs)):
        C = t["C"][i]
        # explicit Christoffel symbols c_ijk = (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) / 2
        gamma = 0.5 * (dM + np.transpose(dM, (0, 2, 1)) - np.transpose(dM, (2, 1, 0)))
        assert_rel(C, np.einsum("ijk,k->ij", gamma, qd), TOL, what=f"{name} C vs Christoffel")
        cor = t["bias"][i] - t["G"][i]
        assert_rel(C @ qd, cor, TOL, what=f"{name} C qd vs bias - G")


@_per_state
def _model_terms_and_lagrange(robot, q, qd, qdd):
    """model_terms, and M and C qd + G from AD of the energies."""
    T = lambda x, v: dyn.kinetic_energy(robot, x, v)
    mixed = jax.jacfwd(jax.grad(T, argnums=1), argnums=0)(q, qd)
    G = jax.grad(lambda x: dyn.potential_energy(robot, x))(q)
    lagrange = jax.hessian(T, argnums=1)(q, qd), mixed @ qd - jax.grad(T)(q, qd) + G
    return dyn.model_terms(robot, q, qd), lagrange


_kinematics = _per_state(lambda robot, q, qd, qdd: dyn.forward_kinematics(robot, q))


@pytest.mark.parametrize("name,robot", CASES[:2] + CASES[-1:], ids=IDS[:2] + IDS[-1:])
def test_model_terms_equal_the_euler_lagrange_equations(name, robot):
    """model_terms (CRBA and RNEA on one shared forward kinematics, what the loop
    reads) against AD of the energies, which come from link velocities, not M:
    M = d2T/dqd2 and C qd + G = (d2T/dqd dq) qd - dT/dq + dV/dq."""
    states = _states(robot, count=2)
    (terms, (M, bias)), kin = _model_terms_and_lagrange(robot, states), _kinematics(robot, states)
    for i in range(2):
        assert_rel(terms.M[i], M[i], TOL, what=f"{name} M")
        assert_rel(terms.bias[i], bias[i], TOL, what=f"{name} C qd + G")
        for got, want in zip(terms.kinematics, kin):
            assert_rel(got[i], want[i], 1e-13, what=f"{name} kinematics")


@pytest.mark.parametrize("name,robot", CASES, ids=IDS)
def test_rnea_equals_lagrangian_form(name, robot):
    states = _states(robot)
    t = _model(robot, states)
    for i, (_, qd, qdd) in enumerate(states):
        M, C, G = t["M"][i], t["C"][i], t["G"][i]
        assert_rel(t["tau"][i], M @ qdd + C @ qd + G, TOL, what=f"{name} RNEA vs M qdd + C qd + G")
        assert_rel(t["qdd"][i], qdd, 1e-9, what="forward(inverse)")


@_per_state
def _mass_matrix_rate(robot, q, qd, qdd):
    return jax.jvp(lambda x: dyn.mass_matrix(robot, x), (q,), (qd,))[1]


@pytest.mark.parametrize("name,robot", CASES, ids=IDS)
def test_mdot_minus_2c_is_skew(name, robot):
    states = _states(robot)
    for Mdot, C in zip(_mass_matrix_rate(robot, states), _model(robot, states)["C"]):
        N = Mdot - 2.0 * C
        assert_rel(N + N.T, np.zeros_like(N), TOL, floor=max(float(np.linalg.norm(Mdot)), 1e-12),
                   what=f"{name} Mdot - 2C skew")


@_per_state
def _camera_pose_rate(robot, q, qd, qdd):
    return jax.jvp(lambda x: dyn.camera_pose(robot, x), (q,), (qd,))


@pytest.mark.parametrize("name,robot", CASES, ids=IDS)
def test_jacobian_matches_pose_derivative(name, robot):
    """v = d p_cam / dt and [w]x = dR/dt R^T along a random qd (autodiff of FK)."""
    states = _states(robot)
    t, (Ts, dTs) = _model(robot, states), _camera_pose_rate(robot, states)
    for i, (_, qd, _) in enumerate(states):
        T, dT, J, Jc = Ts[i], dTs[i], t["J"]["world"][i], t["J"]["camera"][i]
        assert_rel(J[:3] @ qd, dT[:3, 3], TOL, what="linear")
        W = dT[:3, :3] @ T[:3, :3].T
        w = np.array([W[2, 1], W[0, 2], W[1, 0]])
        assert_rel(J[3:] @ qd, w, TOL, what="angular")
        R = T[:3, :3]
        assert_rel(np.concatenate([R @ Jc[:3], R @ Jc[3:]]), J, TOL, what="camera frame")


@_per_state
def _jacobian_rate(robot, q, qd, qdd):
    return {f: jax.jvp(lambda x: dyn.jacobian(robot, x, f) @ qd, (q,), (qd,))[1] for f in FRAMES}


@pytest.mark.parametrize("name,robot", CASES, ids=IDS)
def test_camera_twist_bias_is_the_jacobian_rate(name, robot):
    """J' qd (the twist's rate at qdd = 0, spatial cross products) equals the
    directional derivative of J(q) qd along qd by forward-mode AD, in both frames."""
    states = _states(robot)
    bias, ad = _model(robot, states)["twist_bias"], _jacobian_rate(robot, states)
    for i in range(len(states)):
        for frame in FRAMES:
            assert_rel(bias[frame][i], ad[frame][i], TOL, what=frame)
    q, qd, _ = states[-1]
    bad_frame = lambda q, qd: dyn.camera_twist_bias(robot, dyn.forward_kinematics(robot, q), qd, "tool")
    with pytest.raises(ValueError, match="frame"):  # raised while tracing: no eager numbers needed
        jax.eval_shape(bad_frame, q, qd)


def test_rk4_step_is_the_fourth_order_taylor_polynomial_on_a_linear_system():
    """On x' = A x (q'' = -K q - C qd, coupled), one RK4 step is exactly
    x+ = (I + hA + (hA)^2/2 + (hA)^3/6 + (hA)^4/24) x, up to rounding; the
    same with the first stage given (qdd0), as the sampled loop passes it."""
    K = np.array([[4.0, -1.0], [-1.0, 9.0]])
    C = np.array([[0.3, 0.0], [0.1, 0.5]])
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-K, -C]])
    acc = lambda t, q, qd: -(jnp.asarray(K) @ q) - jnp.asarray(C) @ qd
    q, qd, h = jnp.asarray([0.3, -0.2]), jnp.asarray([0.5, 0.1]), 0.05
    x = np.concatenate([q, qd])
    hA, term, expect = h * A, x.copy(), x.copy()
    for k in range(1, 5):
        term = hA @ term / k
        expect = expect + term
    for qdd0 in (None, acc(0.0, q, qd)):
        q1, qd1 = integrators.rk4(acc, 0.0, q, qd, h, qdd0=qdd0)
        np.testing.assert_allclose(np.concatenate([q1, qd1]), expect, rtol=0, atol=1e-15)


ENERGY_SECONDS = 10.0
ENERGY_DTS = (1e-3, 5e-4)
_ENERGY_STEPS = int(round(ENERGY_SECONDS / min(ENERGY_DTS)))


@jax.jit
def _energy_trace(robot, q0, dt):
    """Total and kinetic energy after each RK4 step from rest at q0, no torque.

    One program for every state and step size: dt is traced and the scan runs
    the smallest step's length; a larger step's run is the leading part of its
    trace (the scan is causal), so it is the same run as a scan of its own length."""
    tau = jnp.zeros(robot.n)
    acc = lambda t, q, qd: dyn.forward_dynamics(robot, q, qd, tau)

    def step(state, _):
        q, qd = integrators.rk4(acc, 0.0, *state, dt)
        return (q, qd), (dyn.total_energy(robot, q, qd), dyn.kinetic_energy(robot, q, qd))

    qd0 = jnp.zeros(robot.n)
    (_, _), (E, T) = jax.lax.scan(step, (q0, qd0), None, length=_ENERGY_STEPS)
    return E, T, dyn.total_energy(robot, q0, qd0)


def _energy_drift(robot, q0, dt):
    steps = int(round(ENERGY_SECONDS / dt))
    assert steps <= _ENERGY_STEPS
    E, T, E0 = _energy_trace(robot, q0, jnp.asarray(dt, dtype=jnp.float64))
    E, T = E[:steps], T[:steps]
    return float(jnp.max(jnp.abs(E - E0)) / jnp.max(T))


# Three fixed initial states of paper_3r, released from rest under gravity:
# arm horizontal, arm folded near the elbow limit, arm near upright.
ENERGY_STATES = [(0.0, 0.0, 0.0), (0.3, -2.2, 1.5), (1.4, 0.4, -0.8)]


@pytest.mark.parametrize("q0", ENERGY_STATES)
def test_rk4_energy_conservation_fourth_order(q0):
    robot = robots.paper_3r()
    q0 = jnp.asarray(q0, dtype=jnp.float64)
    e1 = _energy_drift(robot, q0, ENERGY_DTS[0])
    assert e1 <= 1e-6, f"RK4 energy error {e1:.2e} at 1 ms"
    # Measured (max over the run, so not exactly 16): 15.7, 17.2, 21.3 for the
    # three states; round-off (~1e-13) is far below the 0.5 ms error (~5e-11).
    ratio = e1 / _energy_drift(robot, q0, ENERGY_DTS[1])
    assert 12.0 < ratio < 24.0, f"halving the step shrank the error {ratio:.1f}x, expected ~16x"


# ---------------------------------------------------------------------------
# Transformations compose: jit, vmap over states and over robot parameters, grad.

PUBLIC = {
    "mass_matrix": lambda r, q, qd, qdd: dyn.mass_matrix(r, q),
    "bias_forces": lambda r, q, qd, qdd: dyn.bias_forces(r, q, qd),
    "gravity_forces": lambda r, q, qd, qdd: dyn.gravity_forces(r, q),
    "coriolis_matrix": lambda r, q, qd, qdd: dyn.coriolis_matrix(r, q, qd),
    "inverse_dynamics": lambda r, q, qd, qdd: dyn.inverse_dynamics(r, q, qd, qdd),
    "forward_dynamics": lambda r, q, qd, qdd: dyn.forward_dynamics(r, q, qd, qdd),
    "kinetic_energy": lambda r, q, qd, qdd: dyn.kinetic_energy(r, q, qd),
    "potential_energy": lambda r, q, qd, qdd: dyn.potential_energy(r, q),
    "jacobian_world": lambda r, q, qd, qdd: dyn.jacobian(r, q, "world"),
    "jacobian_camera": lambda r, q, qd, qdd: dyn.jacobian(r, q, "camera"),
    "camera_pose": lambda r, q, qd, qdd: dyn.forward_kinematics(r, q).camera,
    "camera_twist_bias": lambda r, q, qd, qdd: dyn.camera_twist_bias(
        r, dyn.forward_kinematics(r, q), qd),
}


@pytest.mark.parametrize("fname", sorted(PUBLIC))
def test_jit_vmap_grad(fname):
    f = PUBLIC[fname]
    # 3 joints: composition (jit, vmap over states and robots, grad) does not depend
    # on the chain's size, and the compiles of a 6-joint chain were most of the suite's
    # dynamics time; the values are checked on puma560 and random chains above
    robot = robots.paper_3r()
    rng = np.random.default_rng(7)
    batch = [random_state(rng, robot.n) for _ in range(3)]
    Q, QD, QDD = (jnp.asarray(np.stack(x)) for x in zip(*batch))
    # one eager evaluation against jit; the vmapped programs against the jitted one
    # (eager evaluation runs op by op: most of this test's time when done per member)
    jitted = jax.jit(f)
    assert_rel(jitted(robot, Q[0], QD[0], QDD[0]), f(robot, Q[0], QD[0], QDD[0]), 1e-13, what="jit")
    ref = [jitted(robot, Q[i], QD[i], QDD[i]) for i in range(3)]
    # vmap over states
    out = jax.jit(jax.vmap(f, in_axes=(None, 0, 0, 0)))(robot, Q, QD, QDD)
    for i in range(3):
        assert_rel(out[i], ref[i], 1e-13, what="vmap states")
    # vmap over a batch of robots that differ in masses (one trace, traced leaves)
    masses = jnp.stack([robot.mass * s for s in (0.5, 1.0, 2.0)])
    robots_b = jax.vmap(lambda m: robot.replace(mass=m))(masses)
    outr = jax.jit(jax.vmap(f, in_axes=(0, None, None, None)))(robots_b, Q[0], QD[0], QDD[0])
    for i, s in enumerate((0.5, 1.0, 2.0)):
        assert_rel(outr[i], jitted(robot.replace(mass=robot.mass * s), Q[0], QD[0], QDD[0]), 1e-13,
                   what="vmap masses")
    # grad w.r.t. q and w.r.t. the masses, checked by central differences
    # (jitted: the 4n difference quotients would otherwise run op by op; the grads
    # of the jitted function too, each one program instead of its eager linearisation)
    scalar = jax.jit(lambda r, q: jnp.sum(jnp.sin(f(r, q, QD[0], QDD[0]))))
    gq = jax.jit(jax.grad(scalar, argnums=1))(robot, Q[0])
    gm = jax.jit(jax.grad(lambda m: scalar(robot.replace(mass=m), Q[0])))(robot.mass)
    h = 1e-6
    for k in range(robot.n):
        e = jnp.zeros(robot.n).at[k].set(h)
        fd_q = (scalar(robot, Q[0] + e) - scalar(robot, Q[0] - e)) / (2 * h)
        fd_m = (scalar(robot.replace(mass=robot.mass + e), Q[0])
                - scalar(robot.replace(mass=robot.mass - e), Q[0])) / (2 * h)
        assert abs(gq[k] - fd_q) <= 1e-6 * max(1.0, abs(fd_q)), (k, gq[k], fd_q)
        assert abs(gm[k] - fd_m) <= 1e-6 * max(1.0, abs(fd_m)), (k, gm[k], fd_m)


def test_no_retrace_for_new_numbers():
    robot = robots.paper_3r()
    traces = []

    @jax.jit
    def f(r, q):
        traces.append(1)
        return dyn.mass_matrix(r, q)

    f(robot, jnp.zeros(3))
    f(robot.replace(mass=robot.mass * 2, armature=robot.armature + 1), jnp.ones(3))
    assert len(traces) == 1


# ---------------------------------------------------------------------------
# Validation of concrete inputs.

def _dh_kwargs(**over):
    kw = dict(d=[0.0, 0.0], a=[0.3, 0.2], alpha=[0.0, 0.0], offset=[0.0, 0.0], mass=[1.0, 1.0],
              com=np.zeros((2, 3)), inertia=np.stack([np.eye(3) * 0.01] * 2))
    kw.update(over)
    return kw


@pytest.mark.parametrize("field,value,match", [
    ("mass", [1.0, -1.0], r"mass\[1\]"),
    ("inertia", np.stack([np.eye(3) * 0.01, np.array([[0.01, 0.002, 0], [0, 0.01, 0], [0, 0, 0.01]])]),
     r"inertia\[1\].*symmetric"),
    ("inertia", np.stack([np.eye(3) * 0.01, np.diag([0.01, 0.01, -0.01])]), r"inertia\[1\].*semi-definite"),
    ("inertia", np.stack([np.eye(3) * 0.01, np.diag([0.01, 0.01, 0.05])]), r"inertia\[1\].*triangle"),
    ("com", np.zeros((3, 3)), r"com: expected shape"),
    ("a", [0.3, float("nan")], r"a: contains NaN"),
    ("joint_types", ("revolute", "ball"), r"joint_types\[1\]"),
    ("armature", [0.1, -0.1], r"armature\[1\]"),
    ("base", np.diag([1.0, 1.0, -1.0, 1.0]), r"origin\[0\].*rotation"),
    ("mass", ["x", 1.0], r"mass: expected numbers"),
])
def test_from_dh_rejects_bad_input(field, value, match):
    with pytest.raises(ValueError, match=match):
        jdvs.Robot.from_dh(**_dh_kwargs(**{field: value}))


def test_triangle_check_can_be_skipped_and_zero_mass_is_valid():
    bad = np.stack([np.diag([0.0, 0.35, 0.0]), np.eye(3) * 0.01])
    with pytest.raises(ValueError, match="triangle"):
        jdvs.Robot.from_dh(**_dh_kwargs(inertia=bad, mass=[0.0, 1.0]))
    r = jdvs.Robot.from_dh(**_dh_kwargs(inertia=bad, mass=[0.0, 1.0]), check_triangle=False)
    # jitted: one compiled program instead of op-by-op dispatch
    assert np.isfinite(np.asarray(jax.jit(dyn.mass_matrix)(r, jnp.zeros(2)))).all()


def test_importing_jdvs_enables_float64():
    assert jnp.zeros(1).dtype == jnp.float64


@pytest.mark.parametrize("prismatic_prob", [0.0, 0.5, 1.0])
def test_forward_kinematics_equals_the_product_of_joint_transforms(prismatic_prob):
    """T_i = T_{i-1} origin_i J_i(q_i), J_i = [[Rot(axis_i, q_i), 0], [0, 1]] or
    [[I, axis_i q_i], [0, 1]], as plain 4x4 NumPy products (the first joint is
    prismatic for prismatic_prob = 1)."""
    rng = np.random.default_rng(7)
    robot = random_dh_robot(rng, 5, prismatic_prob=prismatic_prob)
    q = rng.uniform(-np.pi, np.pi, 5)
    origin, axis = np.asarray(robot.origin), np.asarray(robot.axis)
    T, links = np.eye(4), []
    for i in range(robot.n):
        J = np.eye(4)
        if robot.joint_types[i] == jdvs.robot.PRISMATIC:
            J[:3, 3] = axis[i] * q[i]
        else:
            J[:3, :3] = reference._rot(axis[i], q[i])  # the NumPy loop's Rodrigues
        T = T @ origin[i] @ J
        links.append(T)
    kin = jax.jit(dyn.forward_kinematics)(robot, jnp.asarray(q))  # one program, not op by op
    np.testing.assert_allclose(kin.links, np.stack(links), atol=1e-13)
    np.testing.assert_allclose(kin.camera, links[-1] @ np.asarray(robot.tool), atol=1e-13)
