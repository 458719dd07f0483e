"""Where a compiled rollout's step spends its operations, by named stage.

jdvs's step names its stages with ``jax.named_scope`` (``sense``,
``dfc_memory``, ``estimate``, ``law``, ``predict``, ``hold``, ``plant``,
``guard``, ``record``; the law's model terms inside ``law``), and XLA keeps
the scope path in every instruction's ``op_name`` metadata. This module
reads an optimised HLO module's text (``jax.jit(f).lower(...).compile()
.as_text()``) and, for the while loop that runs the plant steps, counts per
stage:

- ``thunks``: the instructions the CPU runtime executes one by one per step
  (the loop body's instructions and those of the computations it calls,
  fusions counted once; parameters, tuples, get-tuple-element, bitcasts and
  constants are free);
- ``fusions`` and ``custom_calls`` (LAPACK) among them;
- ``fused_ops``: the elementwise and other operations inside the fusions;
- ``bytes_out``: the bytes the thunks write per step (their output shapes),
  an estimate of the memory traffic.

The counts are of the program text: a nested loop's body (the path's
``searchsorted``) and both branches of a conditional count once per step.

A fusion counts for the stage of its own ``op_name`` (XLA names it after its
root). Used by ``benchmarks/step_stages.py``.
"""

from __future__ import annotations

import collections
import re

STAGES = ("sense", "dfc_memory", "estimate", "law", "predict", "hold", "plant", "guard", "record")
FREE = {"parameter", "get-tuple-element", "tuple", "bitcast", "constant", "after-all",
        "opt-barrier"}
CONTROL = {"while", "conditional", "call"}
_HEADER = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) \(.*\) -> .*\{$")
_NAME = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = ")
_CALLS = re.compile(r"\b(calls|body|condition|to_apply|true_computation|false_computation)=%?([\w.\-]+)")
_BRANCHES = re.compile(r"branch_computations=\{([^}]*)\}")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_SHAPE = re.compile(r"\b(pred|s8|s16|s32|s64|u8|u16|u32|u64|f16|bf16|f32|f64|c64|c128)\[([\d,]*)\]")
_BYTES = dict(pred=1, s8=1, u8=1, s16=2, u16=2, f16=2, bf16=2, s32=4, u32=4, f32=4,
              s64=8, u64=8, f64=8, c64=8, c128=16)


class Instruction(collections.namedtuple("Instruction", "name op type_text calls op_name operands")):
    """One HLO instruction: its opcode, result type text, called computations
    (kind, name), op_name metadata and operand text."""


def _split_type(rest: str) -> tuple[str, str]:
    """(result type text, text after it) of ``TYPE op(...)...``."""
    if rest.startswith("("):
        depth = 0
        for i, ch in enumerate(rest):
            depth += ch == "("
            depth -= ch == ")"
            if depth == 0:
                return rest[:i + 1], rest[i + 1:].lstrip()
    head, _, tail = rest.partition(" ")
    return head, tail


def parse(text: str) -> dict[str, list[Instruction]]:
    """Computation name -> its instructions, from an HLO module's text."""
    comps, current = {}, None
    for line in text.splitlines():
        head = _HEADER.match(line)
        if head:
            current = comps.setdefault(head.group(1), [])
            continue
        m = _NAME.match(line)
        if current is None or not m:
            continue
        type_text, tail = _split_type(line[m.end():])
        op = tail.split("(", 1)[0].strip()
        calls = [(k, v) for k, v in _CALLS.findall(tail)]
        for group in _BRANCHES.findall(tail):
            calls += [("branch", b.strip().lstrip("%")) for b in group.split(",") if b.strip()]
        name = _OP_NAME.search(tail)
        operands = tail[len(op) + 1:].split("), ", 1)[0] if "(" in tail else ""
        current.append(Instruction(m.group(1), op, type_text, calls, name.group(1) if name else "",
                                   operands))
    return comps


def stage_of(op_name: str) -> str:
    """The first step stage named on ``op_name``'s scope path, with the scope
    below it when that is a named scope too (``law/model_terms``); "other"
    outside the stages (the scan's bookkeeping, set-up, metrics), and
    "unattributed" for an instruction XLA made without an op_name."""
    if not op_name:
        return "unattributed"
    parts = op_name.split("/")
    for i, p in enumerate(parts):
        if p in STAGES:
            sub = next((q for q in parts[i + 1:-1] if q in SUBSTAGES), None)
            return f"{p}/{sub}" if sub else p
    return "other"


# the scopes inside a stage (jdvs.dynamics.model_terms, jdvs.law.direct_visual_torque)
SUBSTAGES = {"model_terms", "image_jacobian", "manipulability", "dfc", "weight", "solve"}


def written_bytes(comps: dict, ins: Instruction) -> int:
    """Bytes an instruction writes: its result, except that a dynamic-update-slice
    (alone or as a fusion's root) writes its update in place."""
    root = ins
    if ins.op == "fusion":
        body = comps.get(ins.calls[0][1], [])
        root = body[-1] if body else ins  # the ROOT line ends a computation's text
    if root.op == "dynamic-update-slice":
        shapes = _SHAPE.findall(root.operands)
        if len(shapes) >= 2:  # operands printed with their types
            return out_bytes("%s[%s]" % shapes[1])
        names = [a.strip().lstrip("%") for a in root.operands.split(",")]
        types = {j.name: j.type_text for j in comps.get(ins.calls[0][1], [])} if ins.op == "fusion" else {}
        if len(names) >= 2 and names[1] in types:
            return out_bytes(types[names[1]])
    return out_bytes(ins.type_text)


def out_bytes(type_text: str) -> int:
    total = 0
    for dtype, dims in _SHAPE.findall(type_text):
        n = 1
        for d in dims.split(","):
            if d:
                n *= int(d)
        total += n * _BYTES[dtype]
    return total


def _reachable(comps: dict, root: str, skip_whiles: bool) -> list[str]:
    """Non-fusion computations executed from ``root`` (root first); with
    ``skip_whiles``, not descending into nested while loops."""
    seen, order, todo = set(), [], [root]
    while todo:
        c = todo.pop()
        if c in seen or c not in comps:
            continue
        seen.add(c)
        order.append(c)
        for ins in comps[c]:
            if ins.op == "fusion":
                continue
            if ins.op == "while" and skip_whiles and c != root:
                continue
            todo += [name for _, name in ins.calls]
    return order


def _fusion_ops(comps: dict, name: str) -> collections.Counter:
    out = collections.Counter()
    for ins in comps.get(name, []):
        if ins.op in FREE:
            continue
        if ins.op == "fusion":
            for _, sub in ins.calls:
                out.update(_fusion_ops(comps, sub))
        else:
            out[stage_of(ins.op_name)] += 1
    return out


def step_loops(comps: dict) -> list[tuple[str, int]]:
    """(body computation, law-scoped instruction count) of every while loop whose
    body runs the control law itself (not through a nested loop), most first."""
    found = []
    for c, instrs in comps.items():
        for ins in instrs:
            if ins.op != "while":
                continue
            body = dict(ins.calls).get("body")
            law = 0
            for comp in _reachable(comps, body, skip_whiles=True):
                for j in comps[comp]:
                    if j.op == "while" and comp != body:
                        continue
                    if j.op == "fusion":
                        law += sum(v for k, v in _fusion_ops(comps, j.calls[0][1]).items()
                                   if k.startswith("law"))
                    law += stage_of(j.op_name).startswith("law")
            if law:
                found.append((body, law))
    return sorted(found, key=lambda x: -x[1])


def stage_counts(text: str) -> dict:
    """Per stage of the step loop (the loop body with the most law operations):
    thunks, fusions, custom_calls, fused_ops and bytes_out per step, and the
    totals."""
    comps = parse(text)
    loops = step_loops(comps)
    if not loops:
        raise ValueError("no while loop runs the control law in this module")
    body = loops[0][0]
    rows = collections.defaultdict(lambda: collections.Counter())
    for comp in _reachable(comps, body, skip_whiles=False):
        for ins in comps[comp]:
            if ins.op in FREE:
                continue
            st = stage_of(ins.op_name)
            r = rows[st]
            r["thunks"] += 1
            if ins.op not in CONTROL:  # a loop's or branch's result is its body's
                r["bytes_out"] += written_bytes(comps, ins)
            if ins.op == "fusion":
                r["fusions"] += 1
                for sub_stage, k in _fusion_ops(comps, ins.calls[0][1]).items():
                    rows[sub_stage]["fused_ops"] += k
            elif ins.op == "custom-call":
                r["custom_calls"] += 1
    keys = ("thunks", "fusions", "custom_calls", "fused_ops", "bytes_out")
    out = {st: {k: int(r[k]) for k in keys} for st, r in sorted(rows.items())}
    out["total"] = {k: int(sum(r[k] for r in rows.values())) for k in keys}
    return dict(stages=out, step_loop=body, loops_with_law=len(loops))


def _sub_jaxprs(params: dict):
    from jax.extend import core

    for v in params.values():
        for x in (v if isinstance(v, (list, tuple)) else (v,)):
            if isinstance(x, core.ClosedJaxpr):
                yield x.jaxpr
            elif isinstance(x, core.Jaxpr):
                yield x


def jaxpr_stage_counts(closed_jaxpr) -> dict:
    """Per stage, the primitive equations of a traced program (``jit(f).trace(
    ...).jaxpr``), sub-jaxprs (scan, cond, pjit, custom rules) walked: the size
    of what is lowered and compiled, before XLA's optimisation. A stage's name
    is read from each equation's name stack under those of its callers."""
    count = collections.Counter()

    def walk(jaxpr, prefix: str):
        for eqn in jaxpr.eqns:
            name = "/".join(p for p in (prefix, str(eqn.source_info.name_stack)) if p)
            subs = list(_sub_jaxprs(eqn.params))
            if subs:
                for sub in subs:
                    walk(sub, name)
            else:
                count[stage_of(f"{name}/{eqn.primitive.name}")] += 1

    walk(closed_jaxpr.jaxpr, "")
    return dict(sorted(count.items()), total=sum(count.values()))
