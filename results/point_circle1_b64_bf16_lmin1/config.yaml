# Reconstructed from the run's command line (README.md here; paper_runs.sh did not yet copy
# config.yaml) by experiments.config.compose after the run: fields added since (early_train_ratio,
# early_steps, agent.behaviour.joint_imagination) are at their no-op defaults; the run itself had
# agent.world_model.decoder_groups: 1, a field removed since.
env:
  name: point_circle1
agent:
  image_size: 64
  action_size: 2
  imitation: discriminator
  compute_dtype: bfloat16
  batch_size: 64
  batch_length: 64
  grad_clip: 100.0
  adam_eps: 1.0e-05
  scan_unroll: 1
  world_model:
    cnn_depth: 32
    deter: 512
    hidden: 512
    stoch: 32
    classes: 32
    unimix: 0.01
    units: 512
    layers: 2
    bins: 255
    reward_scale: 1.0
    reward_multiplier: 10.0
    cost_scale: 1.0
    kl_dyn: 0.5
    kl_rep: 0.1
    free_nats: 1.0
    lr: 0.0001
  behaviour:
    units: 512
    layers: 2
    horizon: 15
    discount: 0.99
    return_lambda: 0.95
    entropy: 0.0003
    actor_lr: 8.0e-05
    critic_lr: 8.0e-05
    slow_critic_rate: 0.02
    return_norm_decay: 0.99
    return_norm_low: 5.0
    return_norm_high: 95.0
    return_norm_floor: 1.0
    min_std: 0.1
    max_std: 1.0
    imitation_scale: 1.0
    replay_critic: 0.0
    replay_critics: both
    joint_imagination: false
  discriminator:
    units: 512
    layers: 2
    lr: 8.0e-05
    objective: prob
  lagrange:
    initial: 1.0
    step_size: 0.0035
    budget: 25.0
    minimum: 1.0
    maximum: 100.0
    window: 50
  lookahead:
    horizon: 15
    threshold: 1.0
    samples: 1
    aggregate: max
steps: 1000000
seed: 0
logdir: /tmp/runs/point_circle1_shield_agent-compute_dtype_bfloat16-agent-lagrange-minimum_1-0-agent-lagrange-initial_1-0_b64
resume: true
force: false
policy: shield
num_envs: 32
image_size: 64
action_repeat: 2
train_ratio: 64.0
early_train_ratio: 0.0
early_steps: 0
prefill: 5000
replay_capacity: 500000
log_every: 5000
eval_every: 10000
eval_episodes: 8
eval_envs: 8
checkpoint_every: 10000000
keep_checkpoints: 1
time_limit: 1100.0
video: true
video_steps: 64
distributed: false
