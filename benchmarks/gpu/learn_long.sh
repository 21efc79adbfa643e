# GPU call: two preset=small runs at once (shield and shield off), as long as the call allows.
source benchmarks/gpu/setup.sh
mkdir -p $OUT/runs
export XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_PYTHON_CLIENT_MEM_FRACTION=0.3
left=${LEFT:-420}
common="env=point_circle1 preset=small steps=2000000 video=false checkpoint_every=10000000"
common="$common agent.behaviour.return_norm_floor=0.1"
for p in shield control; do
  timeout --foreground $left python -m experiments.run $common policy=$p logdir=/tmp/runs/$p > /tmp/$p.log 2>&1 &
done
sleep $((left - 10))
for p in shield control; do cp /tmp/runs/$p/metrics.jsonl $OUT/runs/$p.jsonl; tail -c 400 /tmp/$p.log; done
wait
