"""Reverse mode through the generated C kernel: d(loss)/d(member data).

:mod:`jdvs.kernel` emits one member's plant step as C. This module emits the
step's vector-Jacobian product as C too (``jax.vjp`` of the step, traced and
emitted like the step itself) and runs the rollout's reverse pass in the
kernel, under ``jax.custom_vjp``, so that ``jax.grad`` of any function of a
kernel rollout (the tuner's pixel-error loss, a metric) goes through it:

- the forward pass is the kernel's rollout, which also keeps the carry at the
  start of each record block (``blocks x`` the carry's size per member: 50
  blocks of ~370 doubles for the paper loop, 150 kB per member);
- the reverse pass takes the blocks last to first: it recomputes the block's
  ``record_every`` steps from the kept carry, then runs the step's VJP
  backwards through them, the cotangent of the carry (of its floating-point
  leaves) in registers and that of the member data summed as it goes.

The carry's cotangent starts from that of the running totals at the end, and
each block's sample takes the trace's cotangent at the block's last step.
So a gradient costs a forward rollout, one recomputation and the VJP steps:
the same schedule as the XLA program's per-step checkpointing
(``Checkpoint.per_step``), with the VJP's arithmetic in C.

What it differentiates: the member data that the kernel reads (plant, gains,
scenario, realism: the batched leaves), float leaves only. The model and the
camera are constants of the kernel (literals in its code): their derivative
is not computed, and :func:`program` refuses to build where a gradient would
need it silently (it shares no batched element, not even zeros, so every
batched float has a derivative). A ring buffer in the carry (DFC), or
``SimSettings.sensitivity_window``, raise :class:`jdvs.kernel.Unsupported`:
callers keep the XLA program.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import kernel
from jdvs.kernel import Unsupported


_FFI = kernel.FFI_HEAD + r"""
extern "C" int jd_rollout_ck(const double *in, void **outs, long members, int threads);
extern "C" int jd_rollout_vjp(const double *in, const double *ck, const double *ct_tot,
                              const double *ct_trace, double *ct_in, long members, int threads);
static ffi::Error jd_ck_impl(ffi::Buffer<ffi::F64> in, ffi::RemainingRets rets, int64_t threads) {
    std::vector<void *> outs;
    ffi::Error err = jd_outputs(in, rets, outs);
    if (err.failure()) return err;
    if (jd_rollout_ck(in.typed_data(), outs.data(), (long)in.dimensions()[0], (int)threads))
        return ffi::Error(ffi::ErrorCode::kResourceExhausted, "jdvs kernel: no memory");
    return ffi::Error::Success();
}
static ffi::Error jd_vjp_impl(ffi::Buffer<ffi::F64> in, ffi::Buffer<ffi::F64> ck,
                              ffi::Buffer<ffi::F64> ct_tot, ffi::Buffer<ffi::F64> ct_trace,
                              ffi::ResultBuffer<ffi::F64> ct_in, int64_t threads) {
    auto dims = in.dimensions();
    if (dims.size() != 2) return ffi::Error::InvalidArgument("jdvs kernel: input must be 2-D");
    if (jd_rollout_vjp(in.typed_data(), ck.typed_data(), ct_tot.typed_data(),
                       ct_trace.typed_data(), ct_in->typed_data(), (long)dims[0], (int)threads))
        return ffi::Error(ffi::ErrorCode::kResourceExhausted, "jdvs kernel: no memory");
    return ffi::Error::Success();
}
XLA_FFI_DEFINE_HANDLER_SYMBOL(jd_ck_handler, jd_ck_impl,
    ffi::Ffi::Bind().Arg<ffi::Buffer<ffi::F64>>().RemainingRets().Attr<int64_t>("threads"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(jd_vjp_handler, jd_vjp_impl,
    ffi::Ffi::Bind().Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::F64>>()
        .Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::F64>>()
        .Ret<ffi::Buffer<ffi::F64>>().Attr<int64_t>("threads"));
"""

_DRIVER = r"""
enum { NS = %(ns)d, NM = %(nm)d, NP = %(np)d, NG = %(ng)d, NQ = %(nq)d, NA = %(na)d,
       NT = %(nt)d, NK = %(blocks)d, REC = %(rec)d, NB = %(nb)d, NU = %(nu)d, NCK = %(nck)d };
static const int jd_tot_g[NT > 0 ? NT : 1] = {%(tot_g)s};  /* G slot of each float total */
static const long jd_mem_size[NB > 0 ? NB : 1] = {%(mem_sizes)s};
""" + kernel.STORES + r"""
static void jd_load_member(const double *in, long b0, long members, vd M[]) {
    L { long b = b0 + l < members ? b0 + l : members - 1;
        for (int i = 0; i < NM; ++i) LN(M[i]) = in[b * NM + i]; }
}
/* the carry (S and the in-memory arrays) at a block's start <-> its kept copy */
static void jd_keep(double *ck, long b0, long members, long k, vd S[], void *B[]) {
    L if (b0 + l < members) {
        double *row = ck + ((b0 + l) * NK + k) * NCK;
        for (int i = 0; i < NS; ++i) row[i] = LN(S[i]);
        row += NS;
        for (int j = 0; j < NB; ++j) {
            vd *m = (vd *)B[j];
            for (long i = 0; i < jd_mem_size[j]; ++i) row[i] = LN(m[i]);
            row += jd_mem_size[j];
        }
    }
}
static void jd_restore(const double *ck, long b0, long members, long k, vd S[], void *B[]) {
    L { long b = b0 + l < members ? b0 + l : members - 1;
        const double *row = ck + (b * NK + k) * NCK;
        for (int i = 0; i < NS; ++i) LN(S[i]) = row[i];
        row += NS;
        for (int j = 0; j < NB; ++j) {
            vd *m = (vd *)B[j];
            for (long i = 0; i < jd_mem_size[j]; ++i) LN(m[i]) = row[i];
            row += jd_mem_size[j];
        }
    }
}
/* the in-memory arrays, primal then cotangent (2 NB), zeroed; NULL when out of memory */
static void **jd_alloc(void) {
    void **B = calloc(2 * NB + 1, sizeof(void *));
    if (!B) return 0;
    for (int j = 0; j < 2 * NB; ++j) {
        B[j] = aligned_alloc(64, (jd_mem_size[j %% NB] * sizeof(vd) + 63) / 64 * 64);
        if (!B[j]) { for (int i = 0; i < j; ++i) free(B[i]); free(B); return 0; }
        memset(B[j], 0, jd_mem_size[j %% NB] * sizeof(vd));
    }
    return B;
}
static void jd_free(void **B) { for (int j = 0; j < 2 * NB; ++j) free(B[j]); free(B); }

typedef struct {
    const double *in, *ck_in, *ct_tot, *ct_trace; void **outs; double *ck, *ct_in; long members;
} jd_args;

/* the forward rollout of rows [b0, b0 + LANES), keeping the carry at each block's start */
static int jd_forward_group(const jd_args *a, long b0) {
    vd S[NS], N[NS], M[NM > 0 ? NM : 1], P[NP > 0 ? NP : 1], U[2 * NU + 1];
    void **B = jd_alloc();
    if (!B) return 1;
    jd_load_member(a->in, b0, a->members, M);
    jd_init(S, M, N, P, B);
    for (long k = 0; k < NK; ++k) {
        jd_keep(a->ck, b0, a->members, k, S, B);
        for (long r = 0; r < REC; ++r) { jd_step_log(S, M, N, P, U, B); memcpy(S, N, sizeof S); }
        L if (b0 + l < a->members) jd_store_sample(a->outs, b0 + l, k, l, P);
    }
    L if (b0 + l < a->members) jd_store_totals(a->outs, b0 + l, l, S);
    jd_free(B);
    return 0;
}

/* the reverse pass of rows [b0, b0 + LANES): blocks last to first, each block's
   steps recomputed from its kept carry (logging what they overwrite in memory),
   then their VJPs in reverse order, each on the in-memory arrays as they were
   before its step */
static int jd_reverse_group(const jd_args *a, long b0) {
    vd M[NM > 0 ? NM : 1], P[NP > 0 ? NP : 1], G[NG > 0 ? NG : 1], GN[NG > 0 ? NG : 1];
    vd Q[NQ > 0 ? NQ : 1], A[NA > 0 ? NA : 1];
    vd (*SS)[NS] = aligned_alloc(64, (sizeof(vd) * NS * REC + 63) / 64 * 64);
    vd *UL = aligned_alloc(64, (sizeof(vd) * (2 * NU * REC + 1) + 63) / 64 * 64);
    void **B = jd_alloc();
    if (!SS || !UL || !B) { free(SS); free(UL); if (B) jd_free(B); return 1; }
    jd_load_member(a->in, b0, a->members, M);
    L { long b = b0 + l < a->members ? b0 + l : a->members - 1;
        for (int i = 0; i < NG; ++i) LN(G[i]) = 0;
        for (int t = 0; t < NT; ++t) LN(G[jd_tot_g[t]]) = a->ct_tot[b * NT + t];
        for (int j = 0; j < NA; ++j) LN(A[j]) = 0; }
    for (long k = NK - 1; k >= 0; --k) {
        jd_restore(a->ck_in, b0, a->members, k, SS[0], B);
        for (long r = 0; r < REC - 1; ++r) jd_step_log(SS[r], M, SS[r + 1], P, UL + 2 * NU * r, B);
        for (long r = REC - 1; r >= 0; --r) {
            if (r < REC - 1) jd_step_restore(UL + 2 * NU * r, B);
            L { long b = b0 + l < a->members ? b0 + l : a->members - 1;
                for (int i = 0; i < NQ; ++i)
                    LN(Q[i]) = r == REC - 1 ? a->ct_trace[(b * NK + k) * NQ + i] : 0; }
            jd_step_vjp(SS[r], M, G, Q, A, GN, B);
            memcpy(G, GN, sizeof G);
        }
    }
    jd_init_vjp(M, G, A, B);
    L if (b0 + l < a->members) for (int j = 0; j < NA; ++j) a->ct_in[(b0 + l) * NA + j] = LN(A[j]);
    free(SS); free(UL); jd_free(B);
    return 0;
}

typedef struct { const jd_args *a; int reverse, thread, threads; } jd_job;

static void *jd_worker(void *arg) {
    jd_job *j = (jd_job *)arg;
    long groups = (j->a->members + LANES - 1) / LANES;
    int failed = 0;
    for (long g = j->thread; g < groups && !failed; g += j->threads)
        failed = j->reverse ? jd_reverse_group(j->a, g * LANES) : jd_forward_group(j->a, g * LANES);
    return failed ? (void *)1 : 0;
}

static int jd_parallel(const jd_args *a, int reverse, int threads) {
    long groups = (a->members + LANES - 1) / LANES;
    if (threads > groups) threads = (int)groups;
    if (threads > 64) threads = 64;
    if (threads <= 1) { jd_job j = {a, reverse, 0, 1}; return jd_worker(&j) != 0; }
    pthread_t tid[64]; jd_job jobs[64];
    int started[64], failed = 0;
    for (int t = 0; t < threads; ++t) {
        jobs[t] = (jd_job){a, reverse, t, threads};
        started[t] = pthread_create(&tid[t], 0, jd_worker, &jobs[t]) == 0;
        if (!started[t]) failed |= jd_worker(&jobs[t]) != 0;
    }
    for (int t = 0; t < threads; ++t)
        if (started[t]) { void *r = 0; pthread_join(tid[t], &r); failed |= r != 0; }
    return failed;
}

/* outs: the totals' and trace's leaves (as jd_rollout writes them), then the kept carries */
int jd_rollout_ck(const double *in, void **outs, long members, int threads) {
    jd_args a = {in, 0, 0, 0, outs, (double *)outs[%(n_outs)d], 0, members};
    return jd_parallel(&a, 0, threads);
}

int jd_rollout_vjp(const double *in, const double *ck, const double *ct_tot,
                   const double *ct_trace, double *ct_in, long members, int threads) {
    jd_args a = {in, ck, ct_tot, ct_trace, 0, 0, ct_in, members};
    return jd_parallel(&a, 1, threads);
}
"""


@dataclasses.dataclass(frozen=True)
class Program:
    """A built gradient kernel (forward with kept carries, and its reverse pass)
    and how to pack its inputs and cotangents."""
    forward_target: str
    vjp_target: str
    totals_tree: object
    totals_leaves: tuple    # (shape, dtype) per Totals leaf
    sample_leaves: tuple
    sample_tree: object
    varying: tuple          # the member-data elements the kernel reads
    grad_columns: tuple     # the columns of the member data (of ``varying``) with a derivative
    n_ck: int               # doubles kept per member and block (the carry, in-memory arrays too)
    blocks: int
    lanes: int
    compile_s: float


def _is_float(x) -> bool:
    return jnp.issubdtype(x.dtype, jnp.floating)


def _floats(tree) -> list:
    return [x for x in jax.tree.leaves(tree) if _is_float(x)]


def _with_floats(tree, floats):
    """``tree`` with its floating-point leaves replaced, in order, by ``floats``."""
    leaves, treedef = jax.tree.flatten(tree)
    it = iter(floats)
    return jax.tree.unflatten(treedef, [next(it) if _is_float(x) else x for x in leaves])


def _zeros(leaves) -> list:
    return [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]


def program(plant, model, camera, params, scenario, settings, realism,
            lanes: Optional[int] = None) -> Program:
    """Trace, emit and build the gradient kernel for these members (leading
    axis of plant, params, scenario and realism). Raises
    :class:`jdvs.kernel.Unsupported` where it cannot."""
    try:
        return _program(plant, model, camera, params, scenario, settings, realism, lanes)
    except Unsupported:
        raise
    except Exception as err:
        raise Unsupported(f"{type(err).__name__}: {err}") from err


def _program(plant, model, camera, params, scenario, settings, realism, lanes) -> Program:
    if settings.sensitivity_window:
        raise Unsupported("sensitivity_window: the kernel's reverse pass follows every step")
    # only the model and the camera are literals: a batched zero (a gain at 0) has a derivative
    n_plant = sum(int(np.prod(np.shape(x)[1:], dtype=int)) for x in jax.tree.leaves(plant))
    n_fixed = n_plant + sum(int(np.size(x)) for x in jax.tree.leaves((model, camera)))
    shared = {i: v for i, v in kernel.shared_values(plant, model, camera, params, scenario,
                                                    realism).items() if n_plant <= i < n_fixed}
    t = kernel.trace(plant, model, camera, params, scenario, settings, realism, lanes, shared)
    if any(np.dtype(dt) != np.float64 for _, dt in t.mems):
        raise Unsupported("an in-memory carry array that is not float64 in reverse mode")
    lay = _layout(t)
    smp_leaves, smp_tree = jax.tree.flatten(t.sample0)
    tot_leaves, tot_tree = jax.tree.flatten(t.carry0.totals)
    n_sample = sum(map(kernel._size, smp_leaves))
    separate, functions, n_g, n_u = _functions(t, lay, n_sample)
    shapes = kernel._leaf_shapes
    n_tot = len(tot_leaves)
    n_ck = t.n_state + sum(n for n, _ in t.mems)
    driver = _DRIVER % dict(
        ns=t.n_state, nm=max(len(t.varying), 1), np=n_sample, ng=n_g, nq=lay.n_q,
        na=len(lay.grad_elems), nt=len(lay.tot_g), blocks=t.blocks, rec=settings.record_every,
        nb=len(t.mems), nu=n_u, nck=n_ck, tot_g=", ".join(map(str, lay.tot_g)) or "0",
        mem_sizes=", ".join(str(n) for n, _ in t.mems) or "0", n_outs=n_tot + len(smp_leaves),
        store_totals=kernel._stores(shapes(tot_leaves), kernel.totals_slots(t), "S", "b"),
        store_sample=kernel._stores(shapes(smp_leaves), list(range(n_sample)), "P",
                                    f"b * {t.blocks} + k", first=n_tot))
    source = kernel.translation_units(kernel._PRELUDE % dict(lanes=t.lanes), separate,
                                      functions + driver)
    (fwd, vjp), spent = kernel.build_library(source, _FFI, ("jd_ck_handler", "jd_vjp_handler"))
    slot = {i: j for j, i in enumerate(t.varying)}
    return Program(forward_target=fwd, vjp_target=vjp, totals_tree=tot_tree,
                   totals_leaves=shapes(tot_leaves), sample_leaves=shapes(smp_leaves),
                   sample_tree=smp_tree, varying=t.varying,
                   grad_columns=tuple(slot[i] for i in lay.grad_elems), n_ck=n_ck,
                   blocks=t.blocks, lanes=t.lanes, compile_s=spent)


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Where the cotangents live: ``tot_g`` the G slot of each float total (in
    the totals' element order), ``n_q`` the float sample elements (Q), and of
    the member data the float elements (``float_elems``) and those read from M
    (``grad_elems``, whose derivatives A sums)."""
    tot_g: tuple
    n_q: int
    float_elems: tuple
    grad_elems: tuple


def _layout(t: kernel.Traced) -> _Layout:
    st_leaves = jax.tree.leaves(t.carry0)
    s_to_g, g = {}, 0
    for leaf, x in enumerate(st_leaves):
        if _is_float(x) and t.s_start[leaf] is not None:
            for i in range(kernel._size(x)):
                s_to_g[t.s_start[leaf] + i] = g + i
            g += kernel._size(x)
    tot_slots = kernel.totals_slots(t)
    tot_g, k = [], 0
    for x in jax.tree.leaves(t.carry0.totals):
        n = kernel._size(x)
        if _is_float(x):
            tot_g += [s_to_g[s] for s in tot_slots[k:k + n]]
        k += n
    n_q = sum(kernel._size(x) for x in jax.tree.leaves(t.sample0) if _is_float(x))
    m_dtypes = kernel._element_dtypes(jax.tree.leaves(t.member))
    float_elems = tuple(i for i, dt in enumerate(m_dtypes) if np.issubdtype(dt, np.floating))
    read = set(t.varying)
    return _Layout(tot_g=tuple(tot_g), n_q=n_q, float_elems=float_elems,
                   grad_elems=tuple(i for i in float_elems if i in read))


def _slots(t: kernel.Traced):
    """Fresh carry slots (the in-memory arrays at version 0) and the
    cotangent's: G elements for the small float leaves, the arrays ``B[nb +
    j]`` for the in-memory ones. Returns (state_in, step_out, g_in, g_out, n_g)."""
    st_leaves = jax.tree.leaves(t.carry0)
    nb = len(t.mems)
    state_in, _, step_out, _, _, _ = kernel._carry_slots(st_leaves)
    g_in, g_out, j, g = [], [], 0, 0
    for x in st_leaves:
        n = kernel._size(x)
        mem = n > kernel.MEM_MIN
        if mem:
            ct = kernel.Mem(f"B{nb + j}", tuple(x.shape), np.dtype(x.dtype), [0])
            j += 1
        if not _is_float(x):
            continue
        if mem:
            g_in += [ct] + [None] * (n - 1)
            g_out += [ct] + [None] * (n - 1)
        else:
            g_in += [(f"G[{g + i}]", np.float64) for i in range(n)]
            g_out += [f"N[{g + i}]" for i in range(n)]
            g += n
    return state_in, step_out, g_in, g_out, g


def _vjp_jaxprs(t: kernel.Traced, lay: _Layout):
    """The closed jaxprs of ``jd_step_vjp(state, member, ct_state, ct_sample,
    acc) -> (ct of the state, acc + ct of the member data)`` and
    ``jd_init_vjp(member, ct_state, acc) -> acc + ct of the member data``, in
    the float leaves (:func:`_floats`)."""
    position = {e: k for k, e in enumerate(lay.float_elems)}

    def accumulate(acc, g_member):
        flat = jnp.concatenate([jnp.ravel(x) for x in g_member])
        return [acc[a] + flat[position[i]] for a, i in enumerate(lay.grad_elems)]

    def step_vjp(state, member, ct_state, ct_sample, acc):
        def f(fs, fm):
            out, smp = t.step(_with_floats(state, fs), _with_floats(member, fm))
            return _floats(out), _floats(smp)

        _, back = jax.vjp(f, _floats(state), _floats(member))
        g_state, g_member = back((ct_state, ct_sample))
        return g_state, accumulate(acc, g_member)

    def init_vjp(member, ct_state, acc):
        _, back = jax.vjp(lambda fm: _floats(t.first(_with_floats(member, fm))[0]), _floats(member))
        return accumulate(acc, back(ct_state)[0])

    ct_state0 = _zeros(_floats(t.carry0))
    acc0 = [jax.ShapeDtypeStruct((), jnp.float64)] * len(lay.grad_elems)
    return (jax.make_jaxpr(step_vjp)(t.carry0, t.member, ct_state0, _zeros(_floats(t.sample0)), acc0),
            jax.make_jaxpr(init_vjp)(t.member, ct_state0, acc0))


def _functions(t: kernel.Traced, lay: _Layout, n_sample: int) -> tuple[tuple, str, int, int]:
    """The C of jd_step_vjp (its own writes to the primal arrays undone at its
    end), built in a unit of its own: half the source, its build the longest
    part of the kernel's; and of jd_init, jd_step_log (the step, logging what
    it overwrites in memory), jd_step_restore and jd_init_vjp. Also the
    number of G slots and of logged elements per step."""
    closed_step, closed_init = _vjp_jaxprs(t, lay)
    primal = tuple(f"B{j}" for j in range(len(t.mems)))
    q_in = [(f"Q[{i}]", np.float64) for i in range(lay.n_q)]
    a_in = [(f"A[{a}]", np.float64) for a in range(len(lay.grad_elems))]
    a_out = [f"A[{a}]" for a in range(len(lay.grad_elems))]
    state_in, _, g_in, g_out, n_g = _slots(t)
    vjp_src = kernel.function_source(
        "jd_step_vjp", closed_step, state_in + t.member_in + g_in + q_in + a_in, g_out + a_out,
        t.lanes, ("S", "M", "G", "Q", "A", "N"), em=kernel.Emitter(t.lanes, symbolic=True, undo=primal),
        epilogue=lambda e: e.restore_lines())
    _, _, g_in, _, _ = _slots(t)
    init_vjp_src = kernel.function_source("jd_init_vjp", closed_init, t.member_in + g_in + a_in,
                                          a_out, t.lanes, ("M", "G", "A"),
                                          em=kernel.Emitter(t.lanes, symbolic=True))
    # the forward pass runs the logged step too (into a scratch log): one copy of the step to build
    state_in, step_out, _, _, _ = _slots(t)
    log = kernel.Emitter(t.lanes, undo=primal)
    log_src = kernel.function_source("jd_step_log", t.closed, state_in + t.member_in,
                                     step_out + [f"P[{i}]" for i in range(n_sample)], t.lanes,
                                     ("S", "M", "N", "P", "U"), em=log, epilogue=_log_lines)
    init = kernel.function_source("jd_init", t.closed_init, t.member_in, t.init_out, t.lanes)
    return ((vjp_src,), init + log_src + _restore_source(log.saved, len(t.mems)) + init_vjp_src,
            n_g, len(log.saved))


def _log_lines(em: kernel.Emitter) -> list:
    """C lines that keep what the step overwrote in memory: U[2k] the old
    value, U[2k + 1] its position, per element written."""
    out = []
    for k, (_, pos, old) in enumerate(em.saved):
        out.append(f"    U[{2 * k}] = {old};")
        at = f"(double){pos}" if pos.isdigit() else f"(double)LN({pos})"
        out.append(f"    L LN(U[{2 * k + 1}]) = {at};")
    return out


def _restore_source(saved, nb: int) -> str:
    """``jd_step_restore(U, B)``: the logged writes of one step undone, last first."""
    decls = "".join(f" vd *B{j} = (vd *)B[{j}];" for j in range(nb))
    lines = [f"    L LN({name}[(long)LN(U[{2 * k + 1}])]) = LN(U[{2 * k}]);"
             for k, (name, _, _) in reversed(list(enumerate(saved)))]
    return ("static inline void jd_step_restore(vd U[], void *B[]) {\n    (void)U; (void)B;"
            + decls + "\n" + "\n".join(lines) + "\n}\n")


def _float_rows(leaves, shapes, members: int, trailing: tuple) -> jax.Array:
    """The float leaves' values as one (members, *trailing, -1) float64 array."""
    rows = [jnp.reshape(x, (members,) + trailing + (-1,)).astype(jnp.float64)
            for x, (_, dt) in zip(leaves, shapes) if np.issubdtype(dt, np.floating)]
    return jnp.concatenate(rows, axis=-1) if rows else jnp.zeros((members,) + trailing + (1,))


def rollout_of(prog: Program, flat_in, threads: int = 1):
    """:func:`jdvs.kernel.rollout_of` with a reverse-mode derivative in
    ``flat_in`` (:func:`jdvs.kernel.member_data` of ``prog``)."""
    from jdvs.loop_types import Rollout

    members = flat_in.shape[0]
    out_shapes = ([jax.ShapeDtypeStruct((members,) + s, dt) for s, dt in prog.totals_leaves]
                  + [jax.ShapeDtypeStruct((members, prog.blocks) + s, dt)
                     for s, dt in prog.sample_leaves])
    n_tot = len(prog.totals_leaves)

    def unpack(outs):
        return Rollout(trace=jax.tree.unflatten(prog.sample_tree, outs[n_tot:]),
                       totals=jax.tree.unflatten(prog.totals_tree, outs[:n_tot]))

    def forward(x):
        ck = jax.ShapeDtypeStruct((members, prog.blocks * prog.n_ck), jnp.float64)
        outs = jax.ffi.ffi_call(prog.forward_target, out_shapes + [ck], vmap_method="sequential")(
            x, threads=np.int64(threads))
        return unpack(outs[:-1]), outs[-1]

    @jax.custom_vjp
    def run(x):
        return forward(x)[0]

    def run_fwd(x):
        out, ck = forward(x)
        return out, (x, ck)

    def run_bwd(res, ct):
        x, ck = res
        ct_tot = _float_rows(jax.tree.leaves(ct.totals), prog.totals_leaves, members, ())
        ct_trace = _float_rows(jax.tree.leaves(ct.trace), prog.sample_leaves, members,
                               (prog.blocks,))
        n_a = max(len(prog.grad_columns), 1)
        # vmapped (jax.jacrev: one cotangent per output row), one reverse pass per cotangent
        g = jax.ffi.ffi_call(prog.vjp_target, jax.ShapeDtypeStruct((members, n_a), jnp.float64),
                             vmap_method="sequential")(
            x, ck, ct_tot, ct_trace, threads=np.int64(threads))
        ct_x = jnp.zeros_like(x)
        if prog.grad_columns:
            ct_x = ct_x.at[:, np.asarray(prog.grad_columns)].set(g)
        return (ct_x,)

    run.defvjp(run_fwd, run_bwd)
    return run(flat_in)


def rollout(prog: Program, plant, model, camera, params, scenario, settings, realism,
            threads: int = 1):
    """``jax.vmap(sim.rollout)`` over the members through the gradient kernel:
    a Rollout whose reverse-mode derivative in plant, params, scenario and
    realism runs in C. Traceable (call it under jit)."""
    return rollout_of(prog, kernel.member_data(prog, plant, model, camera, params, scenario,
                                               realism), threads)
