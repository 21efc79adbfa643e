"""Run configuration: frozen dataclasses, their Hydra schema, and the one conversion between them.

`RunConfig` (frozen, hashable, with `nightmare_jax.AgentConfig` inside) is what the code sees. Hydra
sees a mutable mirror generated from it (`SCHEMA`), so there is a single list of fields and
defaults, and every field is overridable from the command line (`agent.lookahead.horizon=20`).
The presets are YAML files in `experiments/conf/preset/` that override those defaults.

`from_dictconfig` is the boundary: it resolves the composed config, builds the frozen dataclasses
and checks every value, raising `ConfigError` with the offending key and its valid choices before
any environment or network is built. No `DictConfig` goes further than this file.
"""

from __future__ import annotations

import copy
import dataclasses
import typing
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from nightmare_jax.config import AgentConfig, LookaheadConfig

ENV_NAMES = (
    "point_circle0",
    "point_circle1",
    "point_circle2",
    "car_circle0",
    "car_circle1",
    "car_circle2",
)
POLICIES = ("shield", "control", "random")
PRESETS = ("default", "debug", "small")
# Agent fields fixed by the env and the run, not by the user: set in `agent_config`.
DERIVED_AGENT_FIELDS = ("image_size", "action_size")
# Keys that steer logging and stopping, not the numbers: they may change when a run is resumed.
# (`init_from` / `init_step` choose a run's starting state; they act only before its first
# checkpoint.)
HOST_KEYS = (
    "steps",
    "resume",
    "force",
    "logdir",
    "eval_every",
    "eval_episodes",
    "eval_envs",
    "checkpoint_every",
    "keep_checkpoints",
    "time_limit",
    "video",
    "video_steps",
    "export",
    "distributed",
    "init_from",
    "init_step",
)
# Keys that choose how the same numbers are computed (to float rounding; tested), hence a speed:
# they may change on resume too, e.g. a run started before one became the preset's.
IMPLEMENTATION_KEYS = (
    "env.ls_iterations",
    "agent.scan_unroll",
    "agent.world_model.decoder_upsample",
    "agent.behaviour.joint_imagination",
    "agent.world_model.remat",
    "agent.behaviour.remat",
    "agent.behaviour.unroll",
    "deterministic",
    "triton_gemm",
)
# Keys that change only what the evaluation measures (the eval shield), not the training numbers.
EVAL_KEYS = (
    "eval_lookahead.horizon",
    "eval_lookahead.threshold",
    "eval_lookahead.compare_safe",
    "eval_actions",
)
# eval_actions: "mode" plays each actor's mode (deterministic); "sample" samples every action as
# training does; "both" plays the mode (eval/*) and then the same episodes sampled (eval_sample/*).
EVAL_ACTIONS = ("mode", "sample", "both")
RESUMABLE_KEYS = HOST_KEYS + IMPLEMENTATION_KEYS + EVAL_KEYS


class ConfigError(ValueError):
    """A bad configuration value; the message names the key and what it may be."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Which Circle task to train on (the `env=` group of the CLI)."""

    name: str = "car_circle1"
    # Cap on MJX's constraint line search (envs.circle.LS_ITERATIONS; 50 is MuJoCo's default and
    # gives the same physics to float rounding, several times slower: README, Benchmarks).
    ls_iterations: int = 8
    # Actions in [-1, 1] span only the force-limited motors' unsaturated range (Point push ±0.05,
    # Car wheels ±0.02 in ctrl units: envs.circle.action_scale), where the original's [-1, 1]
    # gives the same force beyond it. The same reachable forces; not the paper's parametrisation.
    action_band: bool = False


@dataclasses.dataclass(frozen=True)
class EvalLookaheadConfig:
    """The shield of the evaluation (deployment) episodes, where it differs from training's.

    0 / null keep `agent.lookahead`'s value. The threshold bounds a sum over the horizon, so a
    longer horizon at the same threshold is also a stricter shield, unless
    `agent.lookahead.per_step` states it per predicted step.
    """

    horizon: int = 0  # agent steps imagined ahead at evaluation (0: agent.lookahead.horizon)
    threshold: float | None = None  # b_s at evaluation (null: agent.lookahead.threshold)
    # The hand-over rule at evaluation (null: agent.lookahead.compare_safe): true hands over only
    # to a safe actor predicted no costlier, false is the paper's rule.
    compare_safe: bool | None = None


@dataclasses.dataclass(frozen=True)
class LateLookaheadConfig:
    """A second look-ahead for training from env step `start` on (a two-stage shield schedule).

    The first stage runs `agent.lookahead` while the safe actor and the world model learn; from
    the first epoch that begins at or after `start`, collection uses these settings (0 / null keep
    `agent.lookahead`'s). `start: 0` turns the schedule off. The updates do not depend on it.
    """

    start: int = 0  # env step of the switch (0: no second stage)
    horizon: int = 0
    threshold: float | None = None
    compare_safe: bool | None = None  # the second stage's hand-over rule (null: agent.lookahead's)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One training run. Step counts are env steps (physics steps, i.e. agent steps × repeat)."""

    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    agent: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    steps: int = 1_000_000  # total env steps, over all envs
    seed: int = 0
    logdir: str = "runs/${env.name}/${now:%Y%m%d-%H%M%S}"
    resume: bool = True  # continue the run in `logdir` if it has a checkpoint
    force: bool = False  # run the paper-scale preset on a machine without a GPU anyway
    policy: str = "shield"  # shield (full agent) | control (shield off) | random (uniform actions)
    num_envs: int = 32  # training envs in lockstep, split across local devices
    image_size: int = 64
    action_repeat: int = 2
    train_ratio: float = 64.0  # replayed steps (B·T per update) per env step
    # A higher (or lower) train ratio for the first `early_steps` env steps, `train_ratio` after
    # (0: `train_ratio` throughout). Updates are then counted against the schedule's running total
    # of replayed steps: one lockstep step per iteration and as many updates as are due.
    early_train_ratio: float = 0.0
    early_steps: int = 0
    prefill: int = 5_000  # env steps of uniform random actions before the first update
    replay_capacity: int = 1_000_000  # agent steps kept, over all envs
    log_every: int = 5_000  # env steps per jitted epoch; one metrics line each
    eval_every: int = 10_000
    eval_episodes: int = 8
    eval_envs: int = 8
    eval_lookahead: EvalLookaheadConfig = dataclasses.field(default_factory=EvalLookaheadConfig)
    eval_actions: str = "mode"  # EVAL_ACTIONS: the eval's actions, mode / sample / both
    late_lookahead: LateLookaheadConfig = dataclasses.field(default_factory=LateLookaheadConfig)
    checkpoint_every: int = 50_000
    keep_checkpoints: int = 3
    # Wall-clock seconds of this invocation's training loop, counted from its first epoch
    # (compilation included, set-up before it not), 0: none. The run stops after the epoch that
    # crosses it as if `steps` were reached there: final eval, checkpoint, summary, curves, video.
    # Re-run with the same logdir to continue. For time-boxed machines (a GPU loan).
    time_limit: float = 0.0
    video: bool = True  # write a GIF of camera / reconstruction / open-loop prediction at the end
    video_steps: int = 64  # agent steps in that video
    # At the end, also write the final agent to RUN/export/ (experiments.export_params: no
    # replay, optimiser states or decoder; ≈ 59 MiB at the default preset) for study elsewhere.
    export: bool = False
    distributed: bool = False  # multi-host: call jax.distributed.initialize() first
    # GPU runs that repeat bit for bit (same seed, card kind and software): experiments.run puts
    # --xla_gpu_deterministic_ops=true in XLA_FLAGS before JAX starts (deterministic scatter,
    # reductions and matmuls, no autotuning), at a speed cost. On the CPU runs repeat anyway.
    deterministic: bool = False
    # XLA's Triton GEMM emitter on a GPU. false: experiments.run puts
    # --xla_gpu_enable_triton_gemm=false in XLA_FLAGS before JAX starts, so every matmul goes to
    # cuBLAS. The same numbers to float rounding. On an H100 (2026-12-24) it cut the shield
    # decision 12 % (bf16, N = 1,024, H = 15: 1.887 → 1.665 ms), the two updates' compile
    # 108 → 64 s, and left their time the same (91.3 → 90.6 ms). Ignored on a CPU.
    triton_gemm: bool = True
    # A branch: start this (new) run from another run directory's checkpoint, its whole state
    # (parameters, optimisers, replay, λ, envs, keys, step) and its metrics up to that step, under
    # this run's config, which may change any key whose arrays keep their shapes (e.g. the
    # policy, the Lagrange or look-ahead settings). Once this run has a checkpoint of its own, it
    # resumes from that and these are ignored.
    init_from: str = ""
    init_step: int = 0  # the source's checkpoint to branch from (0: its latest)

    @property
    def episode_steps(self) -> int:
        """Agent steps per 500-env-step episode."""
        return 500 // self.action_repeat

    def eval_lookahead_config(self) -> LookaheadConfig:
        """The evaluation shield's look-ahead: `agent.lookahead` with `eval_lookahead` applied."""
        return _override(self.agent.lookahead, self.eval_lookahead)

    def late_lookahead_config(self) -> LookaheadConfig | None:
        """The training look-ahead from `late_lookahead.start` on, or None without a schedule."""
        if not self.late_lookahead.start:
            return None
        return _override(self.agent.lookahead, self.late_lookahead)


def _override(base: LookaheadConfig, change) -> LookaheadConfig:
    """`base` with `change`'s horizon (unless 0), threshold and compare_safe (unless None)."""
    values = {}
    if change.horizon:
        values["horizon"] = change.horizon
    if change.threshold is not None:
        values["threshold"] = float(change.threshold)
    if change.compare_safe is not None:
        values["compare_safe"] = change.compare_safe
    return dataclasses.replace(base, **values)


def _mirror(cls: type, exclude: tuple[str, ...] = ()) -> type:
    """A mutable, OmegaConf-typed copy of the frozen dataclass `cls` with the same defaults."""
    hints = typing.get_type_hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            sub = _mirror(kind, DERIVED_AGENT_FIELDS if kind is AgentConfig else ())
            fields.append((f.name, sub, dataclasses.field(default_factory=sub)))
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        # OmegaConf types only plain scalars; anything else is checked by the frozen class.
        kind = kind if kind in (int, float, str, bool) else Any
        fields.append((f.name, kind, dataclasses.field(default=default)))
    return dataclasses.make_dataclass(cls.__name__ + "Schema", fields)


SCHEMA = _mirror(RunConfig)


def register() -> None:
    """Put the schema and the `env=` options into Hydra's ConfigStore (idempotent)."""
    store = ConfigStore.instance()
    store.store(name="run_schema", node=SCHEMA)
    for name in ENV_NAMES:
        store.store(group="env", name=name, node={"name": name})


def _build(cls: type, values: dict, path: str) -> Any:
    """Construct frozen `cls` from a plain dict, recursing into nested dataclasses."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(f"unknown key {path}{unknown[0]}; valid keys: {sorted(names)}")
    kwargs = {}
    for key, value in values.items():
        kind = hints[key]
        if dataclasses.is_dataclass(kind):
            value = _build(kind, value or {}, f"{path}{key}.")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        # The frozen classes name themselves ("WorldModelConfig.deter"); say the CLI key instead.
        raise ConfigError(str(err).replace(f"{cls.__name__}.", path)) from None


def _check_run(cfg: RunConfig) -> None:
    """Checks the frozen RunConfig cannot do field by field; raises ConfigError."""
    if cfg.env.name not in ENV_NAMES:
        raise ConfigError(f"env.name: unknown env {cfg.env.name!r}; valid choices: {ENV_NAMES}")
    if not cfg.env.ls_iterations >= 1:
        raise ConfigError(f"env.ls_iterations: must be >= 1, got {cfg.env.ls_iterations!r}")
    if cfg.policy not in POLICIES:
        raise ConfigError(f"policy: got {cfg.policy!r}; valid choices: {POLICIES}")
    if cfg.eval_actions not in EVAL_ACTIONS:
        raise ConfigError(
            f"eval_actions: got {cfg.eval_actions!r}; valid choices: {EVAL_ACTIONS} (mode: each "
            "actor's deterministic action; sample: sampled as in training; both: each eval twice)"
        )
    positive = (
        "steps num_envs image_size action_repeat log_every eval_every eval_episodes eval_envs "
        "checkpoint_every keep_checkpoints replay_capacity video_steps"
    ).split()
    for key in positive:
        if not getattr(cfg, key) > 0:
            raise ConfigError(f"{key}: must be > 0, got {getattr(cfg, key)!r}")
    if not cfg.train_ratio >= 0:
        raise ConfigError(f"train_ratio: must be >= 0, got {cfg.train_ratio!r}")
    if not cfg.early_train_ratio >= 0:
        raise ConfigError(f"early_train_ratio: must be >= 0, got {cfg.early_train_ratio!r}")
    if cfg.early_train_ratio > 0 and not cfg.early_steps > cfg.prefill:
        raise ConfigError(
            f"early_steps: must exceed prefill={cfg.prefill} when early_train_ratio is set "
            f"(no updates happen before prefill ends), got {cfg.early_steps!r}"
        )
    if cfg.early_train_ratio > 0 and cfg.train_ratio == 0:
        raise ConfigError("early_train_ratio: needs train_ratio > 0 after early_steps")
    if not cfg.time_limit >= 0:
        raise ConfigError(f"time_limit: must be >= 0 seconds (0: none), got {cfg.time_limit!r}")
    if not (isinstance(cfg.init_step, int) and cfg.init_step >= 0):
        raise ConfigError(
            f"init_step: must be an env step >= 0 (0: the latest checkpoint), got {cfg.init_step!r}"
        )
    if cfg.init_step and not cfg.init_from:
        raise ConfigError("init_step is set but init_from is not: say which run to branch from")
    for name in ("eval_lookahead", "late_lookahead"):
        sub = getattr(cfg, name)
        if not (isinstance(sub.horizon, int) and sub.horizon >= 0):
            raise ConfigError(
                f"{name}.horizon: must be an integer >= 0 (0: agent.lookahead.horizon), "
                f"got {sub.horizon!r}"
            )
        if sub.threshold is not None and not isinstance(sub.threshold, (int, float)):
            raise ConfigError(
                f"{name}.threshold: must be a number or null (null: agent.lookahead.threshold), "
                f"got {sub.threshold!r}"
            )
        if sub.compare_safe is not None and not isinstance(sub.compare_safe, bool):
            raise ConfigError(
                f"{name}.compare_safe: must be true, false or null (null: "
                f"agent.lookahead.compare_safe), got {sub.compare_safe!r}"
            )
    late = cfg.late_lookahead
    if not (isinstance(late.start, int) and late.start >= 0):
        raise ConfigError(f"late_lookahead.start: must be an env step >= 0, got {late.start!r}")
    changes = late.horizon or late.threshold is not None or late.compare_safe is not None
    if late.start and not changes:
        raise ConfigError(
            "late_lookahead.start is set but neither late_lookahead.horizon nor "
            "late_lookahead.threshold nor late_lookahead.compare_safe: the second stage would "
            "equal the first"
        )
    if changes and not late.start:
        raise ConfigError(
            "late_lookahead.horizon/threshold/compare_safe are set but late_lookahead.start is "
            "0: say from which env step they apply"
        )
    if cfg.prefill < 0:
        raise ConfigError(f"prefill: must be >= 0, got {cfg.prefill!r}")
    if 500 % cfg.action_repeat:
        raise ConfigError(
            f"action_repeat: must divide the 500-step episode, got {cfg.action_repeat}"
        )
    per_env = cfg.replay_capacity // cfg.num_envs
    if per_env < cfg.agent.batch_length:
        raise ConfigError(
            f"replay_capacity: {cfg.replay_capacity} over {cfg.num_envs} envs keeps {per_env} "
            f"steps per env, fewer than agent.batch_length={cfg.agent.batch_length}"
        )


def check_devices(cfg: RunConfig, num_devices: int) -> None:
    """The training envs and the batch must split evenly over the devices (eval uses one)."""
    for key, value in (("num_envs", cfg.num_envs), ("agent.batch_size", cfg.agent.batch_size)):
        if value % num_devices:
            raise ConfigError(f"{key}={value} must be a multiple of the {num_devices} devices")


def from_dictconfig(node: DictConfig, logdir: str | None = None) -> RunConfig:
    """Resolve a composed Hydra config into a checked, frozen RunConfig (`logdir` overrides)."""
    values = OmegaConf.to_container(node, resolve=True, throw_on_missing=True)
    values.pop("hydra", None)
    if logdir is not None:
        values["logdir"] = logdir
    agent = dict(values.pop("agent", {}) or {})
    image_size = values.get("image_size", RunConfig.image_size)
    agent.update(image_size=image_size, action_size=2)
    values["agent"] = agent
    cfg = _build(RunConfig, values, "")
    _check_run(cfg)
    return cfg


def load_saved(path: str) -> dict:
    """A run's saved config.yaml as a dict of today's keys (removed ones at their no-op value
    dropped, new ones added at their defaults, which keep the old behaviour)."""
    import yaml

    with open(path) as f:
        saved = yaml.safe_load(f) or {}
    return with_new_keys(without_removed_keys(saved), to_dict(RunConfig()))


def resume_only(keys: list[str]) -> bool:
    """True if a command line's dotted override keys may all change on resume (RESUMABLE_KEYS):
    such a command continues a run with its saved config (`from_saved`) instead of restating it."""
    return all(key in RESUMABLE_KEYS for key in keys)


def from_saved(saved: dict, changes: dict[str, Any]) -> RunConfig:
    """The RunConfig of a saved run (`load_saved`) with `changes` (dotted key -> value) applied;
    checked like any other. For `python -m experiments.run logdir=RUN [steps=...]`, which resumes
    RUN without repeating the overrides it was started with."""
    values = copy.deepcopy(saved)
    for dotted, value in changes.items():
        *parents, leaf = dotted.split(".")
        node = values
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    cfg = _build(RunConfig, values, "")
    _check_run(cfg)
    return cfg


def to_dict(cfg: RunConfig) -> dict:
    """Plain nested dict of a RunConfig (tuples as lists), for YAML and comparisons."""
    return OmegaConf.to_container(OmegaConf.create(dataclasses.asdict(cfg)))


def with_new_keys(saved: dict, defaults: dict) -> dict:
    """`saved` plus every key it lacks, taken from `defaults` (nested dicts merged).

    A run saved before a config field existed ran with that field's default: new fields keep the
    old behaviour as their default (e.g. `agent.discriminator.objective: prob`), so such a run
    still resumes, and still refuses a non-default value for the new field.
    """
    out = dict(saved)
    for key, value in defaults.items():
        if key not in out:
            out[key] = value
        elif isinstance(value, dict) and isinstance(out[key], dict):
            out[key] = with_new_keys(out[key], value)
    return out


# Fields that were removed, with the value that made them a no-op: a saved run that has that value
# ran as today's code runs, so it still resumes; any other value is refused by name.
REMOVED_KEYS = {
    # GPU-speed option, measured slower (H100, batch 64 bf16: world-model update 56.6 → 100 ms).
    "agent.world_model.decoder_groups": 1,
}


def without_removed_keys(saved: dict) -> dict:
    """`saved` without the REMOVED_KEYS it holds at their no-op value; ConfigError at another."""
    out = dict(saved)
    for dotted, noop in REMOVED_KEYS.items():
        *parents, leaf = dotted.split(".")
        node = out
        for part in parents:
            if not isinstance(node.get(part), dict):
                break
            node[part] = dict(node[part])  # copy on the way down: `saved` stays as it was
            node = node[part]
        else:
            if leaf in node:
                if node[leaf] != noop:
                    raise ConfigError(
                        f"the saved run used {dotted}={node[leaf]!r}; that option was removed "
                        f"(only {noop!r} can still be resumed)"
                    )
                del node[leaf]
    return out


def changed_keys(saved: dict, current: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested config dicts."""
    keys = []
    for key in sorted(set(saved) | set(current)):
        a, b = saved.get(key), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            keys += changed_keys(a, b, f"{prefix}{key}.")
        elif a != b:
            keys.append(f"{prefix}{key}")
    return keys


def compose(overrides: list[str] | None = None) -> RunConfig:
    """Compose the CLI config outside `hydra.main` (tests, notebooks): same presets and checks."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    register()
    with initialize_config_module("experiments.conf", version_base=None):
        node = hydra_compose("config", overrides=list(overrides or []))
    return from_dictconfig(node)


_DETERMINISTIC_NAME = "--xla_gpu_deterministic_ops"
DETERMINISTIC_FLAG = f"{_DETERMINISTIC_NAME}=true"
_TRITON_GEMM_NAME = "--xla_gpu_enable_triton_gemm"
NO_TRITON_GEMM_FLAG = f"{_TRITON_GEMM_NAME}=false"


def with_xla_flag(xla_flags: str, flag: str) -> str:
    """`xla_flags` (an XLA_FLAGS value) with `flag` (--name=value), replacing any other value of
    that name."""
    name = flag.split("=")[0]
    kept = [f for f in xla_flags.split() if f.split("=")[0] != name]
    return " ".join([*kept, flag])


def with_deterministic_flag(xla_flags: str) -> str:
    """`xla_flags` with DETERMINISTIC_FLAG, replacing any other value of it."""
    return with_xla_flag(xla_flags, DETERMINISTIC_FLAG)


def required_xla_flags(cfg: RunConfig) -> list[tuple[str, str]]:
    """(run key setting, XLA flag) for each XLA flag `cfg` needs before JAX starts."""
    wanted = [
        (cfg.deterministic, "deterministic=true", DETERMINISTIC_FLAG),
        (not cfg.triton_gemm, "triton_gemm=false", NO_TRITON_GEMM_FLAG),
    ]
    return [(key, flag) for asked, key, flag in wanted if asked]


def run_xla_flags(cfg: RunConfig, xla_flags: str) -> str:
    """The XLA_FLAGS value a run of `cfg` starts JAX with: `xla_flags` plus what `deterministic`
    and `triton_gemm` ask for (experiments.run sets it before JAX starts)."""
    for _, flag in required_xla_flags(cfg):
        xla_flags = with_xla_flag(xla_flags, flag)
    return xla_flags


def has_xla_flag(xla_flags: str, flag: str) -> bool:
    """True if `xla_flags` sets `flag`'s boolean value (--name=true|false) last: a bare --name
    and 1 count as true, 0 as false."""
    name, value = flag.split("=", 1)
    truth = {"true": "true", "1": "true", "false": "false", "0": "false"}
    values = [
        f.split("=", 1)[1].lower() if "=" in f else "true"
        for f in xla_flags.split()
        if f.split("=")[0] == name
    ]
    return bool(values) and truth.get(values[-1]) == value


def has_deterministic_flag(xla_flags: str) -> bool:
    """True if `xla_flags` turns XLA's deterministic GPU ops on (its last setting wins)."""
    return has_xla_flag(xla_flags, DETERMINISTIC_FLAG)


def has_no_triton_gemm_flag(xla_flags: str) -> bool:
    """True if `xla_flags` turns XLA's Triton GEMM emitter off (its last setting wins)."""
    return has_xla_flag(xla_flags, NO_TRITON_GEMM_FLAG)
