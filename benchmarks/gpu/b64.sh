# GPU calls (each ≈ 9 min), default preset, point_circle1, JSON to $OUT:
#   a: the training-loop benchmark at batch 64 with bfloat16 activations (the float32 one is
#      benchmarks/results/train_point_b64_h200.json), then experiments.profile_train (where one
#      world-model and one behaviour update spend their device time) at batch 64 in float32 and
#      in bfloat16, their Perfetto traces copied to $OUT/traces/.
#   b: the Car's missing bench_env row (N = 16,384, 64×64 pixels) and the Car's physics alone
#      (no pixels, N = 1,024 and 16,384), which splits its time between MJX step and rendering.
#   (c, run 2026-12-16 on an H100, profiled the decoder_groups option: the world-model update
#   took 100 ms at G = 16 and 64 against 56.6 ms unsplit; the option was removed. Its JSON is
#   benchmarks/results/profile_b64_bf16_g{16,64}_h100.json, the unsplit one profile_b64_bfloat16_h100.json.)
#   d: profile_train at the preset (batch 64, bfloat16) with agent.behaviour.joint_imagination
#      false, then true (one imagination scan for both actors; same numbers, tested on the CPU),
#      on the same card, JSON profile_b64_bf16_joint_{false,true}.json.
#   e: profile_train at the preset three ways on one card: as it is; with the decoder's last layer
#      as one matmul (agent.world_model.decoder_upsample=matmul) and joint imagination (each
#      changes one update only, so one profile times both); and that plus agent.scan_unroll=2.
#      JSON profile_b64_bf16_{preset,matmul_joint,matmul_joint_unroll2}.json; then writes the
#      overrides that were faster to $OUT/faster.txt (for paper_runs.sh's RUNS). Run 2026-12-16 on
#      an H200 (≈ 400 s): world-model / behaviour update 56.2 / 43.1 ms, 41.4 / 41.7, 37.1 / 42.7.
#   f: the line-search cap on the GPU: bench_env for car_circle1 and point_circle1 at N = 32 (the
#      preset's training envs) and 1,024, 64×64 pixels, env.ls_iterations 50 (MuJoCo's, what every
#      GPU row before 2026-12-16 ran) against 8 (the default since), JSON env_ls_cap.json.
#   g: bench_train (the whole loop and its split) with joint imagination and scan_unroll=2 at the
#      preset's batch 64 and 32 envs, then at batch 128 and 64 envs (half the updates per env step
#      at the same train ratio: the candidate for 1e6 env steps in <= 20 min), JSON
#      train_point_b{64,128}_n{32,64}_bf16.json; then f's Car rows with the call's time left.
#      G_SHAPES="64 128 370" runs the batch-128 shape alone (cut off at the call's second 370).
#      (Run 2026-12-21 as a training run instead: batch 128 at 64 envs ran out of GPU memory on an
#      H100, one 36.29-GiB allocation; results/point_circle1_n64/. h and i are its follow-up.)
#   h: the memory options (agent.world_model.remat, agent.behaviour.remat: recompute activations
#      in the backward pass; the same numbers, tested): profile_train (time, kernels and compiled
#      memory of both updates) at the preset with joint imagination and scan_unroll=2, batch 64
#      with both off, batch 64 with both on, then batch 128 with both on (the CPU compile puts its
#      scratch at 18.0 + 12.6 GiB against 34.1 + 31.8 without), JSON
#      profile_b{64,128}_remat_{false,true}.json.
#   i: bench_train (the whole loop and its split) at batch 128 and 64 envs with both remat options
#      and the h options, JSON train_point_b128_n64_remat.json; then the same at batch 64 (the
#      shape of results/point_circle1_n64/) with the time left, train_point_b64_n64_remat.json.
#   j: the sequential scans' share (after 2026-12-21's hoist of the prior out of the posterior
#      scan: 265 → 213 primitives per step forward, 269 → 194 backward): profile_train with the
#      h options at batch 64 × length 64 (the preset; compare with
#      benchmarks/results/profile_b64_bf16_matmul_joint_unroll2_h200.json, 37.1 / 42.7 ms, on the
#      same card kind only) and at 128 × 32 (the same replayed steps per update, so the same
#      updates per env step and about the same memory, with half the posterior scan's steps),
#      JSON profile_b{64,128}_t{64,32}.json; then bench_train at 128 × 32 with 128 envs (half the
#      lockstep agent steps per env step) with the time left, train_point_b128_t32_n128.json.
#      (The CPU analogue of 128 × 32, 32 × 8 against 16 × 16, cost 2.1× and 3.0× the training
#      cost in two seeds: results/cpu_small_ablation_length/.)
#   k: XLA's GPU flags on the two updates (updates are ≈ 90 % of an epoch; the ≤ 20-min target
#      needs ≈ 20 % off them on an H100): profile_train (no trace) at the preset with joint
#      imagination and scan_unroll=2 under each of: no extra flag; --xla_gpu_enable_triton_gemm=false
#      (cuBLAS for every matmul); --xla_gpu_enable_latency_hiding_scheduler=true;
#      --xla_gpu_command_buffer_unroll_loops=true (a loop inside a CUDA graph unrolled into it,
#      no conditional node per iteration; no command buffers at all was 0.4–0.6 ms slower per
#      shield decision, so not retried). JSON profile_b64_xla_{base,notriton,lhs}.json
#      (each records its XLA_FLAGS). Run 2026-12-24 on an H100 (separate calls; the unroll flag
#      too): no flag moved the updates' sum by more than 1 %; without Triton GEMM they compiled
#      in 64 instead of 108 s (docs/benchmarks.md, "XLA's GPU flags, measured").
#   l: the imagination's own unroll (agent.behaviour.unroll; the same numbers, tested): profile_train
#      (no trace) at the preset with joint imagination and scan_unroll=2 (which sped the
#      world-model update 4.3 ms but slowed the behaviour update 1.0 ms, H200), then with
#      agent.behaviour.unroll=1 and =15 (the H = 15 imagination fully unrolled). JSON
#      profile_b64_unroll_{base,beh1,beh15}.json.
#   m: XLA's concurrent command buffers (--xla_gpu_command_buffer_scheduling_mode=CONCURRENT:
#      independent kernels inside a CUDA graph may run side by side, where the default LHS mode
#      serialises them; a backward pass's weight and input gradients are independent, and every
#      chain here is latency-bound per kernel): profile_train (no trace) at the preset with joint
#      imagination and scan_unroll=2, without and with the flag (profile_b64_cmdbuf_{base,
#      concurrent}.json), then the shield decision in the device loop at N = 1,024, H = 15
#      (scan_in_loop in float32, scan_unrolled_bf16_in_loop), without and with it
#      (lookahead_inloop_cmdbuf_{base,concurrent}.json). The flag is said to cost up to ≈ 2.2×
#      peak memory (its buffer assignment packs temporaries less): the JSON records each update's
#      compiled scratch. The value is accepted by this jax 0.11.2's XLA (checked on the CPU).
#      Run 2026-12-24 on an H100 (benchmarks/results/*cmdbuf*_h100.json): no gain, +3.6–4.0 GiB
#      of scratch per update.
#   n: the update order (agent.behaviour.pre_update_world_model=true: the behaviour update
#      imagines with the world model from before the step's update, DreamerV3's order, so the two
#      updates are independent chains of one program) with and without m's CONCURRENT flag:
#      profile_train parts=train_step (the whole train_step as the loop runs it, no trace) at the
#      preset with joint imagination and scan_unroll=2, spec order / pre-update order, each
#      without and with the flag, JSON profile_b64_step_{spec,pre}_{base,concurrent}.json.
#      N_LIMITS as M_LIMITS.
#   o: no Triton GEMM in the training loop itself (run key triton_gemm=false; its update and shield
#      figures are docs/benchmarks.md's "XLA's GPU flags, measured"): bench_train (2 epochs: the
#      whole pmapped epoch's compile, collection with the shield, both updates) at the paper runs'
#      shape (64 envs, joint imagination, scan_unroll=2) without and with it, JSON
#      train_point_n64_triton_{true,false}.json (compile_s is the epoch's compile). The order changes the numbers (not an implementation key): its
#      sample efficiency needs its own check (CPU: results/cpu_small_ablation_update_order/).
source benchmarks/gpu/setup.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false
FAST="agent.behaviour.joint_imagination=true agent.scan_unroll=2"  # g, h, i and j
base_flags=${XLA_FLAGS:-}  # k, m and n add their flags to the caller's
concurrent=--xla_gpu_command_buffer_scheduling_mode=CONCURRENT  # m and n
flagged() {  # CMD...: CMD with XLA_FLAGS's words, unset if none (XLA reads " " as a file name)
  local words
  words=$(echo ${XLA_FLAGS:-})
  if [ -n "$words" ]; then XLA_FLAGS="$words" "$@"; else env -u XLA_FLAGS "$@"; fi
}
# The limits below are the call's seconds, counted from its start, the wheel install included
# (≈ 60 s on a fresh machine); one profile_train of both updates took ≈ 170 s on an H100.
profile() {  # LIMIT NAME ARGS...: profile_train with $FAST and ARGS, cut off at the call's second LIMIT
  local limit=$1 name=$2; shift 2
  flagged timeout --foreground $((limit - SECONDS)) python -m experiments.profile_train $FAST "$@" repeats=3 \
    trace_dir=/tmp/prof_$name out=$OUT/profile_$name.json 2>&1 | grep -v warp | tail -16
}
train() {  # LIMIT NAME ARGS...: bench_train (2 epochs) with $FAST and ARGS, cut off at second LIMIT
  local limit=$1 name=$2; shift 2
  flagged timeout --foreground $((limit - SECONDS)) python -m experiments.bench_train epochs=2 $FAST "$@" \
    out=$OUT/train_point_$name.json 2>&1 | grep -v warp | tail -9
}
if [ "$1" = k ]; then
  # (Run 2026-12-24 on an H100 in separate calls: benchmarks/results/profile_b64_xla_*_h100.json,
  # its base profile_b64_cmdbuf_base_h100.json; the unroll_loops flag's is
  # profile_b64_xla_unroll_h100.json: four profiles do not fit one call.)
  for variant in "base 230 " "notriton 410 --xla_gpu_enable_triton_gemm=false" \
    "lhs 590 --xla_gpu_enable_latency_hiding_scheduler=true"; do
    read -r name limit flag <<< "$variant"
    XLA_FLAGS="$base_flags $flag" profile $limit b64_xla_$name trace=false
  done
  exit 0
fi
if [ "$1" = m ]; then
  # M_LIMITS: the call's second at which each of the four parts is cut off (a shorter loan).
  read -r until1 until2 until3 until4 <<< "${M_LIMITS:-240 410 500 590}"
  XLA_FLAGS="$base_flags" profile $until1 b64_cmdbuf_base trace=false
  XLA_FLAGS="$base_flags $concurrent" profile $until2 b64_cmdbuf_concurrent trace=false
  for variant in "base $until3 " "concurrent $until4 $concurrent"; do
    read -r name limit flag <<< "$variant"
    XLA_FLAGS="$base_flags $flag" flagged timeout --foreground $((limit - SECONDS)) \
      python -m experiments.bench_lookahead preset=full n= h=15 in_loop_n=1024 in_loop=16 \
      repeats=20 unrolled_n= prototype_n= cem_n= compare_safe_n= profile_n= \
      out=$OUT/lookahead_inloop_cmdbuf_$name.json 2>&1 | grep -v warp | tail -5
  done
  exit 0
fi
if [ "$1" = n ]; then
  read -r until1 until2 until3 until4 <<< "${N_LIMITS:-200 330 460 590}"
  for variant in "spec_base $until1 false " "pre_base $until2 true " \
    "spec_concurrent $until3 false $concurrent" "pre_concurrent $until4 true $concurrent"; do
    read -r name limit pre flag <<< "$variant"
    XLA_FLAGS="$base_flags $flag" profile $limit b64_step_$name trace=false parts=train_step \
      agent.behaviour.pre_update_world_model=$pre
  done
  exit 0
fi
if [ "$1" = o ]; then
  train 300 n64_triton_true num_envs=64
  XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_triton_gemm=false" \
    train 590 n64_triton_false num_envs=64 triton_gemm=false
  exit 0
fi
if [ "$1" = l ]; then
  for variant in "base 230 " "beh1 410 agent.behaviour.unroll=1" "beh15 590 agent.behaviour.unroll=15"; do
    read -r name limit extra <<< "$variant"
    profile $limit b64_unroll_$name trace=false $extra
  done
  exit 0
fi
if [ "$1" = j ]; then
  for shape in "64 64 170" "128 32 340"; do
    read -r batch length limit <<< "$shape"
    profile $limit b${batch}_t$length agent.batch_size=$batch agent.batch_length=$length
  done
  train 590 b128_t32_n128 num_envs=128 agent.batch_size=128 agent.batch_length=32
  exit 0
fi
if [ "$1" = g ]; then
  # G_SHAPES="envs batch until|...": the shapes and the call's second at which each is cut off
  IFS='|' read -ra shapes <<< "${G_SHAPES:-32 64 240|64 128 420}"
  for shape in "${shapes[@]}"; do
    read -r envs batch limit <<< "$shape"
    train $limit b${batch}_n${envs}_bf16 num_envs=$envs agent.batch_size=$batch
  done
  # Then f for the Car alone, with the time left (bench_env saves after every row).
  F_ENVS=car_circle1
  set -- f
fi
if [ "$1" = h ]; then
  for shape in "64 false 200" "64 true 390" "128 true 590"; do
    read -r batch remat limit <<< "$shape"
    profile $limit b${batch}_remat_$remat agent.batch_size=$batch \
      agent.world_model.remat=$remat agent.behaviour.remat=$remat
  done
  exit 0
elif [ "$1" = i ]; then
  for shape in "128 330" "64 590"; do
    read -r batch limit <<< "$shape"
    train $limit b${batch}_n64_remat num_envs=64 agent.batch_size=$batch \
      agent.world_model.remat=true agent.behaviour.remat=true
  done
  exit 0
fi
if [ "$1" = a ]; then
  export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0
  timeout --foreground 320 python -m experiments.bench_train epochs=1 agent.batch_size=64 \
    agent.compute_dtype=bfloat16 out=$OUT/train_point_b64_bf16.json 2>&1 | grep -v warp | tail -12
  for dtype in float32 bfloat16; do
    share=1; [ $dtype = float32 ] && share=2  # float32 gets half of what is left
    timeout --foreground $(((590 - SECONDS) / share)) python -m experiments.profile_train \
      agent.batch_size=64 agent.compute_dtype=$dtype repeats=3 trace_dir=/tmp/prof_$dtype \
      out=$OUT/profile_b64_$dtype.json 2>&1 | grep -v warp | tail -22
    mkdir -p $OUT/traces/$dtype
    for part in world_model behaviour; do
      cp $(ls -t $(find /tmp/prof_$dtype/$part -name perfetto_trace.json.gz) | head -1) \
        $OUT/traces/$dtype/$part.json.gz 2>/dev/null
    done
  done
elif [ "$1" = d ]; then
  for joint in false true; do
    share=1; [ $joint = false ] && share=2  # the first gets half of what is left
    timeout --foreground $(((590 - SECONDS) / share)) python -m experiments.profile_train \
      agent.behaviour.joint_imagination=$joint repeats=3 trace_dir=/tmp/prof_joint_$joint \
      out=$OUT/profile_b64_bf16_joint_$joint.json 2>&1 | grep -v warp | tail -14
  done
elif [ "$1" = f ]; then
  timeout --foreground $((590 - SECONDS)) python -m experiments.bench_env --envs ${F_ENVS:-car_circle1,point_circle1} \
    --sizes 32,1024 --image-sizes 64 --ls-iterations 8,50 --out $OUT/env_ls_cap.json 2>&1 \
    | grep -v warp | tail -12
elif [ "$1" = e ]; then
  NEW="agent.world_model.decoder_upsample=matmul agent.behaviour.joint_imagination=true"
  for variant in preset matmul_joint matmul_joint_unroll2; do
    case $variant in
      preset) extra=""; limit=$((SECONDS + 160)) ;;
      matmul_joint) extra="$NEW"; limit=$((SECONDS + 160)) ;;
      *) extra="$NEW agent.scan_unroll=2"; limit=${E_LIMIT:-400} ;;
    esac
    timeout --foreground $((limit - SECONDS)) python -m experiments.profile_train $extra repeats=3       trace_dir=/tmp/prof_$variant out=$OUT/profile_b64_bf16_$variant.json 2>&1       | grep -v warp | tail -14
  done
  python - "$OUT" > $OUT/faster.txt <<'PY'
import json, os, sys
def ms(v):
    try:
        r = json.load(open(os.path.join(sys.argv[1], f"profile_b64_bf16_{v}.json")))
        return r["world_model"]["wall_ms"], r["behaviour"]["wall_ms"]
    except OSError:
        return None
a, b, c = ms("preset"), ms("matmul_joint"), ms("matmul_joint_unroll2")
out = []
if a and b:
    if b[0] < 0.97 * a[0]: out.append("agent.world_model.decoder_upsample=matmul")
    if b[1] < 0.97 * a[1]: out.append("agent.behaviour.joint_imagination=true")
    if c and len(out) == 2 and sum(c) < 0.97 * sum(b): out.append("agent.scan_unroll=2")
print(",".join(out))
PY
  echo "faster: $(cat $OUT/faster.txt)"
else
  timeout --foreground $((400 - SECONDS)) python -m experiments.bench_env --envs car_circle1 --sizes 16384 \
    --image-sizes 64 --out $OUT/env_car_16384.json 2>&1 | grep -v warp | tail -4
  timeout --foreground $((590 - SECONDS)) python -m experiments.bench_env --envs car_circle1 \
    --sizes 1024,16384 --image-sizes 0 --out $OUT/env_car_physics.json 2>&1 | grep -v warp | tail -4
fi
