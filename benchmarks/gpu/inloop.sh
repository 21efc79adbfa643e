# GPU call (≈ 9 min): where the shield's ≈ 1.7 ms floor at N = 1 goes. bench_lookahead at the
# paper-scale model, H = 15, N = 1 and 1,024, with the rows of 2026-12-17: `scan_params_only`
# (the per-call decision passed only the 83 parameter arrays it reads instead of the whole
# AgentState's 322: how much of the floor is the host's dispatch) and `scan_in_loop` /
# `scan_unrolled_bf16_in_loop` (16 decisions chained in one jitted scan, as the shield runs in
# training: the device time per decision), beside `scan`, the unrolled variants and CEM at 1,024
# (JSON inloop_default.json). Then the dispatch-free rows alone at H = 5 and 30 (inloop_h5_h30.json):
# with H = 15 they split a decision's device time into a per-call part and a per-step part (the
# per-call rows of lookahead_h200_full.json fit ≈ 1.1 ms per call + 50–60 µs per step at N <= 16;
# command buffers for while loops were measured slower on 2026-12-16 and are not retried).
# profile_n=1,1024 also traces the scan, scan_unrolled_bf16 and both in-loop rows under
# jax.profiler (experiments.tracing): per decision, the device's busy time, its kernels, and the
# time by model scope and op; idle_ms is the row's median minus that busy time.
# Ran 2026-12-22 on an H100 as `SHORT=1 ONLY_N=1024` (109 s of the call;
# benchmarks/results/lookahead_h15_n1024_h100_inloop_profile.json): in the device loop 2.72 ms
# (float32) and 1.79 ms (bf16 unrolled) per decision, 561 / 418 kernels. Every kernel ran inside
# a command buffer (CUDA graph), so the trace had no per-scope names. For the per-scope split, run
# the same with graphs off: XLA_FLAGS=--xla_gpu_enable_command_buffer= SHORT=1 ONLY_N=1024 ...
# Both ran in a later H100 loan the same day: the full sweep (429 s;
# lookahead_h15_h100_inloop_full.json, lookahead_h5_h30_h100_inloop.json: in the loop 0.720 ms at
# N = 1, 2.73 / 1.77 ms at N = 1,024) and graphs off (lookahead_h15_n1024_h100_nocmdbuf_profile.json:
# 0.4-0.6 ms slower per decision; the trace names the loop body only as while/body).
source benchmarks/gpu/setup.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false
# SHORT=1 (a call of ≈ 430 s, for a loan with little device time left): the first sweep without
# the prototype rows and N = 1's unrolled rows (all measured before), and no second sweep.
# ONLY_N=1024 (with SHORT=1; ≈ 250 s): that N alone, and no per-call unrolled rows.
NS=${ONLY_N:-1,1024}
SWEEP="preset=full n=$NS in_loop_n=$NS in_loop=16 repeats=20 profile_n=$NS"
if [ -n "$ONLY_N" ]; then MORE="unrolled_n= prototype_n="
elif [ -n "$SHORT" ]; then MORE="unrolled_n=1024 prototype_n="
else MORE="unrolled_n=1,1024 prototype_n=1"; fi
timeout --foreground $((${FIRST_UNTIL:-430} - SECONDS)) python -m experiments.bench_lookahead $SWEEP $MORE h=15 \
  compare_safe_n= cem_n=1024 cem_h=15 prototype_h=15 out=$OUT/inloop_default.json 2>&1 \
  | grep -v warp | tail -70
[ -n "$SHORT" ] && exit 0
timeout --foreground $((${UNTIL:-575} - SECONDS)) python -m experiments.bench_lookahead preset=full h=5,30 \
  n= unrolled_n= cem_n= prototype_n= compare_safe_n= in_loop_n=1,1024 in_loop=16 repeats=20 profile_n= \
  out=$OUT/inloop_h5_h30.json 2>&1 | grep -v warp | tail -14
