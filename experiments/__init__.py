"""Entry points: training, evaluation, plots, videos and benchmarks (the only layer with I/O)."""
