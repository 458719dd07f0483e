"""Where the test suite's time goes: a summary of a ``JDVS_TEST_PROFILE`` file.

    JDVS_TEST_CACHE_DIR=$(mktemp -d) JDVS_TEST_PROFILE=prof.json python -m pytest   # cold
    python benchmarks/suite_profile.py prof.json --out results/suite/cold.json

prints (and writes) JSON: the CPU seconds of the test processes and of the
subprocesses the tests start, JAX's trace / lower / compile seconds in the
test processes, the span from the first test's start to the last one's end,
the tests that use the most CPU (their own and their subprocesses') and the
programs that take the most trace + lower + compile time summed over tests.
The profile's fields are written by tests/conftest.py.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import defaultdict

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from jdvs.files import write_json  # noqa: E402

STAGES = ("trace", "lower", "compile")


def summary(profile: dict, top: int = 20) -> dict:
    """The totals, the ``top`` tests by CPU seconds and programs by stage seconds."""
    tests = [v for k, v in profile.items() if k != "provenance"]  # write_json adds it
    cpu = lambda v: v.get("cpu", 0.0) + v.get("children_cpu", 0.0)
    programs = defaultdict(lambda: dict(tests=0, **{s: 0.0 for s in STAGES}))
    # JAX names a trace by the function, its lowering and compilation jit(function)
    base = lambda name: name[4:-1] if name.startswith("jit(") and name.endswith(")") else name
    for v in tests:
        for name in {base(n) for n in v.get("programs", {})}:
            programs[name]["tests"] += 1
        for name, stages in v.get("programs", {}).items():
            for s in STAGES:
                programs[base(name)][s] += stages.get(s, 0.0)
    by_test = sorted(profile.items(), key=lambda kv: -cpu(kv[1]))[:top]
    by_program = sorted(programs.items(), key=lambda kv: -sum(kv[1][s] for s in STAGES))[:top]
    r1 = lambda x: round(x, 1)
    return dict(
        tests=len(profile),
        span_s=r1(max(v["end"] for v in tests) - min(v["start"] for v in tests)),
        cpu_s=r1(sum(v.get("cpu", 0.0) for v in tests)),
        subprocess_cpu_s=r1(sum(v.get("children_cpu", 0.0) for v in tests)),
        stage_s={s: r1(sum(v.get(s, 0.0) for v in tests)) for s in STAGES},
        top_tests=[dict(test=k, cpu_s=r1(v.get("cpu", 0.0)), subprocess_cpu_s=r1(v.get("children_cpu", 0.0)),
                        wall_s=r1(v["end"] - v["start"]), worker=v.get("worker"))
                   for k, v in by_test],
        top_programs=[dict(program=k, tests=p["tests"], **{f"{s}_s": r1(p[s]) for s in STAGES})
                      for k, p in by_program],
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("profile", help="the file JDVS_TEST_PROFILE named")
    ap.add_argument("--top", type=int, default=20)
    ap.add_argument("--out", help="also write the summary here (JSON)")
    args = ap.parse_args(argv)
    with open(args.profile) as fh:
        s = summary(json.load(fh), args.top)
    if args.out:
        write_json(args.out, s)
    print(json.dumps(s, indent=1))


if __name__ == "__main__":
    main()
