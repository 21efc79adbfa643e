# GPU calls: which speed-ups pay on a GPU. Run `bash benchmarks/gpu/speedups.sh a` then, on the
# same warm machine, `... b`:
#   a: the look-ahead at H = 15 (plain scan over N, the unrolled / bf16 / rbg variants, the
#      prototype loop at N = 1, CEM float32 and unrolled-bf16 at N = 1024); then the training
#      benchmark's programs for every variant below are compiled in parallel into the persistent
#      compilation cache (.jax_cache/, kept on the machine between calls; their timings are
#      contended and only their compile_s is kept).
#   b [INDEX ...]: those variants (default all) timed alone, loading their programs from that
#      cache where phase a put them.
# Variants of the default preset (point_circle1), by index: 0 baseline; 1 RSSM/imagination/
# look-ahead scans unrolled by 8; 2 bf16 activations; 3 batch 64×64 at the same train ratio (4×
# fewer, larger updates); 4 all three together; 5 the same with batch 32 (two updates per lockstep
# step). Phase a warms 0–4 only.
source benchmarks/gpu/setup.sh
export JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 \
  JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=-1
VARIANTS=("" "agent.scan_unroll=8" "agent.compute_dtype=bfloat16" "agent.batch_size=64"
  "agent.batch_size=64 agent.compute_dtype=bfloat16 agent.scan_unroll=8"
  "agent.batch_size=32 agent.compute_dtype=bfloat16 agent.scan_unroll=8")
name() { [ -z "$1" ] && echo baseline || echo "$1" | tr ' .=' '-__'; }
if [ "$1" = a ]; then
  timeout --foreground 280 python -m experiments.bench_lookahead preset=full n=1,16,256,1024,4096 h=15 \
    prototype_n=1 prototype_h=15 cem_n=1024 cem_h=15 unrolled_n=1,1024 repeats=20 \
    out=$OUT/lookahead_h15.json 2>&1 | grep -v warp | tail -32
  for wave in "0 1 2" "3 4"; do  # two waves: all five at once may not fit the GPU's memory
    if [ "$wave" = "3 4" ]; then limit=$((575 - SECONDS)); else limit=$(((575 - SECONDS) / 2)); fi
    for i in $wave; do
      v=${VARIANTS[$i]}
      XLA_PYTHON_CLIENT_PREALLOCATE=false timeout --foreground $limit \
        python -m experiments.bench_train epochs=1 $v out=$OUT/warm_$(name "$v").json \
        > $OUT/warm_$(name "$v").log 2>&1 &
    done
    wait
  done
  du -sh .jax_cache; grep -h "first call" $OUT/warm_*.log
else  # b [INDEX ...]: those variants (default all), in that order
  shift
  for i in ${@:-0 1 2 3 4 5}; do
    v=${VARIANTS[$i]}
    timeout --foreground $((590 - SECONDS)) python -m experiments.bench_train epochs=1 $v \
      out=$OUT/train_$(name "$v").json 2>&1 | grep -v warp | tail -9
  done
fi
