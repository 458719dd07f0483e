"""The generated C kernel (jdvs.kernel) against the XLA program it is emitted from."""

import dataclasses
import os
import pickle
import subprocess
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jdvs import batch as bt
from jdvs import config as cfgmod
from jdvs import dfc
from jdvs import kernel, metrics as met, runner
from jdvs.errors import InputError

pytestmark = pytest.mark.skipif(kernel.unavailable_reason() is not None,
                                reason=str(kernel.unavailable_reason()))


@pytest.fixture(scope="module")
def loop():
    """configs/paper_no_dfc.toml's loop for 1 s (pixel noise, latency, depth error,
    torque limits; three weights on both paths), every step recorded, with member 1
    thrown out of view (absurd gains against the torque limits) and member 3 held
    in a joint-2 window around its start (it ends at the joint limit)."""
    c = cfgmod.load(cfgmod.locate("paper_no_dfc"))
    c = cfgmod.replace(c, "run", duration=1.0, record_dt=0.001, controllers=("M^-2", "DM^-1", "I"),
                       omegas=(1.0,), integrator="semi_implicit_euler")
    b = bt.build(c)
    st = runner.rollout_settings(b).validate()
    params = b.params.replace(K_P=b.params.K_P.at[1].set(1e9), K_D=b.params.K_D.at[1].set(1e5))
    home = np.asarray(b.scenario.q0[3])
    sc = b.scenario.replace(q_min=b.scenario.q_min.at[3, 1].set(home[1] - 0.02),
                             q_max=b.scenario.q_max.at[3, 1].set(home[1] + 0.02))
    args = (b.plant, b.model, b.camera, params, sc, b.realism)
    fn, _ = runner.batched_rollout(st, c.run.periods_for_residual)
    ref, ref_m = fn(*args)
    return st, args, ref, ref_m, c


@pytest.mark.parametrize("lanes", [1, 4, 8])
def test_the_kernel_follows_the_xla_program_to_1e_12_rad_with_failing_members(loop, lanes):
    """Joint angles every step over 1000 steps to 1e-12 rad, the statuses
    (a member out of view and one at its joint limit among tracked ones: one bad member
    leaves the others alone) and the metrics to 1e-9 relative; 6 members do not
    fill the 4- and 8-lane groups (8 lanes: dynamic indexing as blends)."""
    st, args, ref, ref_m, c = loop
    prog = kernel.program(*args[:5], st, args[5], lanes=lanes)
    assert prog.lanes == lanes and prog.blocks == st.steps
    out, m = jax.jit(lambda *a: kernel.rollout_and_metrics(prog, *a[:5], st, a[5],
                                                           c.run.periods_for_residual, threads=2))(*args)
    statuses = [met.status_name(s) for s in np.asarray(ref_m.status)]
    assert statuses[1] == "out_of_view" and statuses[3] == "joint_limit" and statuses.count("ok") == 4
    assert [met.status_name(s) for s in np.asarray(m.status)] == statuses
    q, q_ref = np.asarray(out.trace.q), np.asarray(ref.trace.q)
    assert q.shape == q_ref.shape == (6, 1000, 3)
    assert np.max(np.abs(q - q_ref)) <= 1e-12
    # the noise is drawn (threefry) as JAX draws it: the measured image matches too
    np.testing.assert_allclose(np.asarray(out.trace.s_meas), np.asarray(ref.trace.s_meas),
                               rtol=0, atol=1e-9)
    assert float(np.std(np.asarray(ref.trace.s_meas - ref.trace.s)[0, 10:])) > 0.05  # noise is on
    for field in ("mean_px_error", "max_px_error", "rms_torque", "failure_time"):
        a, r = np.asarray(getattr(m, field)), np.asarray(getattr(ref_m, field))
        np.testing.assert_allclose(a, r, rtol=1e-9, atol=1e-12, err_msg=field)


def test_a_later_process_finds_the_built_kernel_without_tracing_the_step(loop, monkeypatch):
    """The kernel folder's index: a process that asks for a kernel built
    before (same code, settings, member-data layout, shared values, lanes)
    loads its library and follows the XLA program as the first build does,
    without tracing the step; an entry whose library is gone, or settings
    that name an object by its address (a law function), trace again."""
    st, args, ref, ref_m, c = loop
    prog = kernel.program(*args[:5], st, args[5], lanes=4)
    monkeypatch.setattr(kernel, "_LOADED", {})  # a new process: no library loaded yet

    def traced(*a, **k):
        raise RuntimeError("traced")
    monkeypatch.setattr(kernel, "trace", traced)
    again = kernel.program(*args[:5], st, args[5], lanes=4)
    assert again == dataclasses.replace(prog, compile_s=0.0)
    out = jax.jit(lambda *a: kernel.rollout(again, *a[:5], st, a[5]))(*args)
    assert np.max(np.abs(np.asarray(out.trace.q) - np.asarray(ref.trace.q))) <= 1e-12
    monkeypatch.setattr(kernel, "load_library", lambda *a: None)
    with pytest.raises(kernel.Unsupported, match="traced"):
        kernel.program(*args[:5], st, args[5], lanes=4)
    # a damaged entry is no entry: the kernel is traced again, not an error of its own
    path = kernel._index_path(tuple(args), st, 4, kernel.shared_values(*args))
    with open(path, "rb") as fh:
        entry = fh.read()
    try:
        for damaged in (entry[: len(entry) // 2], b"not a pickle", pickle.dumps({"library": "x"})):
            with open(path, "wb") as fh:
                fh.write(damaged)
            assert kernel._indexed(path) is None
    finally:
        with open(path, "wb") as fh:
            fh.write(entry)
    member_data = (args[0], args[1], args[2], args[3], args[4], args[5])
    here = kernel.shared_values(*member_data)
    assert kernel._index_path(member_data, st, 4, here) != kernel._index_path(member_data, st, 8, here)
    assert kernel._index_path(member_data, dataclasses.replace(st, law=traced), 4, here) is None


def test_an_operation_outside_the_emitter_is_refused_by_name():
    """A while loop (no static trip count) is not translated: Unsupported names it."""
    closed = jax.make_jaxpr(lambda x: jax.lax.while_loop(lambda v: v < 3.0, lambda v: v + 1.0, x))(
        jnp.float64(0.0))
    with pytest.raises(kernel.Unsupported, match="while"):
        kernel.Emitter().closed(closed, [np.array(kernel.Var("S[0]", np.dtype(np.float64)))])


def test_no_compiler_is_refused_before_anything_is_built(monkeypatch):
    monkeypatch.setattr(kernel, "compiler", lambda: None)
    with pytest.raises(kernel.Unsupported, match="no C compiler"):
        kernel.build("/* a source never built */ int x;")


def _run_emitted(closed, inputs: dict, lanes: int = 4) -> list:
    """Emit ``closed`` for ``lanes`` lanes with its inputs the C arrays ``inputs``
    ({name: (dtype, values of shape (elements, lanes))}, in the jaxpr's order),
    compile and run it: each output element's value per lane, (elements, lanes)."""
    em = kernel.Emitter(lanes)
    ins = []
    for (name, (dt, values)), v in zip(inputs.items(), closed.jaxpr.invars):
        arr = np.array([kernel.Var(f"{name}[{i}]", np.dtype(dt)) for i in range(len(values))],
                       dtype=object)
        ins.append(arr.reshape(v.aval.shape))
    outs = em.closed(closed, ins)
    elems = [e for o in outs for e in np.asarray(o).reshape(-1)]
    fmt = lambda x, dt: ("NAN" if np.isnan(x) else repr(float(x))) if np.dtype(dt).kind == "f" \
        else str(int(x))
    decl = "".join(f"{kernel._VECTOR[np.dtype(dt)]} {name}[{len(values)}] = {{"
                   + ", ".join("{" + ", ".join(fmt(x, dt) for x in row) + "}" for row in values)
                   + "};\n" for name, (dt, values) in inputs.items())
    src = (kernel._PRELUDE % dict(lanes=lanes) + "#include <stdio.h>\nint main(void) {\n" + decl
           + "\n".join(em.lines) + "\n"
           + "".join(f'L printf("%.17g\\n", (double)({em.ref(e)})[l]);\n' for e in elems)
           + "return 0; }\n")
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "t.c")
        with open(path, "w") as fh:
            fh.write(src)
        subprocess.run([kernel.compiler(), *kernel.CFLAGS, path, "-o", os.path.join(tmp, "t"),
                        "-lm"], check=True)
        got = subprocess.run([os.path.join(tmp, "t")], capture_output=True, text=True,
                             check=True).stdout.split()
    return np.array([float(v) for v in got]).reshape(len(elems), lanes)


def test_element_wise_arithmetic_matches_numpy_on_every_lane():
    """add / mul / div / max with NaN, a select, a float-to-int conversion and a
    clamped dynamic slice, emitted for 4 lanes, against numpy (lane = member)."""
    def f(x, y, k):
        v = jnp.stack([x + y, x * y, x / y, jnp.maximum(x, y), jnp.where(x > y, x, -y),
                       jnp.asarray(x * 3.0, jnp.int32).astype(jnp.float64)])
        return jax.lax.dynamic_slice(v, (k,), (2,))
    x = np.array([1.5, -2.0, np.nan, 7.25])
    y = np.array([0.5, 4.0, 1.0, -3.0])
    k = np.array([0, 3, 5, -1], np.int32)  # 5 and -1 clamp to 4 and 0
    closed = jax.make_jaxpr(lambda x, y, k: f(x[0], y[0], k[0]))(
        jnp.zeros(1), jnp.zeros(1), jnp.zeros(1, jnp.int32))
    got = _run_emitted(closed, {"X": (np.float64, x[None]), "Y": (np.float64, y[None]),
                                "K": (np.int32, k[None])})
    want = np.stack([np.asarray(jax.jit(f)(a, b, c)) for a, b, c in zip(x, y, k)], axis=1)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("n", [4, 7])
def test_eigh_by_jacobi_rotations_gives_lapacks_values_and_matrix_functions(n):
    """lax.linalg.eigh emitted as Jacobi rotations in C, on 4 lanes (random SPD
    matrices, one with a repeated eigenvalue, one diagonal) against LAPACK
    through XLA: the values ascending to 1e-14 relative, and M^(1/2) = V
    diag(w^(1/2)) V^T, which neither the vectors' signs nor the basis of a
    repeated value's space changes, to 1e-14 relative."""
    rng = np.random.default_rng(n)
    mats = []
    for kind in ("random", "random", "repeated", "diagonal"):
        Q = np.linalg.qr(rng.normal(size=(n, n)))[0]
        w = rng.uniform(0.05, 5.0, n)
        if kind == "repeated":
            w[1:3] = w[0]
        mats.append(np.diag(w) if kind == "diagonal" else Q @ np.diag(w) @ Q.T)
    mats = np.array(mats)

    def f(A):
        w, V = jnp.linalg.eigh(A)
        return w, (V * jnp.sqrt(w)) @ V.T
    closed = jax.make_jaxpr(f)(jnp.zeros((n, n)))
    got = _run_emitted(closed, {"A": (np.float64, mats.reshape(4, -1).T)})
    w_got, root_got = got[:n].T, got[n:].T.reshape(4, n, n)
    w_ref, root_ref = jax.vmap(f)(jnp.asarray(mats))
    np.testing.assert_allclose(w_got, w_ref, rtol=1e-14)
    scale = np.max(np.abs(np.asarray(root_ref)), axis=(1, 2), keepdims=True)
    assert np.max(np.abs(root_got - np.asarray(root_ref)) / scale) < 1e-14
    assert np.all(np.diff(w_got, axis=1) >= 0)


def test_a_sweep_run_by_the_kernel_gives_the_xla_programs_metrics(loop, monkeypatch):
    """[run] engine = "kernel" on the fixture's config: the members it leaves as
    the config makes them have the XLA program's statuses and metrics (to 1e-9),
    over two chunks (6 members in chunks of 4: the second padded) that share
    one kernel, built for what the whole sweep shares; a second sweep of the
    same config in this process reuses it, and so does one with other gains,
    speed and seed (they are member data, not literals), as the XLA program
    would; switching a term off (k_Dr = 0) folds it away: a new kernel."""
    st, args, ref, ref_m, c = loop
    kc = cfgmod.replace(c, "run", engine="kernel", chunk_size=4)
    monkeypatch.setattr(kernel, "_PROGRAMS", {})  # no kernel that an earlier test built
    res = runner.run_config(kc, keep_trace=False)
    assert res.compilations == 1
    assert runner.run_config(kc, keep_trace=False).compilations == 0
    other = cfgmod.replace(cfgmod.replace(kc, "controller", K_P=0.3, K_D=0.9),
                           "run", omegas=(1.5,), seed=4)
    assert runner.run_config(other, keep_trace=False).compilations == 0
    assert runner.run_config(cfgmod.replace(kc, "controller", k_Dr=0.0),
                             keep_trace=False).compilations == 1
    same = [0, 2, 4, 5]  # members 1 and 3 were changed in the fixture
    np.testing.assert_array_equal(np.asarray(res.metrics.status)[same], np.asarray(ref_m.status)[same])
    for field in ("mean_px_error", "max_px_error", "rms_torque", "failure_time"):
        np.testing.assert_allclose(np.asarray(getattr(res.metrics, field))[same],
                                   np.asarray(getattr(ref_m, field))[same], rtol=1e-9, atol=1e-12,
                                   err_msg=field)


def test_engine_kernel_names_what_it_cannot_build_and_auto_runs_the_xla_program(loop, monkeypatch):
    st, args, ref, ref_m, c = loop

    def refuse(*a, **k):
        raise kernel.Unsupported("primitive gather")
    monkeypatch.setattr(kernel, "program", refuse)
    monkeypatch.setattr(kernel, "_PROGRAMS", {})  # no kernel that an earlier test built
    with pytest.raises(InputError, match=r"engine = 'kernel': primitive gather; use engine = 'xla'"):
        runner.run_config(cfgmod.replace(c, "run", engine="kernel"), keep_trace=False)
    # auto: the XLA program's function is what runs (here a stand-in that records its call)
    calls = []
    monkeypatch.setattr(runner, "batched_rollout",
                        lambda *a, **k: (lambda *rows: calls.append(len(rows)) or "xla", []))
    fn, _ = runner.sweep_program(st, 1, 1, "auto")
    assert fn(*args) == "xla" and fn(*args) == "xla" and calls == [6, 6]


def test_shared_values_and_folded_powers_are_bit_exact():
    """Of the batched member data only zeros that every member has bit for bit
    (a -0.0 beside a +0.0 is not) become literals: no gain, speed or random
    key, so that other gains, speeds and seeds reuse the kernel; the model
    (not batched) whole. A power of a literal folds by the square-and-multiply
    chain that XLA runs (1.3**3 is not numpy's pow)."""
    leaf = np.array([[0.0, 1.0, np.nan, 0.5, 0.0], [-0.0, 1.0, np.nan, 0.5, 0.0]])
    key = np.array([[0, 1], [0, 1]], np.uint32)
    shared = kernel.shared_values({"x": leaf}, {"m": np.array([0.3, 2.0])}, {}, {}, {}, {"key": key})
    assert sorted(shared) == [4, 5, 6] and shared[4] == 0.0 and shared[5] == 0.3 and shared[6] == 2.0
    em = kernel.Emitter(4)
    for x, y in ((1.3, 3), (0.1, 5), (0.1, -3)):
        closed = jax.make_jaxpr(lambda v: jax.lax.integer_pow(v, y))(0.0)
        got = em.closed(closed, [np.array(kernel.Lit(np.float64(x)), dtype=object)])[0][()]
        assert isinstance(got, kernel.Lit)
        assert got.value == float(jax.jit(lambda v: jax.lax.integer_pow(v, y))(x)), (x, y)


@pytest.fixture(scope="module")
def dfc_loop():
    """configs/paper.toml's loop (DFC on, its ring buffer of 421 x 6 samples kept
    in memory by the kernel; the manipulability gradient of the robot's Jacobian)
    at 3 rad/s for 2.6 s: one delay (a period, 2.09 s) is stored and the DFC acts
    for the last 0.5 s; member 1 fails (absurd gains against the torque limits)."""
    c = cfgmod.load(cfgmod.locate("paper"))
    c = cfgmod.replace(c, "run", duration=2.6, record_dt=0.002, controllers=("M^-2", "DM^-1"),
                       omegas=(3.0,), transient_periods=0.0, integrator="semi_implicit_euler")
    b = bt.build(c)
    st = runner.rollout_settings(b).validate()
    params = b.params.replace(K_P=b.params.K_P.at[1].set(1e9), K_D=b.params.K_D.at[1].set(1e5))
    args = (b.plant, b.model, b.camera, params, b.scenario, b.realism)
    fn, _ = runner.batched_rollout(st, c.run.periods_for_residual)
    ref, ref_m = fn(*args)
    off, _ = fn(*args[:3], params.replace(dfc_gain=jnp.zeros_like(params.dfc_gain)), *args[4:])
    return st, args, ref, ref_m, off, c


@pytest.mark.parametrize("lanes", [1, 8])
def test_the_kernel_keeps_the_dfc_ring_buffer_in_memory_and_follows_the_xla_program(dfc_loop, lanes):
    """The ring buffer (2526 elements per member) is a carry array that the step
    updates in place: joint angles every step to 1e-12 rad where the DFC acts
    (it moves them by more than 1e-4 rad against a run without it), statuses
    and metrics to 1e-9."""
    st, args, ref, ref_m, off, c = dfc_loop
    assert dfc.capacity_for(st.dfc_max_delay, st.dt * st.dfc_every) * 6 > kernel.MEM_MIN
    prog = kernel.program(*args[:5], st, args[5], lanes=lanes)
    out, m = jax.jit(lambda *a: kernel.rollout_and_metrics(prog, *a[:5], st, a[5],
                                                           c.run.periods_for_residual, threads=2))(*args)
    statuses = [met.status_name(s) for s in np.asarray(ref_m.status)]
    assert statuses[1] != "ok" and statuses.count("ok") == len(statuses) - 1
    assert [met.status_name(s) for s in np.asarray(m.status)] == statuses
    q, q_ref, q_off = (np.asarray(x.trace.q) for x in (out, ref, off))
    ok = [i for i, s in enumerate(statuses) if s == "ok"]
    assert np.min(np.max(np.abs(q_ref - q_off)[ok], axis=(1, 2))) > 1e-4  # the DFC acts
    assert np.max(np.abs(q - q_ref)) <= 1e-12
    for field in ("mean_px_error", "max_px_error", "rms_torque", "failure_time"):
        a, r = np.asarray(getattr(m, field)), np.asarray(getattr(ref_m, field))
        np.testing.assert_allclose(a, r, rtol=1e-9, atol=1e-12, err_msg=field)


def test_an_in_memory_carry_array_is_only_read_and_written_in_place():
    """A read of a carry array after its update (a copy that writing in place
    would lose) and any other operation on it are refused by name."""
    def emit(f):
        closed = jax.make_jaxpr(f)(jnp.zeros((kernel.MEM_MIN + 1,)), jnp.int32(0))
        mem = kernel.Mem("B0", (kernel.MEM_MIN + 1,), np.dtype(np.float64), [0])
        k = np.array(kernel.Var("K", np.dtype(np.int32)), dtype=object)
        return kernel.Emitter(4).closed(closed, [mem, k])

    upd = lambda b, k: jax.lax.dynamic_update_slice(b, jnp.ones(1), (k,))

    def twice(b, k):
        b = upd(upd(b, k), k + 2)
        return b, jax.lax.dynamic_slice(b, (k + 1,), (1,))
    out = emit(twice)
    assert isinstance(out[0], kernel.Mem) and out[0].version == 2  # the newest, read: allowed
    with pytest.raises(kernel.Unsupported, match="dynamic_slice of an in-memory carry array after"):
        emit(lambda b, k: (upd(b, k), jax.lax.dynamic_slice(b, (k,), (1,))))
    with pytest.raises(kernel.Unsupported, match="dynamic_update_slice of an in-memory carry array"):
        emit(lambda b, k: (upd(b, k), upd(b, k + 1)))
    with pytest.raises(kernel.Unsupported, match=f"mul of a carry array of {kernel.MEM_MIN + 1} elements"):
        emit(lambda b, k: 2.0 * b)


def test_reverse_mode_through_the_kernel_equals_central_differences_through_the_ring_buffer(dfc_loop):
    """jax.grad through the gradient kernel (jdvs.kernel_vjp: the step's VJP
    in C, the ring buffer's cotangent in memory) of a loss of the trace and the
    running totals, in the gains K_P, K_D and the DFC gain (which acts through
    the delayed state only), equals central differences of the same kernel's
    forward pass to 1e-6; the forward pass follows the XLA program to 1e-12
    rad, and the failing member's gradient is finite and leaves the others'
    unchanged (it enters the loss with weight 0)."""
    from jdvs import kernel_vjp

    st, args, ref, ref_m, off, c = dfc_loop
    plant, model, camera, params, scenario, realism = args
    prog = kernel_vjp.program(plant, model, camera, params, scenario, st, realism)
    ok = jnp.asarray(np.asarray(ref_m.status) == 0, jnp.float64)

    def rollout(x):
        p = params.replace(K_P=params.K_P * x[0], K_D=params.K_D * x[1],
                           dfc_gain=params.dfc_gain * x[2])
        return kernel_vjp.rollout(prog, plant, model, camera, p, scenario, st, realism, threads=2)

    def loss(x):
        out = rollout(x)
        e2 = jnp.mean(out.trace.e ** 2, axis=(1, 2))
        tau = jnp.sum(out.totals.tau_sq_sum, axis=1) / jnp.maximum(out.totals.count, 1)
        return jnp.sum(ok * (e2 + 1e-3 * tau + out.totals.err_sum / jnp.maximum(out.totals.count, 1)))

    x0 = jnp.ones(3)
    out = jax.jit(rollout)(x0)
    assert np.max(np.abs(np.asarray(out.trace.q) - np.asarray(ref.trace.q))) <= 1e-12
    value, grad = jax.jit(jax.value_and_grad(loss))(x0)
    f = jax.jit(loss)
    assert float(f(x0)) == pytest.approx(float(value), rel=1e-14)
    for k in range(3):
        h = 1e-6 * np.eye(3)[k]
        fd = (float(f(x0 + h)) - float(f(x0 - h))) / 2e-6
        assert abs(float(grad[k]) - fd) <= 1e-6 * abs(fd), (k, float(grad[k]), fd)
    assert abs(float(grad[2])) > 1e-6 * abs(float(grad[0]))  # the DFC gain matters
    # the gradient of every member's own loss: finite for the failing one, which moves no other's
    per_member = jax.jit(jax.jacrev(lambda x: jnp.mean(rollout(x).trace.e ** 2, axis=(1, 2))))(x0)
    assert np.all(np.isfinite(np.asarray(per_member)))
    np.testing.assert_allclose(np.asarray(per_member)[np.asarray(ok) > 0].sum(axis=0),
                               np.asarray(jax.grad(lambda x: jnp.sum(
                                   ok * jnp.mean(rollout(x).trace.e ** 2, axis=(1, 2))))(x0)),
                               rtol=1e-12)
