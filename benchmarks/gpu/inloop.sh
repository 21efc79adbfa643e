# GPU call (≈ 9 min): where the shield's ≈ 1.7 ms floor at N = 1 goes. bench_lookahead at the
# paper-scale model, H = 15, N = 1 and 1,024, with the rows of 2026-12-17: `scan_params_only`
# (the per-call decision passed only the 75 parameter arrays it reads instead of the whole
# AgentState's 298: how much of the floor is the host's dispatch) and `scan_in_loop` /
# `scan_unrolled_bf16_in_loop` (16 decisions chained in one jitted scan, as the shield runs in
# training: the device time per decision), beside `scan`, the unrolled variants and CEM at 1,024
# (JSON inloop_default.json). Then the same dispatch-free rows with XLA's command buffers
# (CUDA graphs) extended to while loops and conditionals and no minimum graph size
# (inloop_cmdbuf.json): is the per-step floor kernel-launch cost?
source benchmarks/gpu/setup.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false
SWEEP="preset=full h=15 n=1,1024 unrolled_n=1,1024 in_loop_n=1,1024 in_loop=16 repeats=20"
timeout $((${FIRST_UNTIL:-380} - SECONDS)) python -m experiments.bench_lookahead $SWEEP \
  cem_n=1024 cem_h=15 prototype_n=1 prototype_h=15 out=$OUT/inloop_default.json 2>&1 \
  | grep -v warp | tail -32
XLA_FLAGS="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
  timeout $((${UNTIL:-560} - SECONDS)) python -m experiments.bench_lookahead $SWEEP \
  unrolled_n= cem_n= prototype_n= out=$OUT/inloop_cmdbuf.json 2>&1 | grep -v warp | tail -14
