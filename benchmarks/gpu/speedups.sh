# GPU call (not yet run): which speed-ups pay on a GPU. Look-ahead with the H steps unrolled
# (float32 / bf16) at N = 1, 1024, 4096, H = 15; then the default-preset training loop with the
# scans unrolled by 8, with bf16 activations, and at train ratio 16 (the 1e6-steps-in-20-min budget).
source benchmarks/gpu/setup.sh
timeout 200 python -m experiments.bench_lookahead preset=full n=1,1024,4096 h=15 prototype_n= \
  cem_n= unrolled_n=1,1024,4096 repeats=20 out=$OUT/lookahead_unrolled.json 2>&1 | grep -v warp | tail -14
for variant in "agent.scan_unroll=8" "agent.compute_dtype=bfloat16" "train_ratio=16"; do
  name=$(echo $variant | tr '.=' '__')
  timeout $(( (560 - SECONDS) / 3 + 60 )) python -m experiments.bench_train env=point_circle1 \
    epochs=1 $variant out=$OUT/train_$name.json 2>&1 | grep -v warp | tail -9
done
