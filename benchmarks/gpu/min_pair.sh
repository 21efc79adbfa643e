# One GPU call (≈ 9.5 min) for a short loan: the two measurements wanted most.
# 1. Issue 5: the shield's decision at the paper-scale model, H = 15, N = 1 and 1,024, per call
#    (`scan`) and dispatch-free (`scan_in_loop`: 16 decisions chained in one jitted scan, as the
#    shield runs in training), and at N = 1,024 with both actors rolled out
#    (`scan_compare_safe`, lookahead.compare_safe), JSON inloop_min.json (≈ 280 s).
# 2. Issue 6: bench_train at batch 128 with 64 envs (half the updates per env step at the same
#    train ratio), with the call's time left (b64.sh g's batch-128 shape alone, then the Car's
#    line-search rows if time is left).
source benchmarks/gpu/setup.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false
timeout --foreground 280 python -m experiments.bench_lookahead preset=full h=15 n=1,1024 unrolled_n= cem_n= \
  prototype_n= compare_safe_n=1024 in_loop_n=1,1024 in_loop=16 repeats=20 out=$OUT/inloop_min.json 2>&1 \
  | grep -v warp | tail -20
G_SHAPES="64 128 $((${UNTIL:-585} - SECONDS))" timeout --foreground $((${UNTIL:-588} - SECONDS)) \
  bash benchmarks/gpu/b64.sh g
