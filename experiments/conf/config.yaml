# Primary config of `python -m experiments.run`: the schema of experiments/config.py, then the env
# and preset groups. Order matters: presets override the schema's defaults, the CLI overrides both.
defaults:
  - run_schema
  - _self_
  - env: car_circle1
  - preset: default
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

hydra:
  # Hydra's working directory is the run directory itself; experiments.run writes config.yaml there.
  output_subdir: null
  run:
    dir: ${logdir}
  sweep:
    dir: ${logdir}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [logdir, steps, resume, force]
