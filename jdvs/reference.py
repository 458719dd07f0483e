"""The hand-written baseline: the paper's closed loop as a Python loop over time.

What a researcher writes without jdvs: at every plant step, the control law
in NumPy (image Jacobian, Udwadia torque with the weight M^-a, null-space
damping) and the dynamics from a rigid-body library, one member at a time.
``jdvs bench`` measures its steps/s as the baseline of every speed ratio, and
tests/test_reference.py holds jdvs's rollout to it (an independent
implementation of the same loop: NumPy linear algebra, Pinocchio or a NumPy
RNEA for the dynamics, a central difference for L_J' qd instead of forward-mode
AD).

Loop (``sim.SimSettings`` defaults, ``control="sampled"``): plant step dt,
torque recomputed every step and held; an image every ``camera_every`` steps,
the law sees the one ``camera_latency`` frames old, its velocity the difference
of the last two, compared with s_d at the image's exposure time; torque
clipped at tau_max; no noise, friction or DFC. Revolute joints only.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jdvs.errors import InputError

BACKENDS = ("pinocchio", "numpy")


@dataclasses.dataclass
class _Arm:
    """Concrete NumPy copies of a Robot's fields."""

    origin: np.ndarray
    axis: np.ndarray
    mass: np.ndarray
    com: np.ndarray
    inertia: np.ndarray
    armature: np.ndarray
    gravity: np.ndarray
    tool: np.ndarray


def _arm(robot) -> _Arm:
    if any(t != "revolute" for t in robot.joint_types):
        raise InputError("reference loop: revolute joints only")
    f = lambda x: np.asarray(x, dtype=np.float64)
    return _Arm(f(robot.origin), f(robot.axis), f(robot.mass), f(robot.com), f(robot.inertia),
                f(robot.armature), f(robot.gravity), f(robot.tool))


def _rot(axis, angle):
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


class NumpyDynamics:
    """Forward kinematics, camera Jacobian, RNEA and M (n + 1 RNEA calls) in NumPy."""

    def __init__(self, robot):
        self.arm = _arm(robot)
        self.n = robot.n

    def links(self, q):
        a, T, out = self.arm, np.eye(4), []
        for i in range(self.n):
            J = np.eye(4)
            J[:3, :3] = _rot(a.axis[i], q[i])
            T = T @ a.origin[i] @ J
            out.append(T)
        return out

    def camera(self, q):
        """(T_world_camera (4, 4), J (6, n) [v; w] in camera axes)."""
        links = self.links(q)
        Tc = links[-1] @ self.arm.tool
        pc = Tc[:3, 3]
        J = np.zeros((6, self.n))
        for i, T in enumerate(links):
            z = T[:3, :3] @ self.arm.axis[i]
            J[:3, i] = np.cross(z, pc - T[:3, 3])
            J[3:, i] = z
        R = Tc[:3, :3]
        return Tc, np.vstack([R.T @ J[:3], R.T @ J[3:]])

    def rnea(self, q, qd, qdd, gravity=True):
        a, links = self.arm, self.links(q)
        w, wd, p_prev = np.zeros(3), np.zeros(3), np.zeros(3)
        acc = -a.gravity if gravity else np.zeros(3)
        f, nm, z, p, c = [], [], [], [], []
        for i, T in enumerate(links):
            R = T[:3, :3]
            z.append(R @ a.axis[i]); p.append(T[:3, 3]); c.append(R @ a.com[i])
            I = R @ a.inertia[i] @ R.T
            r = p[i] - p_prev
            acc = acc + np.cross(wd, r) + np.cross(w, np.cross(w, r))
            wd = wd + z[i] * qdd[i] + np.cross(w, z[i] * qd[i])
            w = w + z[i] * qd[i]
            p_prev = p[i]
            ac = acc + np.cross(wd, c[i]) + np.cross(w, np.cross(w, c[i]))
            f.append(a.mass[i] * ac)
            nm.append(I @ wd + np.cross(w, I @ w))
        tau, F, N = np.zeros(self.n), np.zeros(3), np.zeros(3)
        for i in reversed(range(self.n)):
            lever = p[i + 1] - p[i] if i + 1 < self.n else np.zeros(3)
            N = nm[i] + np.cross(c[i], f[i]) + N + np.cross(lever, F)
            F = f[i] + F
            tau[i] = z[i] @ N
        return tau + a.armature * qdd

    def mass_and_bias(self, q, qd):
        zero = np.zeros(self.n)
        M = np.column_stack([self.rnea(q, zero, e, gravity=False) for e in np.eye(self.n)])
        return 0.5 * (M + M.T), self.rnea(q, qd, zero)


class PinocchioDynamics(NumpyDynamics):
    """The same interface with M, C qd + G and the camera frame from Pinocchio."""

    def __init__(self, robot):
        super().__init__(robot)
        import pinocchio as pin
        self.pin = pin
        a = self.arm
        model = pin.Model()
        parent = 0
        for i in range(self.n):
            placement = pin.SE3(a.origin[i][:3, :3], a.origin[i][:3, 3])
            parent = model.addJoint(parent, pin.JointModelRevoluteUnaligned(a.axis[i]), placement,
                                    f"j{i}")
            model.appendBodyToJoint(parent, pin.Inertia(a.mass[i], a.com[i], a.inertia[i]),
                                    pin.SE3.Identity())
        model.armature = a.armature.copy()
        model.gravity = pin.Motion(a.gravity, np.zeros(3))
        self.frame = model.addFrame(pin.Frame("camera", parent, 0, pin.SE3(a.tool[:3, :3], a.tool[:3, 3]),
                                              pin.FrameType.OP_FRAME))
        self.model, self.data = model, model.createData()

    def camera(self, q):
        pin = self.pin
        pin.computeJointJacobians(self.model, self.data, q)  # runs the forward kinematics too
        pin.updateFramePlacement(self.model, self.data, self.frame)
        J = pin.getFrameJacobian(self.model, self.data, self.frame, pin.LOCAL)
        return self.data.oMf[self.frame].homogeneous, J

    def mass_and_bias(self, q, qd):
        M = self.pin.crba(self.model, self.data, q)
        M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
        return M, self.pin.nonLinearEffects(self.model, self.data, q, qd).copy()


def _features(dyn, cam, q, targets, depth_scale):
    """(s (2k,), L_J (2k, n)) with the controller's depth estimate in L_J."""
    T, Jc = dyn.camera(q)
    p = (targets - T[:3, 3]) @ T[:3, :3]
    X, Y, Z = p[:, 0], p[:, 1], p[:, 2]
    x, y, iz = X / Z, Y / Z, 1.0 / (depth_scale * Z)
    zero = np.zeros_like(x)
    Lu = cam["fu"] * np.stack([-iz, zero, x * iz, x * y, -(1 + x * x), y], 1)
    Lv = cam["fv"] * np.stack([zero, -iz, y * iz, 1 + y * y, -x * y, -x], 1)
    s = np.stack([cam["u0"] + cam["fu"] * x, cam["v0"] + cam["fv"] * y], 1).reshape(-1)
    return s, np.stack([Lu, Lv], 1).reshape(-1, 6) @ Jc


class _Path:
    """A FourierPath's numbers in NumPy (s_d, s_d', s_d'' by the direct sum)."""

    def __init__(self, path):
        self.c, self.a, self.b = (np.asarray(x, dtype=np.float64) for x in
                                  (path.centre, path.cos_coef, path.sin_coef))
        self.omega, self.phase = float(path.omega), float(path.phase)
        self.hw = np.arange(1, self.a.shape[0] + 1) * self.omega

    def desired(self, t):
        th = np.arange(1, self.a.shape[0] + 1) * (self.omega * t + self.phase)
        c, s = np.cos(th), np.sin(th)
        hw = self.hw
        return (self.c + c @ self.a + s @ self.b, (-hw * s) @ self.a + (hw * c) @ self.b,
                (-(hw**2) * c) @ self.a + (-(hw**2) * s) @ self.b)


def _spd_power(M, p):
    lam, V = np.linalg.eigh(M)
    return (V * lam**p) @ V.T


def direct_torque(dyn, cam, q, qd, e, e_dot, sdd, targets, *, a, D, K_P, K_D, k_Dr, depth_scale):
    """Eq. 24 without DFC: tau = R B^+ b + C qd + G - P k_Dr qd (NumPy, pinv)."""
    M, bias = dyn.mass_and_bias(q, qd)
    _, L = _features(dyn, cam, q, targets, depth_scale)
    h = 1e-6 / max(np.linalg.norm(qd), 1e-12)  # central difference of L_J along qd
    Ldot_qd = (_features(dyn, cam, q + h * qd, targets, depth_scale)[1]
               - _features(dyn, cam, q - h * qd, targets, depth_scale)[1]) / (2 * h) @ qd
    b = sdd + K_D * e_dot + K_P * e - Ldot_qd
    R = _spd_power(M, 0.5 * a) / np.sqrt(D)[None, :]
    B = L @ np.linalg.solve(M, R)
    Bp = np.linalg.pinv(B)
    P = R @ (np.eye(len(q)) - Bp @ B) @ np.linalg.inv(R)
    return R @ Bp @ b + bias + P @ (-k_Dr * qd)


def make_loop(robot, camera, params, scenario, settings, *, tau_max, depth_scale=1.0,
              backend: str = "pinocchio"):
    """A function ``run() -> q (steps + 1, n)`` that simulates one member;
    inputs as for jdvs.sim.rollout (unbatched), ``params`` without DFC. All
    conversion to NumPy happens here, so that timing ``run`` times the loop."""
    if backend not in BACKENDS:
        raise InputError(f"backend = {backend!r}: use one of {BACKENDS}")
    if settings.integrator != "semi_implicit_euler" or settings.control != "sampled":
        raise InputError("reference loop: integrator 'semi_implicit_euler', control 'sampled' only")
    st = settings
    dyn = (PinocchioDynamics if backend == "pinocchio" else NumpyDynamics)(robot)
    cam = {k: float(getattr(camera, k)) for k in ("fu", "fv", "u0", "v0")}
    f = lambda x: np.asarray(x, dtype=np.float64)
    gains = dict(a=float(params.a), D=f(params.D), K_P=f(params.K_P), K_D=f(params.K_D),
                 k_Dr=float(params.k_Dr), depth_scale=float(depth_scale))
    targets, path = f(scenario.targets), _Path(scenario.path)
    q0, qd0, tau_max = f(scenario.q0), f(scenario.qd0), f(tau_max)
    frame_dt, dt = st.camera_every * st.dt, st.dt

    def run():
        q, qd = q0.copy(), qd0.copy()
        s0, L0 = _features(dyn, cam, q, targets, 1.0)
        frames = {j: s0 + j * frame_dt * (L0 @ qd) for j in range(-(st.camera_latency + 1), 0)}
        qs = [q.copy()]
        for k in range(st.steps):
            if k % st.camera_every == 0:
                frames[k // st.camera_every] = _features(dyn, cam, q, targets, 1.0)[0]
            j = (k // st.camera_every) - st.camera_latency  # the frame in use
            t_seen = j * frame_dt
            s_dot = (frames[j] - frames[j - 1]) / frame_dt
            sd = path.desired(t_seen)[0]
            sd_dot = path.desired(t_seen - 0.5 * frame_dt)[1]
            sdd = path.desired(k * dt)[2]
            tau = np.clip(direct_torque(dyn, cam, q, qd, sd - frames[j], sd_dot - s_dot, sdd,
                                        targets, **gains), -tau_max, tau_max)
            M, bias = dyn.mass_and_bias(q, qd)
            qd = qd + dt * np.linalg.solve(M, tau - bias)  # semi-implicit Euler
            q = q + dt * qd
            qs.append(q.copy())
        return np.asarray(qs)

    return run
