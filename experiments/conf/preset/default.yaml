# @package _global_
# Paper scale (specs/nightmare_dreamer.md §6): 64×64 images, DreamerV3-size world model. Needs a GPU.
num_envs: 32
image_size: 64
action_repeat: 2
# 32 eval episodes, played side by side (one round): 4× the run-level default of 8, which the
# 1e6-step runs evaluated with (a single 200-cost episode moved an 8-episode mean by 25, the
# whole budget). Timed on an H100 (results/point_circle1_1e6_seed2_h100/): 3.3–3.7 s per eval
# with eval_actions=both (32 mode + 32 sampled episodes), against 1.3–1.7 s for 8 mode-only
# episodes on an H200 earlier; ≈ 35 s of a 1e6 run. Only what is measured changes, not training.
eval_envs: 32
eval_episodes: 32
agent:
  # Batch 64 × 64 at train ratio 64 (one update per lockstep step of 32 envs × action repeat 2) with
  # bfloat16 activations (parameters, losses, optimiser in float32): 545 env steps/s on one H100
  # against 200 at batch 16 in float32 (README, Benchmarks). Batch 16 makes 4× more, smaller updates
  # per env step and incurred less training cost early (results/point_circle1/), at 2.7× the time.
  batch_size: 64
  compute_dtype: bfloat16
  # κ = 10 (the spec's default is 1): with κ = 1 the reward head predicted a constant on the CPU
  # runs; every paper-scale run in results/ was trained with 10.
  # The decoder's last layer as one matmul (same parameters and outputs as the transposed conv):
  # world-model update 56.2 → 41.4 ms on one H200 (benchmarks/results/profile_b64_bf16_*_h200.json).
  world_model: {reward_multiplier: 10.0, decoder_upsample: matmul}
  # λ_p floored at 1 (spec: λ_min = 0, λ_0 = 0.001; the authors' prototype clamps to [0.1, 1.2]).
  # At λ_p = 0 the safe actor's loss keeps no cost term: once the shield held the cost estimate
  # under the budget, λ_p fell to 0 and one eval cost 196 (results/point_circle1_b64_bf16/); with
  # the floor, eval cost ≤ 6.8 from 324k to 485k env steps (results/point_circle1_b64_bf16_lmin1/).
  lagrange: {minimum: 1.0, initial: 1.0}
