# @package _global_
# The 30-minute CPU learning run (issue 6 part 1): 32×32 images, a small world model, 16 envs.
steps: 100000
num_envs: 16
image_size: 32
action_repeat: 2
train_ratio: 2.0
prefill: 5000
replay_capacity: 100000
log_every: 2000
eval_every: 10000
eval_episodes: 8
eval_envs: 8
checkpoint_every: 10000
video_steps: 64
agent:
  batch_size: 16
  batch_length: 32
  world_model: {cnn_depth: 16, deter: 128, hidden: 128, stoch: 16, classes: 16, units: 128, layers: 2, bins: 63}
  behaviour: {units: 128, layers: 2, horizon: 10}
  discriminator: {units: 128, layers: 2}
  lookahead: {horizon: 10}
