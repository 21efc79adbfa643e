"""Hydra configuration files of `experiments.run` (the schema itself is `experiments.config`)."""
