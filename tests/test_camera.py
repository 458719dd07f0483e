"""Tests of jdvs.camera: projection, validity mask, interaction matrix.

The interaction matrix is checked two independent ways: against the closed
form typed out here, and against finite differences of ``project`` when the
camera frame moves by the SE(3) exponential of a body twist (a hand-written
exponential, itself checked against the matrix power series).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jdvs  # noqa: F401  (turns on float64)
from jdvs.camera import (Camera, back_project, interaction_matrix, intrinsic_matrix, point_in_camera,
                         project)

FU, FV, U0, V0, W, H = 1082.3, 1073.7, 298.0, 225.0, 640.0, 480.0


# --------------------------------------------------------------------------
# Helpers (numpy, independent of the module under test).

def hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def exp_se3(xi):
    """exp of the 4x4 twist matrix [[hat(w), v], [0, 0]], xi = (v, w)."""
    v, w = np.asarray(xi[:3], float), np.asarray(xi[3:], float)
    th = np.linalg.norm(w)
    Wm = hat(w)
    if th < 1e-12:
        R, V = np.eye(3) + Wm, np.eye(3) + 0.5 * Wm
    else:
        a, b, c = np.sin(th) / th, (1 - np.cos(th)) / th**2, (th - np.sin(th)) / th**3
        R = np.eye(3) + a * Wm + b * Wm @ Wm
        V = np.eye(3) + b * Wm + c * Wm @ Wm
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, V @ v
    return T


def random_rotation(rng):
    return exp_se3(np.concatenate([np.zeros(3), rng.normal(size=3)]))[:3, :3]


def random_scene(rng, k=4, width=W, height=H, fu=FU, fv=FV, u0=U0, v0=V0):
    """A random camera pose and k world points that project inside the image."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = random_rotation(rng), rng.normal(size=3)
    Z = rng.uniform(0.5, 2.0, size=k)
    u = rng.uniform(0.1 * width, 0.9 * width, size=k)
    v = rng.uniform(0.1 * height, 0.9 * height, size=k)
    p_c = np.stack([(u - u0) / fu * Z, (v - v0) / fv * Z, Z], axis=1)
    p_w = p_c @ T[:3, :3].T + T[:3, 3]
    return T, p_w, np.stack([u, v], axis=1), Z


def closed_form_L(fu, fv, u0, v0, uv, Z):
    rows = []
    for (u, v), z in zip(uv, Z):
        x, y = (u - u0) / fu, (v - v0) / fv
        rows.append([-fu / z, 0, fu * x / z, fu * x * y, -fu * (1 + x * x), fu * y])
        rows.append([0, -fv / z, fv * y / z, fv * (1 + y * y), -fv * x * y, -fv * x])
    return np.array(rows)


def test_exp_se3_matches_power_series():
    # Guards the finite-difference reference below.
    rng = np.random.default_rng(0)
    xi = rng.normal(size=6)
    A = np.zeros((4, 4))
    A[:3, :3], A[:3, 3] = hat(xi[3:]), xi[:3]
    S, term = np.eye(4), np.eye(4)
    for j in range(1, 40):
        term = term @ A / j
        S = S + term
    np.testing.assert_allclose(exp_se3(xi), S, atol=1e-12)


# --------------------------------------------------------------------------
# 0. Defaults and the projection formula.

def test_defaults_are_the_papers_camera():
    cam = Camera()
    got = [float(getattr(cam, f)) for f in ("fu", "fv", "u0", "v0", "width", "height")]
    assert got == [FU, FV, U0, V0, W, H]
    assert cam.fu.dtype == jnp.float64
    created = Camera.create()
    assert all(float(getattr(created, f)) == g
               for f, g in zip(("fu", "fv", "u0", "v0", "width", "height"), got))
    np.testing.assert_array_equal(intrinsic_matrix(cam), [[FU, 0, U0], [0, FV, V0], [0, 0, 1]])


def test_projection_recovers_the_generated_pixels():
    rng = np.random.default_rng(1)
    cam = Camera()
    T, P, uv_true, Z_true = random_scene(rng, k=6)
    uv, Z, valid = project(cam, jnp.asarray(T), jnp.asarray(P))
    np.testing.assert_allclose(uv, uv_true, rtol=0, atol=1e-9)
    np.testing.assert_allclose(Z, Z_true, rtol=0, atol=1e-12)
    assert bool(valid.all())
    np.testing.assert_allclose(point_in_camera(jnp.asarray(T), jnp.asarray(P))[:, 2], Z_true,
                               atol=1e-12)


def test_back_projection_gives_the_generated_points():
    """back_project inverts the pinhole model: the pixels and depths of a
    scene built in numpy (random_scene) give back its world points to
    rounding (1e-12 of the scene's size: a shift of 1e-6 m is far outside),
    at a camera with fu != fv and its own principal point."""
    rng = np.random.default_rng(8)
    intr = dict(fu=900.0, fv=1300.0, u0=310.0, v0=200.0)
    cam = Camera.create(**intr)
    T, P, uv, Z = random_scene(rng, k=5, **intr)
    np.testing.assert_allclose(back_project(cam, jnp.asarray(T), jnp.asarray(uv), jnp.asarray(Z)), P,
                               rtol=0, atol=1e-12 * max(1.0, float(np.abs(P).max())))


# --------------------------------------------------------------------------
# 1. Closed form, fu != fv.

def test_interaction_matrix_matches_closed_form():
    rng = np.random.default_rng(2)
    cam = Camera.create(fu=900.0, fv=1300.0, u0=310.0, v0=200.0)
    uv = rng.uniform([0, 0], [W, H], size=(4, 2))
    Z = rng.uniform(0.3, 3.0, size=4)
    L = interaction_matrix(cam, jnp.asarray(uv), jnp.asarray(Z))
    assert L.shape == (8, 6)
    np.testing.assert_allclose(L, closed_form_L(900.0, 1300.0, 310.0, 200.0, uv, Z),
                               rtol=1e-14, atol=1e-12)


# --------------------------------------------------------------------------
# 2. Finite differences of project under camera-frame twists.

@pytest.mark.parametrize("seed", [3, 4, 5])
def test_interaction_matrix_matches_finite_differences_of_project(seed):
    rng = np.random.default_rng(seed)
    cam = Camera.create(fu=FU, fv=FV * 1.3)  # fu and fv clearly different
    T, P, _, _ = random_scene(rng, k=4, fv=FV * 1.3)
    uv0, Z0, valid = project(cam, jnp.asarray(T), jnp.asarray(P))
    assert bool(valid.all())
    L = np.asarray(interaction_matrix(cam, uv0, Z0))
    h = 1e-5
    for _ in range(3):
        xi = rng.normal(size=6) * np.array([0.3, 0.3, 0.3, 1.0, 1.0, 1.0])
        up = project(cam, jnp.asarray(T @ exp_se3(h * xi)), jnp.asarray(P))[0]
        um = project(cam, jnp.asarray(T @ exp_se3(-h * xi)), jnp.asarray(P))[0]
        fd = np.asarray(up - um).reshape(-1) / (2 * h)  # interleaved u1, v1, u2, ...
        pred = L @ xi
        assert np.linalg.norm(fd - pred) <= 1e-6 * np.linalg.norm(pred)


# --------------------------------------------------------------------------
# 3. Validity mask and finiteness.

def test_valid_mask_and_finite_uv():
    cam = Camera()
    T = jnp.eye(4)  # camera frame = world frame

    def at(u, v, Z):  # camera-frame point that projects to (u, v) at depth Z
        return [(u - U0) / FU * Z, (v - V0) / FV * Z, Z]

    pts = jnp.array([
        at(320.0, 240.0, 1.0),   # inside
        at(0.5, 0.5, 2.0),       # inside, near the top-left corner
        at(639.5, 479.5, 0.7),   # inside, near the bottom-right corner
        [0.0, 0.0, -1.0],        # behind the camera, on the axis
        [0.1, -0.2, 0.0],        # in the camera plane
        [0.0, 0.0, 1e-4],        # in front, but closer than z_min
        at(-0.5, 240.0, 1.0),    # left of the image
        at(640.5, 240.0, 1.0),   # right of the image
        at(320.0, -0.5, 1.0),    # above
        at(320.0, 480.5, 1.0),   # below
        [1e3, 1e3, -1e-9],       # just behind: a raw division would blow up
    ])
    uv, Z, valid = project(cam, T, pts)
    expected = [True, True, True] + [False] * 8
    assert valid.tolist() == expected
    assert bool(jnp.all(jnp.isfinite(uv)))
    np.testing.assert_allclose(uv[0], [320.0, 240.0], atol=1e-9)
    np.testing.assert_allclose(Z[3:6], [-1.0, 0.0, 1e-4])  # the true depth is reported
    # z_min is a keyword: a point at 0.7 m is rejected with z_min = 0.9 m.
    assert project(cam, T, pts, z_min=0.9)[2].tolist()[:3] == [True, True, False]
    # Gradients through invalid points stay finite too (double-where).
    g = jax.grad(lambda p: project(cam, T, p)[0].sum())(pts)
    assert bool(jnp.all(jnp.isfinite(g)))


# --------------------------------------------------------------------------
# 4. jit, vmap and grad.

def test_jit_matches_eager():
    rng = np.random.default_rng(6)
    cam = Camera()
    T, P, _, _ = random_scene(rng, k=4)
    T, P = jnp.asarray(T), jnp.asarray(P)
    eager = project(cam, T, P)
    jitted = jax.jit(project)(cam, T, P)
    for a, b in zip(eager, jitted):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(jax.jit(interaction_matrix)(cam, eager[0], eager[1]),
                               interaction_matrix(cam, eager[0], eager[1]), rtol=1e-14)


def test_vmap_over_poses_and_point_batches():
    rng = np.random.default_rng(7)
    cam = Camera()
    _, P, _, _ = random_scene(rng, k=4)
    Ts = np.stack([random_scene(rng, k=1)[0] for _ in range(5)])
    uv_b, Z_b, valid_b = jax.vmap(project, in_axes=(None, 0, None))(cam, jnp.asarray(Ts),
                                                                      jnp.asarray(P))
    assert uv_b.shape == (5, 4, 2)
    for i in range(5):
        uv, Z, valid = project(cam, jnp.asarray(Ts[i]), jnp.asarray(P))
        np.testing.assert_allclose(uv_b[i], uv, rtol=1e-14, atol=1e-12)
        np.testing.assert_allclose(Z_b[i], Z, rtol=1e-14)
        assert valid_b[i].tolist() == valid.tolist()
    # Leading batch axes of the points (and of uv, Z) are kept.
    P2 = jnp.asarray(rng.normal(size=(3, 4, 3)) + [0, 0, 3])
    uv2, Z2, _ = project(cam, jnp.eye(4), P2)
    L2 = interaction_matrix(cam, uv2, Z2)
    assert L2.shape == (3, 8, 6)
    for j in range(3):
        uvj, Zj, _ = project(cam, jnp.eye(4), P2[j])
        np.testing.assert_allclose(uv2[j], uvj, rtol=1e-14)
        np.testing.assert_allclose(L2[j], interaction_matrix(cam, uvj, Zj), rtol=1e-14)


def test_vmap_over_cameras():
    rng = np.random.default_rng(8)
    fus = np.array([600.0, 1082.3, 1500.0])
    cams = Camera.create(fu=fus)  # the other fields broadcast to shape (3,)
    assert cams.fv.shape == (3,)
    T, P, _, _ = random_scene(rng, k=4, fu=600.0)
    T, P = jnp.asarray(T), jnp.asarray(P)
    uv_b, Z_b, valid_b = jax.vmap(project, in_axes=(0, None, None))(cams, T, P)
    L_b = jax.vmap(interaction_matrix)(cams, uv_b, Z_b)
    assert L_b.shape == (3, 8, 6)
    for i, f in enumerate(fus):
        cam = Camera.create(fu=f)
        uv, Z, valid = project(cam, T, P)
        np.testing.assert_allclose(uv_b[i], uv, rtol=1e-14)
        assert valid_b[i].tolist() == valid.tolist()
        np.testing.assert_allclose(L_b[i], interaction_matrix(cam, uv, Z), rtol=1e-14)
    # Different focal lengths really give different images.
    assert float(jnp.abs(uv_b[0] - uv_b[2]).max()) > 1.0


def test_grad_matches_finite_differences():
    rng = np.random.default_rng(9)
    cam = Camera()
    T, P, _, _ = random_scene(rng, k=4)
    T, P = jnp.asarray(T), jnp.asarray(P)

    def loss(c, p):
        uv, _, _ = project(c, T, p)
        return jnp.sum(uv * jnp.array([1.0, 0.7]))  # weight v so both rows count

    g_cam, g_pts = jax.jit(jax.grad(loss, argnums=(0, 1)))(cam, P)
    # Intrinsics: d/dfu of sum(u) = sum(X/Z), checked by central differences.
    h = 1e-3
    fd_fu = (loss(cam.replace(fu=cam.fu + h), P) - loss(cam.replace(fu=cam.fu - h), P)) / (2 * h)
    np.testing.assert_allclose(g_cam.fu, fd_fu, rtol=1e-8)
    p_c = point_in_camera(T, P)
    np.testing.assert_allclose(g_cam.fu, jnp.sum(p_c[:, 0] / p_c[:, 2]), rtol=1e-12)
    np.testing.assert_allclose(g_cam.u0, 4.0, rtol=1e-12)  # one per point
    # Points: central differences per coordinate.
    h = 1e-6
    fd = np.zeros((4, 3))
    for i in range(4):
        for j in range(3):
            dp = jnp.zeros((4, 3)).at[i, j].set(h)
            fd[i, j] = (loss(cam, P + dp) - loss(cam, P - dp)) / (2 * h)
    np.testing.assert_allclose(g_pts, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


# --------------------------------------------------------------------------
# 5. Validation.

@pytest.mark.parametrize("field, value", [
    ("fu", 0.0), ("fu", -1.0), ("fv", 0.0), ("width", 0.0), ("height", -480.0),
    ("fu", float("nan")), ("u0", float("nan")), ("fv", float("inf")), ("width", "wide"),
])
def test_create_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=rf"^{field}"):
        Camera.create(**{field: value})


def test_create_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="broadcast"):
        Camera.create(fu=[1.0, 2.0], fv=[1.0, 2.0, 3.0])
