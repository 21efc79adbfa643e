# GPU call: training-loop benchmark (default preset) then the look-ahead sweep; JSON to $OUT.
source benchmarks/gpu/setup.sh
timeout --foreground 330 python -m experiments.bench_train env=point_circle1 epochs=2 \
  out=$OUT/train_point_default.json 2>&1 | grep -v warp | tail -15
timeout --foreground $((560 - SECONDS)) python -m experiments.bench_lookahead preset=full \
  cem_n=1,16,256,1024 prototype_n=1 prototype_h=5,15,30 repeats=10 \
  out=$OUT/lookahead_full.json 2>&1 | grep -v warp | tail -60
