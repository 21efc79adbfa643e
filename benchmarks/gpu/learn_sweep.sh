# GPU call: a short default-preset CLI run (car_circle1), then four preset=small runs at once.
source benchmarks/gpu/setup.sh
mkdir -p $OUT/runs
timeout --foreground 200 python -m experiments.run env=car_circle1 steps=15000 video=false \
  logdir=/tmp/runs/car_default 2>&1 | grep -v warp | tail -5
cp /tmp/runs/car_default/metrics.jsonl $OUT/runs/car_default.jsonl
export XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_PYTHON_CLIENT_MEM_FRACTION=0.2
left=$((570 - SECONDS))
common="env=point_circle1 preset=small steps=400000 video=false checkpoint_every=1000000"
timeout --foreground $left python -m experiments.run $common logdir=/tmp/runs/old \
  agent.world_model.reward_multiplier=1 agent.world_model.bins=63 > $OUT/runs/old.log 2>&1 &
timeout --foreground $left python -m experiments.run $common logdir=/tmp/runs/new > $OUT/runs/new.log 2>&1 &
timeout --foreground $left python -m experiments.run $common logdir=/tmp/runs/floor \
  agent.behaviour.return_norm_floor=0.1 > $OUT/runs/floor.log 2>&1 &
timeout --foreground $left python -m experiments.run $common logdir=/tmp/runs/control policy=control \
  > $OUT/runs/control.log 2>&1 &
sleep $((left - 15))
for r in old new floor control; do cp /tmp/runs/$r/metrics.jsonl $OUT/runs/$r.jsonl; done
wait
