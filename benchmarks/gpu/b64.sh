# GPU call (one, ≈ 9 min): the training benchmark at batch 64 with bfloat16 activations (the
# batch-64 float32 figure is benchmarks/results/train_point_b64_h200.json), then the Car's missing
# bench_env row (N = 16,384, 64×64 pixels) and the Car's physics alone (no pixels, N = 1,024 and
# 16,384), which splits the Car's time between its MJX step and rendering. JSON to $OUT.
source benchmarks/gpu/setup.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false
timeout 330 python -m experiments.bench_train epochs=1 agent.batch_size=64 \
  agent.compute_dtype=bfloat16 out=$OUT/train_point_b64_bf16.json 2>&1 | grep -v warp | tail -12
timeout $((585 - SECONDS)) python -m experiments.bench_env --envs car_circle1 --sizes 16384 \
  --image-sizes 64 --out $OUT/env_car_16384.json 2>&1 | grep -v warp | tail -4
timeout $((595 - SECONDS)) python -m experiments.bench_env --envs car_circle1 --sizes 1024,16384 \
  --image-sizes 0 --out $OUT/env_car_physics.json 2>&1 | grep -v warp | tail -4
