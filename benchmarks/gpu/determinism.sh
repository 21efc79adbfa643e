# GPU call: does `deterministic=true` make a training run repeat bit for bit on a GPU, and do runs
# repeat without it? Four short runs of one seed (preset=small, point_circle1, STEPS env steps,
# no evals but the final one, no video), in the order true, true, false, false; each pair's
# metrics.jsonl compared line by line with the perf/ figures left out. JSON to
# $OUT/determinism.json: per pair, equal or the first differing step and keys, and each run's
# median env steps/s (the small preset's, not the paper scale's speed cost).
#   bash benchmarks/gpu/determinism.sh            (STEPS=8192 by default; ≈ 4 × 1 min)
# Run 2026-12-24 on an H200 with STEPS=6144 under `timeout 330` (a loan's last minutes): the true
# pair ran (91 s and 42 s, the second from the compilation cache) and was equal; the call's limit
# cut the first false run, and a second call ran the second false run alone
# (benchmarks/results/determinism_small_h200/). Give it ≥ 360 s after the machine's start.
# (That cut left its python running into the next call: GNU timeout puts its command in a process
# group of its own, out of reach of a kill of the caller's group. The runs' timeout now keeps
# them in the caller's group (--foreground), and a run left over from an earlier call is killed
# at the start.)
pkill -f "logdir=/tmp/det/" 2>/dev/null
source benchmarks/gpu/setup.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false
STEPS=${STEPS:-8192}
for det in true false; do
  for i in 1 2; do
    timeout --foreground 240 python -m experiments.run env=point_circle1 preset=small steps=$STEPS seed=0 \
      deterministic=$det logdir=/tmp/det/${det}_$i eval_every=10000000 checkpoint_every=10000000 \
      video=false 2>&1 | grep -v warp | tail -2
  done
done
python - <<'EOF'
import json, os, statistics

def lines(run):
    with open(os.path.join("/tmp/det", run, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]

def strip(record):
    return {k: v for k, v in record.items() if not k.startswith("perf/")}

out = {}
for det in ("true", "false"):
    a, b = lines(f"{det}_1"), lines(f"{det}_2")
    first = None
    for ra, rb in zip(a, b):
        if strip(ra) != strip(rb):
            keys = sorted(k for k in strip(ra) if strip(ra).get(k) != strip(rb).get(k))
            first = {"step": ra["step"], "keys": keys[:12], "n_keys": len(keys)}
            break
    speeds = {
        run: statistics.median(r["perf/env_steps_per_s"] for r in lines(run)[1:] if "perf/env_steps_per_s" in r)
        for run in (f"{det}_1", f"{det}_2")
    }
    out[f"deterministic={det}"] = {
        "lines": [len(a), len(b)],
        "equal": first is None and len(a) == len(b),
        "first_difference": first,
        "env_steps_per_s_median": speeds,
    }
print(json.dumps(out, indent=1))
json.dump(out, open(os.path.join(os.environ["OUT"], "determinism.json"), "w"), indent=1)
EOF
