# @package _global_
# Paper scale (specs/nightmare_dreamer.md §6): 64×64 images, DreamerV3-size world model. Needs a GPU.
num_envs: 32
image_size: 64
action_repeat: 2
# κ = 10 (the spec's default is 1): with κ = 1 the reward head predicted a constant on the CPU runs;
# results/point_circle1 and results/car_circle1 were trained with 10.
agent:
  world_model: {reward_multiplier: 10.0}
