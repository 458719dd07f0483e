"""The generated C kernel (jdvs.kernel) against the XLA program it is emitted from."""

import os
import subprocess
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jdvs import batch as bt
from jdvs import config as cfgmod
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
    closed = jax.make_jaxpr(f)(0.0, 0.0, jnp.int32(0))
    em = kernel.Emitter(4)
    ins = [np.array(kernel.Var(n, np.dtype(d)), dtype=object) for n, d in
           (("X", np.float64), ("Y", np.float64), ("K", np.int32))]
    out = em.closed(closed, ins)[0]
    body = "\n".join(em.lines)
    src = (kernel._PRELUDE % dict(lanes=4) + "#include <stdio.h>\nint main(void) {\n"
           + f"vd X = {{{', '.join(map(repr, x.tolist())).replace('nan', 'NAN')}}};\n"
           + f"vd Y = {{{', '.join(map(repr, y.tolist()))}}};\n"
           + f"vi K = {{{', '.join(map(str, k.tolist()))}}};\n" + body + "\n"
           + "".join(f'L printf("%.17g\\n", (double)({em.ref(e)})[l]);\n' for e in out)
           + "return 0; }\n")
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "t.c")
        with open(path, "w") as fh:
            fh.write(src)
        subprocess.run([kernel.compiler(), *kernel.CFLAGS, path, "-o", os.path.join(tmp, "t"),
                        "-lm"], check=True)
        got = np.array([float(v) for v in subprocess.run(
            [os.path.join(tmp, "t")], capture_output=True, text=True, check=True).stdout.split()])
    want = np.stack([np.asarray(jax.jit(f)(a, b, c)) for a, b, c in zip(x, y, k)], axis=1)
    np.testing.assert_array_equal(got.reshape(2, 4), want)


def test_a_sweep_run_by_the_kernel_gives_the_xla_programs_metrics(loop):
    """[run] engine = "kernel" on the fixture's config: the members it leaves as
    the config makes them have the XLA program's statuses and metrics (to 1e-9),
    over two chunks (6 members in chunks of 4: the second padded) that share
    one kernel, built for what the whole sweep shares."""
    st, args, ref, ref_m, c = loop
    res = runner.run_config(cfgmod.replace(c, "run", engine="kernel", chunk_size=4), keep_trace=False)
    assert res.compilations == 1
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
    with pytest.raises(InputError, match=r"engine = 'kernel': primitive gather; use engine = 'xla'"):
        runner.run_config(cfgmod.replace(c, "run", engine="kernel"), keep_trace=False)
    # auto: the XLA program's function is what runs (here a stand-in that records its call)
    calls = []
    monkeypatch.setattr(runner, "batched_rollout",
                        lambda *a, **k: (lambda *rows: calls.append(len(rows)) or "xla", []))
    fn, _ = runner.sweep_program(st, 1, 1, "auto")
    assert fn(*args) == "xla" and fn(*args) == "xla" and calls == [6, 6]


def test_shared_values_and_folded_powers_are_bit_exact():
    """Member data is shared only where every member has the same bits (a -0.0
    beside a +0.0 is not; equal NaNs are), and a power of a literal folds by
    the square-and-multiply chain that XLA runs (1.3**3 is not numpy's pow)."""
    leaf = np.array([[0.0, 1.0, np.nan], [-0.0, 1.0, np.nan]])
    shared = kernel.shared_values({"x": leaf}, {}, {}, {}, {}, {})
    assert sorted(shared) == [1, 2] and shared[1] == 1.0 and np.isnan(shared[2])
    em = kernel.Emitter(4)
    for x, y in ((1.3, 3), (0.1, 5), (0.1, -3)):
        closed = jax.make_jaxpr(lambda v: jax.lax.integer_pow(v, y))(0.0)
        got = em.closed(closed, [np.array(kernel.Lit(np.float64(x)), dtype=object)])[0][()]
        assert isinstance(got, kernel.Lit)
        assert got.value == float(jax.jit(lambda v: jax.lax.integer_pow(v, y))(x)), (x, y)
