# @package _global_
# Tiny and CPU-friendly: a few thousand env steps in about a minute, for smoke tests and CI.
steps: 3000
num_envs: 4
image_size: 16
action_repeat: 2
train_ratio: 1.0
prefill: 500
replay_capacity: 4000
log_every: 500
eval_every: 1500
eval_episodes: 2
eval_envs: 2
checkpoint_every: 1500
video_steps: 16
agent:
  batch_size: 4
  batch_length: 8
  world_model: {cnn_depth: 4, deter: 16, hidden: 16, stoch: 4, classes: 4, units: 16, layers: 1, bins: 31}
  behaviour: {units: 16, layers: 1, horizon: 3}
  discriminator: {units: 16, layers: 1}
  lookahead: {horizon: 3}
