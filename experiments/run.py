"""Train Nightmare Dreamer: `python -m experiments.run env=car_circle1 [key=value ...]`.

Hydra command line (design.md §4): `env=` one of the six Circle tasks, `preset=default|debug|small`,
any field as a dotted override (`agent.lookahead.horizon=20 seed=3`), `-m` for sweeps
(`-m seed=0,1,2`: one run directory per job under `logdir`). See docs/training.md.

The paper-scale `preset=default` on a machine without a GPU would take days; it stops with a note
suggesting `preset=debug` (a minute) or `preset=small` (the CPU learning run) unless `force=true`.
"""

from __future__ import annotations

import os
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from experiments import config as config_lib

config_lib.register()

CPU_NOTE = (
    "note: preset=default is paper scale (64x64 images, a DreamerV3-size world model, 1e6 env "
    "steps) and needs a GPU; this machine has none (JAX backend: {backend}).\n"
    "  Try `python -m experiments.run env={env} preset=debug` (about a minute) or `preset=small` "
    "(the CPU learning run), or add force=true to run paper scale on the CPU anyway."
)


def _logdir(node: DictConfig) -> str:
    """The run directory: Hydra's output dir, which is `logdir` (or `logdir/<overrides>` in -m)."""
    hydra_cfg = HydraConfig.get()
    if hydra_cfg.mode == RunMode.MULTIRUN:
        return hydra_cfg.runtime.output_dir
    return str(node.logdir)


def _override_keys(hydra_cfg) -> list[str] | None:
    """The dotted keys the command line set, or None if it also chose a config group (env=,
    preset=), which restates the run's config."""
    keys = []
    for override in hydra_cfg.overrides.task:
        key = override.split("=", 1)[0].lstrip("+~")
        if key in ("env", "preset"):
            return None
        keys.append(key)
    return keys


def saved_run(node: DictConfig, logdir: str, hydra_cfg) -> config_lib.RunConfig | None:
    """A resume that restates nothing: `logdir=RUN` plus only keys that may change on resume
    (steps, time_limit, eval keys, ...) continues RUN with its saved config.yaml, those keys
    applied. None when the command sets anything else (its config is then composed as usual
    and checked against the saved one), or there is no saved run there, or resume=false.
    `hydra_cfg`: the job's HydraConfig (its mode and command-line overrides)."""
    from experiments.logger import CONFIG_FILE

    keys = _override_keys(hydra_cfg)
    saved_path = os.path.join(logdir, CONFIG_FILE)
    if (
        hydra_cfg.mode == RunMode.MULTIRUN
        or keys is None
        or not config_lib.resume_only(keys)
        or not node.resume
        or not os.path.exists(saved_path)
    ):
        return None
    from omegaconf import OmegaConf

    changes = {key: OmegaConf.select(node, key) for key in keys}
    changes["logdir"] = logdir
    cfg = config_lib.from_saved(config_lib.load_saved(saved_path), changes)
    shown = ", ".join(f"{k}={v}" for k, v in changes.items() if k != "logdir")
    print(
        # train's own line ("resuming RUN at env step N") names the directory
        "config: the run directory's saved config.yaml" + (f", with {shown}" if shown else ""),
        file=sys.stderr,
    )
    return cfg


def _exit(code: int, logdir: str | None) -> None:
    """Exit with `code`, first removing the run directory if it is empty: Hydra creates it
    before `main` runs, and a run refused before writing anything should leave nothing."""
    try:
        if logdir and os.path.isdir(logdir) and not os.listdir(logdir):
            os.rmdir(logdir)
    except OSError:
        pass  # e.g. another process wrote to it meanwhile: keep it
    sys.exit(code)


@hydra.main(config_path="conf", config_name="config", version_base=None)
def main(node: DictConfig) -> None:
    """Validate the config, then train; errors print one clear line and exit non-zero."""
    logdir = None
    try:
        logdir = _logdir(node)
        saved = saved_run(node, logdir, HydraConfig.get())
        cfg = saved or config_lib.from_dictconfig(node, logdir=logdir)
    except config_lib.ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        _exit(2, logdir)
    # deterministic, triton_gemm: XLA reads its flags when the backend starts, below.
    flags = config_lib.run_xla_flags(cfg, os.environ.get("XLA_FLAGS", ""))
    if flags != os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = flags
    import jax  # after the config checks: starting the backend takes a moment

    if cfg.distributed:  # before anything below starts the backend
        from nightmare_jax import parallel

        try:
            parallel.start_distributed()
        except ValueError as err:  # e.g. JAX_NUM_PROCESSES=two
            print(f"distributed=true: {err}", file=sys.stderr)
            _exit(2, cfg.logdir)
    # The preset chosen now; a saved run's was checked (or forced) when it started.
    preset = None if saved else HydraConfig.get().runtime.choices.get("preset")
    backend = jax.default_backend()
    if preset == "default" and backend == "cpu" and not cfg.force:
        print(CPU_NOTE.format(backend=backend, env=cfg.env.name), file=sys.stderr)
        _exit(2, cfg.logdir)
    jax.config.update(
        "jax_compilation_cache_dir",
        os.environ.get("NIGHTMARE_JAX_CACHE", os.path.abspath(".jax_cache")),
    )

    from experiments import checkpoint as checkpoint_lib
    from experiments import train as train_lib

    try:
        summary = train_lib.train(cfg)
    except (
        train_lib.RunExistsError,
        train_lib.DivergedError,
        checkpoint_lib.CheckpointUnreadable,
        config_lib.ConfigError,
    ) as err:
        print(f"error: {err}", file=sys.stderr)
        _exit(1, cfg.logdir)
    except KeyboardInterrupt as err:  # a second Ctrl-C / SIGTERM (the first stops gracefully)
        print(
            f"interrupted ({err or 'KeyboardInterrupt'}): the work since the last checkpoint "
            f"is lost; re-run with logdir={cfg.logdir} to continue from it",
            file=sys.stderr,
        )
        _exit(130, cfg.logdir)
    print(
        f"done: {summary.get('env_steps')} env steps in {summary.get('elapsed_seconds', 0):.0f} s "
        f"({summary.get('wall_seconds', 0):.0f} s of epochs); "
        f"eval return {summary.get('eval_return_last10')}, cost {summary.get('eval_cost_last10')}; "
        f"run directory {cfg.logdir}"
    )


if __name__ == "__main__":
    main()
