#!/usr/bin/env bash
# One short check of jdvs on a GPU host (at most 5 minutes): `jdvs bench --quick`
# and one sweep chunk of 100 000 members x 2 s (2e8 plant steps of the paper's
# loop), its throughput printed as JSON.
#
#   bash benchmarks/gpu_check.sh            # use the JAX installed here (it must see a GPU)
#   bash benchmarks/gpu_check.sh --install  # first install the pinned CUDA build of JAX
#
# jdvs itself is installed with --no-deps, so that the host's JAX (a CUDA
# build) is kept. Environment: OUT (default results/bench/gpu), MEMBERS (default
# 100000), DURATION (s, default 2.0); REQUIRE_GPU=0 runs it on CPU (a smoke test).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-results/bench/gpu}
if [[ "${1:-}" == "--install" ]]; then
    python -m pip install -q "jax[cuda12]>=0.10.2,<0.11" numpy chex optax matplotlib tomli-w tqdm
fi
python -m pip install -q --no-deps -e .
python - <<'EOF'
import os, sys
import jax
if os.environ.get("REQUIRE_GPU", "1") != "0" and jax.default_backend() != "gpu":
    sys.exit(f"gpu_check: JAX's backend is {jax.default_backend()!r}, not 'gpu'; install a CUDA "
             "build of JAX (bash benchmarks/gpu_check.sh --install) or run on a GPU host")
print(f"gpu_check: {jax.devices()}", file=sys.stderr)
EOF
timeout 180 jdvs bench --quick --out "$OUT" --quiet
MEMBERS=${MEMBERS:-100000} DURATION=${DURATION:-2.0} OUT="$OUT" timeout 150 python - <<'EOF'
"""One chunk of MEMBERS members x DURATION s through jdvs's batched rollout."""
import json, math, os, time
import jax
import numpy as np
import jdvs
from jdvs import batch as bt, config as cfgmod, files, runner

jdvs.configure_cpu()
members, duration = int(os.environ["MEMBERS"]), float(os.environ["DURATION"])
omegas = 50
seeds = math.ceil(members / (7 * 2 * omegas))  # 7 controllers x 50 speeds x 2 paths x seeds
# metrics over the whole (short) run: no transient, which paper.toml sets to 2 periods
c = cfgmod.replace(cfgmod.load("configs/paper.toml"), "run", duration=duration, record_dt=min(duration, 0.5),
                   omegas=[1.0 + 0.02 * i for i in range(omegas)], seeds=seeds,
                   transient=0.0, transient_periods=0.0)
t0 = time.perf_counter()
p = bt.plan(c)
ids = range(min(members, len(p.members)))
batch = bt.build_members(p, ids)
build_s = time.perf_counter() - t0
n = jax.device_count()
fn, _ = runner.batched_rollout(runner.rollout_settings(batch), c.run.periods_for_residual, n)
calls = -(-len(ids) // n) * n
rows = runner.batch_rows(batch)
idx = [min(i, len(ids) - 1) for i in range(calls)]
plant, params, scen, real = rows(np.asarray(idx))
times = []
for _ in range(2):  # the first call compiles
    t = time.perf_counter()
    out, m = fn(plant, batch.model, batch.camera, params, scen, real)
    jax.block_until_ready(m)
    times.append(time.perf_counter() - t)
steps = calls * round(duration / c.run.dt)
ok = float((m.status == jdvs.metrics.STATUSES.index("ok")).mean())
report = dict(backend=jax.default_backend(), devices=[str(d) for d in jax.devices()],
              members=calls, duration_s=duration, plant_steps=steps, build_s=build_s,
              first_call_s=times[0], run_s=times[1], steps_per_s=steps / times[1], ok_fraction=ok)
files.write_json(os.path.join(os.environ["OUT"], "gpu_check.json"), report)
print(json.dumps(report, indent=1))
EOF
