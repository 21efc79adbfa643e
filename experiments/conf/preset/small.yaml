# @package _global_
# The CPU learning run (issue 6 part 1): 32×32 images, a small world model, 16 envs. Alone on this
# 2-core CPU it makes ~1.3–1.7 updates/s: 56k env steps (≈3,300 updates) take ~40 minutes; that is
# results/cpu_small/. Every update imagines B·T starts × H steps for two actors, so the width of the
# latent MLPs and B·T dominate the cost; they are kept small here.
steps: 56000
num_envs: 16
image_size: 32
action_repeat: 2
train_ratio: 16.0
prefill: 2000
replay_capacity: 24000
log_every: 1024
eval_every: 2500
eval_episodes: 8
eval_envs: 8
checkpoint_every: 5000
video_steps: 64
agent:
  batch_size: 16
  batch_length: 16
  world_model: {cnn_depth: 8, deter: 64, hidden: 64, stoch: 8, classes: 8, units: 64, layers: 2, bins: 255, lr: 4.0e-4,
                reward_multiplier: 10.0}
  behaviour: {units: 64, layers: 2, horizon: 8, actor_lr: 1.5e-4, critic_lr: 2.0e-4, entropy: 1.0e-3}
  discriminator: {units: 64, layers: 2, lr: 2.0e-4}
  lookahead: {horizon: 8}
