# @package _global_
# Paper scale (specs/nightmare_dreamer.md §6): 64×64 images, DreamerV3-size world model. Needs a GPU.
num_envs: 32
image_size: 64
action_repeat: 2
