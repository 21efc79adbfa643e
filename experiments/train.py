"""The host side of a training run: set up, resume, call the epoch function, log, evaluate, save.

`train(cfg)` is everything `python -m experiments.run` does after parsing. The order of checks is
deliberate: the config and the run directory are validated before anything is built or compiled,
and every epoch's metrics are checked for NaN before the state they came from may be checkpointed,
so a diverged run stops with its last good checkpoint intact.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shutil
import signal
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import yaml

import envs
from experiments import checkpoint as checkpoint_lib
from experiments import config as config_lib
from experiments import evaluate as evaluate_lib
from experiments import foresight as foresight_lib
from experiments import loop as loop_lib
from experiments.logger import CONFIG_FILE, METRICS_FILE, SUMMARY_FILE, Logger, read_metrics
from nightmare_jax import Agent, parallel
from nightmare_jax.config import LookaheadConfig


class RunExistsError(RuntimeError):
    """The run directory holds a run and `resume=false` forbids continuing it."""


class DivergedError(RuntimeError):
    """A metric became NaN or infinite; the run stopped without saving that state."""


# Written into a branched run's directory: where its starting state came from.
INIT_FILE = "init_from.json"


@dataclasses.dataclass(frozen=True)
class InitPlan:
    """A branch (`init_from`): the source run, its checkpoint's env step, the keys that differ."""

    source: str
    step: int
    changed: dict  # dotted key -> [source's value, this run's value], host keys left out


def _has_checkpoint(logdir: str) -> bool:
    ckpt_dir = os.path.join(logdir, "checkpoints")
    return os.path.isdir(ckpt_dir) and any(name.isdigit() for name in os.listdir(ckpt_dir))


def _saved_config(logdir: str) -> dict:
    """A run directory's config.yaml, brought to today's keys (removed ones dropped, new added)."""
    return config_lib.load_saved(os.path.join(logdir, CONFIG_FILE))


def plan_init(cfg: config_lib.RunConfig) -> InitPlan | None:
    """The branch `cfg.init_from` asks for, checked before anything is built; None without one,
    or when `cfg.logdir` already has a checkpoint of its own (the run then resumes from that)."""
    if not cfg.init_from or _has_checkpoint(cfg.logdir):
        return None
    source = os.path.abspath(cfg.init_from)
    if source == os.path.abspath(cfg.logdir):
        raise config_lib.ConfigError(
            f"init_from: {source} is this run's own logdir; to continue a run, leave init_from "
            "unset (a run resumes from its own checkpoint)"
        )
    if not os.path.isdir(source):
        raise config_lib.ConfigError(f"init_from: no run directory at {source}")
    if not os.path.exists(os.path.join(source, CONFIG_FILE)):
        raise config_lib.ConfigError(
            f"init_from: {source} has no {CONFIG_FILE}: not a run directory"
        )
    if not _has_checkpoint(source):
        raise config_lib.ConfigError(
            f"init_from: {source} has no checkpoint ({source}/checkpoints is missing or empty)"
        )
    source_ckpt = checkpoint_lib.Checkpointer(os.path.join(source, "checkpoints"), None)
    try:
        steps = source_ckpt.all_steps()
    finally:
        source_ckpt.close()
    step = cfg.init_step or steps[-1]
    if step not in steps:
        raise config_lib.ConfigError(
            f"init_step: {source} has no checkpoint at env step {step}; it has {steps}"
        )
    if step >= cfg.steps:
        raise config_lib.ConfigError(
            f"steps: the branch starts at env step {step} (init_from's checkpoint) and steps="
            f"{cfg.steps} ends it there; steps counts from the source's start, so raise it"
        )
    saved, current = _saved_config(source), config_lib.to_dict(cfg)
    changed = {
        k: [_get(saved, k), _get(current, k)]
        for k in config_lib.changed_keys(saved, current)
        if k not in config_lib.HOST_KEYS
    }
    return InitPlan(source=source, step=step, changed=changed)


def _branch_records(plan: InitPlan) -> list[dict]:
    """The source's metrics up to the branch step: the branch's history."""
    return [r for r in read_metrics(plan.source) if r["step"] <= plan.step]


def prepare_run_dir(cfg: config_lib.RunConfig) -> bool:
    """Create or validate `cfg.logdir`, write config.yaml; True if there is a run to resume."""
    logdir = cfg.logdir
    markers = [CONFIG_FILE, METRICS_FILE, "checkpoints"]
    existing = [m for m in markers if os.path.exists(os.path.join(logdir, m))]
    current = config_lib.to_dict(cfg)
    if existing and not cfg.resume:
        raise RunExistsError(
            f"{logdir} already holds a run ({', '.join(existing)}); resume=false refuses to "
            "overwrite it. Pass resume=true to continue it, or a new logdir=... to start afresh."
        )
    if existing and os.path.exists(os.path.join(logdir, CONFIG_FILE)):
        saved = _saved_config(logdir)
        changed = [
            k for k in config_lib.changed_keys(saved, current) if k not in config_lib.RESUMABLE_KEYS
        ]
        if changed:
            details = "; ".join(f"{k}: {_get(saved, k)!r} -> {_get(current, k)!r}" for k in changed)
            raise config_lib.ConfigError(
                f"cannot resume {logdir}: the saved run used different values ({details}). "
                "Only these keys may change on resume: " + ", ".join(config_lib.RESUMABLE_KEYS)
            )
    os.makedirs(logdir, exist_ok=True)
    with open(os.path.join(logdir, CONFIG_FILE), "w") as f:
        yaml.safe_dump(current, f, sort_keys=False)
    return _has_checkpoint(logdir)


def _get(tree: dict, dotted: str):
    for part in dotted.split("."):
        tree = tree.get(part) if isinstance(tree, dict) else None
    return tree


def _first_bad(metrics: dict) -> str | None:
    for key, value in metrics.items():
        if not math.isfinite(float(value)):
            return key
    return None


# Keys that steer the host loop only; runs differing in nothing else share one built Run. The
# host keys, less `eval_envs`, which sizes the eval env that a Run builds; and `eval_actions`,
# which picks one of the Run's eval programs (`Run.eval_fn_for`).
HOST_ONLY_KEYS = (
    *(k for k in config_lib.HOST_KEYS if k != "eval_envs"),
    "eval_actions",
)


class EvalWarmup:
    """A background thread that compiles (by running once) the eval programs; `wait()` joins it
    and re-raises what it raised, so a failing eval fails where the eval would have run."""

    def __init__(self, play):
        self._error = None
        self._thread = None
        if play is not None:
            self._thread = threading.Thread(target=self._run, args=(play,), daemon=True)
            self._thread.start()

    def _run(self, play) -> None:
        try:
            play()
        except BaseException as err:  # handed to the main thread by wait()
            self._error = err

    def join(self) -> None:
        """Wait for the thread to end; keep what it raised for `wait`."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def wait(self) -> None:
        """`join`, then re-raise what the thread raised."""
        self.join()
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def failed(self) -> bool:
        """True once the thread has ended with an error (which `wait` re-raises); a running
        thread has not failed yet. Asked after every epoch, so a compile that fails early stops
        the run then, not at the first eval or the look-ahead switch, many epochs later."""
        return self._thread is not None and not self._thread.is_alive() and self._error is not None


def _any_process(flag: bool) -> bool:
    """Whether `flag` holds on any process, the same answer on every one. A multi-process run's
    processes must stop at the same epoch (a time limit, a failed compile), or the ones that go
    on wait in the next epoch's collective until JAX's coordination service ends them. Every
    process must ask the same questions in the same order; one process asks nobody."""
    if jax.process_count() == 1:
        return flag
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.asarray(flag))))


STOP_FILE = "STOP"  # RUN/STOP: `touch` it to stop a run after its current epoch


class StopRequest:
    """A graceful stop asked for from outside a running `train`: the first SIGTERM or SIGINT
    (Ctrl-C), or a file RUN/STOP. The loop asks after each epoch, and a stop then ends the run
    as its time limit would: final eval, checkpoint, summary, curves, GIF and export. A second
    signal interrupts at once (KeyboardInterrupt: the work since the last checkpoint is lost).
    The handlers are installed only in the main thread (signals reach no other), and the old
    ones are put back on exit. A signal is seen when the current jitted epoch returns."""

    def __init__(self, logdir: str):
        self.path = os.path.join(logdir, STOP_FILE)
        self.signal: str | None = None
        self._previous: dict = {}

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous = {}

    def _handle(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.signal is not None:
            self.__exit__()
            raise KeyboardInterrupt(f"a second {name}: stopping at once")
        self.signal = name
        print(
            f"train: {name}: stopping after this epoch, with a checkpoint (send it again to stop "
            "at once, losing the work since the last checkpoint)",
            file=sys.stderr,
            flush=True,
        )

    def reason(self) -> str | None:
        """What asked for the stop (the signal's name, or the stop file), or None."""
        if self.signal is not None:
            return self.signal
        return self.path if os.path.exists(self.path) else None


def _kept(checkpointer) -> str:
    """What a stopping run's checkpoints directory keeps, for its message."""
    last = checkpointer.latest_step()
    if last is None:
        return "no checkpoint (none was written yet)"
    return f"the last good checkpoint (env step {last})"


def make_env(cfg: config_lib.RunConfig, num_envs: int) -> envs.CircleEnv:
    """The run's env (task, pixels, action repeat, `env.*` options) with `num_envs` envs."""
    return envs.make(
        cfg.env.name,
        num_envs=num_envs,
        image_size=cfg.image_size,
        action_repeat=cfg.action_repeat,
        ls_iterations=cfg.env.ls_iterations,
        action_band=cfg.env.action_band,
    )


class Run:
    """The built pieces of one run: envs, agents, the compiled epoch and eval functions."""

    def __init__(self, cfg: config_lib.RunConfig):
        self.cfg = cfg
        num_devices = jax.device_count()
        self.local_devices = jax.local_device_count()
        config_lib.check_devices(cfg, num_devices)
        self.spec = loop_lib.make_spec(cfg, num_devices)
        per_device = self.spec.envs_per_device
        self.env = make_env(cfg, per_device)
        self.eval_env = make_env(cfg, cfg.eval_envs)
        agent_cfg = dataclasses.replace(cfg.agent, action_size=self.env.action_size)
        self.agent = Agent(agent_cfg, axis_name=loop_lib.AXIS)
        # The eval (deployment) shield may look further ahead than training's: eval_lookahead.
        eval_cfg = dataclasses.replace(agent_cfg, lookahead=cfg.eval_lookahead_config())
        self.eval_agent = Agent(eval_cfg)  # single device: no collectives
        self.capacity_per_env = cfg.replay_capacity // cfg.num_envs
        self.epoch = self._make_epoch(self.agent)
        # The second stage of a look-ahead schedule (late_lookahead): the same updates, another
        # shield in collection; compiled when first called.
        late = cfg.late_lookahead_config()
        self.late_epoch = None
        if late is not None:
            late_cfg = dataclasses.replace(agent_cfg, lookahead=late)
            self.late_epoch = self._make_epoch(Agent(late_cfg, axis_name=loop_lib.AXIS))
        # The eval: `(agent_state, key)`. For an agent policy it is the selectable program at
        # the run's mode and eval bound, the one compare_modes runs for every mode, latch and
        # threshold: in one process it compiles once for all.
        self._selectable = {}
        self._warmed = set()  # eval_fn_for's `explore` values that warm_evals has run
        if cfg.policy == "random":
            self.eval_fn = evaluate_lib.make_eval(
                self.eval_env, self.eval_agent, "random", cfg.episode_steps
            )
        else:
            self._eval_selection = evaluate_lib.Selection.of(cfg.policy, eval_cfg.lookahead.bound)
            self.eval_fn = self.selected_eval(self._eval_selection)

    def eval_fn_for(self, explore: bool):
        """`(agent_state, key)`: the run's eval with each actor's mode, or (`explore`) with every
        action sampled as in training: another program, compiled at its first call, on the same
        episodes. A random-action run has one eval."""
        if self.cfg.policy == "random" or not explore:
            return self.eval_fn
        return self.selected_eval(self._eval_selection, explore=True)

    def selected_eval(
        self, selection, lookahead: LookaheadConfig | None = None, explore: bool = False
    ):
        """`(agent_state, key)`: `selectable_eval(lookahead, explore)` playing `selection`. Every
        caller goes through here, so the program is always called alike and its one compile is
        shared."""
        program = self.selectable_eval(lookahead, explore)

        def eval_fn(agent_state, key):
            return program(agent_state, key, selection)

        return eval_fn

    def selectable_eval(self, lookahead: LookaheadConfig | None = None, explore: bool = False):
        """`evaluate.make_selectable_eval` on the eval env: `(agent_state, key, Selection)`, for
        the eval agent with `lookahead`'s horizon, samples, aggregate and compare_safe (default:
        the eval shield's), with each actor's mode or (`explore`) sampled actions. One program per
        such graph, compiled at its first call and kept: the diagnostics' modes, latches and
        hand-over bounds all run it."""
        look = lookahead or self.eval_agent.config.lookahead
        base = self.eval_agent.config
        graph = dataclasses.replace(
            base.lookahead,
            horizon=look.horizon,
            samples=look.samples,
            aggregate=look.aggregate,
            compare_safe=look.compare_safe,
        )
        if (graph, explore) not in self._selectable:
            agent = Agent(dataclasses.replace(base, lookahead=graph))
            self._selectable[graph, explore] = evaluate_lib.make_selectable_eval(
                self.eval_env, agent, self.cfg.episode_steps, explore
            )
        return self._selectable[graph, explore]

    def eval_actions(self, cfg: config_lib.RunConfig) -> list[bool]:
        """`explore` of each eval program `train` calls at every eval (`eval_fn_for`), in order:
        the first gives `eval/*`, a second (`both`) the sampled `eval_sample/*`."""
        if cfg.policy == "random" or cfg.eval_actions == "mode":
            return [False]
        return [True] if cfg.eval_actions == "sample" else [False, True]

    def warm_evals(self, cfg: config_lib.RunConfig, state: loop_lib.LoopState) -> EvalWarmup:
        """Compile the run's eval programs in a thread beside the first epoch's compilation (on a
        GPU host the first eval's ≈ 40 s per program otherwise comes after the first epoch's
        ≈ 135 s). Each program plays one eval round on a copy of `state`'s device-0 agent,
        taken here, before the epoch may donate `state`; its result is dropped. A program this
        Run already ran (a second `train` of the same config in one process) is skipped."""
        todo = [explore for explore in self.eval_actions(cfg) if explore not in self._warmed]
        self._warmed.update(todo)
        if not todo:
            return EvalWarmup(None)
        agent_state = jax.tree.map(lambda x: jnp.copy(x[0]), state.agent_state)
        key = eval_key(cfg.seed, 0, 0)
        fns = [self.eval_fn_for(explore) for explore in todo]

        def play():
            for fn in fns:
                jax.block_until_ready(fn(agent_state, key))

        return EvalWarmup(play)

    def warm_late_epoch(self, state: loop_lib.LoopState) -> EvalWarmup:
        """Compile the late look-ahead stage's epoch in a thread while the first stage trains
        (otherwise its compilation, as long as the first epoch's, stalls the run at
        `late_lookahead.start`). `state`: an epoch's output, whose shapes and shardings every
        later state shares; only those are read, before the next epoch donates it."""
        precompile = getattr(self.late_epoch, "precompile", None)
        if precompile is None:  # no late stage (or a stand-in without one)
            return EvalWarmup(None)
        return EvalWarmup(functools.partial(precompile, parallel.abstract(state)))

    def _make_epoch(self, agent: Agent):
        return parallel.pmap(
            loop_lib.make_epoch(self.env, agent, self.spec),
            axis_name=loop_lib.AXIS,
            donate_argnums=0,
        )

    def epoch_at(self, step: int):
        """(epoch function, its look-ahead config) for an epoch that begins at env step `step`."""
        late = self.cfg.late_lookahead
        if self.late_epoch is not None and step >= late.start:
            return self.late_epoch, self.cfg.late_lookahead_config()
        return self.epoch, self.cfg.agent.lookahead

    def init_state(self, seed: int) -> loop_lib.LoopState:
        """The initial LoopState with a leading axis over this process's devices."""
        seed_key = jax.random.PRNGKey(seed)
        agent_key, loop_key = jax.random.split(seed_key)
        # Every device gets the same agent and its own envs; in a multi-host run, this
        # process's devices take their slice of the global key list.
        keys = jax.random.split(loop_key, jax.device_count())
        first = jax.process_index() * self.local_devices
        keys = keys[first : first + self.local_devices]
        agent_keys = np.broadcast_to(np.asarray(agent_key), (self.local_devices, 2))
        return self._init_program(agent_keys, keys)

    @functools.cached_property
    def _init_program(self):
        """The pmapped initial state, built once per Run: a fresh closure per call would trace
        and lower again (≈ 1.5 s per `train` call and resume on the CPU, cache or not)."""

        def init(agent_key, key):
            return loop_lib.init_state(
                self.env,
                self.agent,
                self.spec,
                self.capacity_per_env,
                self.cfg.agent.lagrange.window,
                agent_key,
                key,
            )

        # Same axis name as the epoch's pmap: the mesh axis name is part of the arrays'
        # sharding, and a mismatch makes the epoch function compile a second time.
        return parallel.pmap(init, axis_name=loop_lib.AXIS)

    def evaluate(
        self,
        cfg: config_lib.RunConfig,
        state: loop_lib.LoopState,
        step: int,
        eval_fn=None,
        lookahead=None,
    ):
        """(eval metrics, first round's EvalStep on host) at env step `step`, device 0's agent.

        The keys depend only on the seed and the step, so evaluating never changes training.
        `eval_fn` (default: the run's own) lets a diagnostic evaluate in another mode, and
        `lookahead` (default: the eval shield's) is the look-ahead its shield metrics score.
        """
        eval_fn = eval_fn or self.eval_fn
        agent_state = jax.tree.map(lambda x: x[0], state.agent_state)
        rounds = -(-cfg.eval_episodes // cfg.eval_envs)
        outputs = [
            jax.device_get(eval_fn(agent_state, eval_key(cfg.seed, step, i))) for i in range(rounds)
        ]
        look = lookahead or self.eval_agent.config.lookahead
        metrics = evaluate_lib.summarise(
            outputs,
            horizon=look.horizon,
            threshold=look.bound,
            shield=cfg.policy == "shield",
        )
        return metrics, outputs[0][0]


def sample_metrics(metrics: dict) -> dict:
    """An eval's metrics renamed eval/* -> eval_sample/*: the sampled-action eval that
    `eval_actions=both` logs beside the mode's."""
    return {"eval_sample/" + k.removeprefix("eval/"): v for k, v in metrics.items()}


def eval_key(seed: int, step: int, round_index: int) -> jax.Array:
    """The key of eval round `round_index` at env step `step`: depends on nothing else."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed + 1_000_003), step)
    return jax.random.fold_in(base, round_index)


@functools.lru_cache(maxsize=2)
def _build(cfg: config_lib.RunConfig) -> Run:
    return Run(cfg)


def build_run(cfg: config_lib.RunConfig) -> Run:
    """The Run for `cfg`, reused across `train` calls in one process when only host keys differ.

    Tracing the env step and the agent update takes most of a short run's time on a CPU, so a
    resumed run (or a test) in the same process skips it.
    """
    blank = {k: getattr(config_lib.RunConfig, k, None) for k in HOST_ONLY_KEYS}
    return _build(dataclasses.replace(cfg, **blank))


def _restore_branch(plan: InitPlan, template):
    """(state, meta) from the source's checkpoint at `plan.step`, into this run's `template`."""
    source = checkpoint_lib.Checkpointer(os.path.join(plan.source, "checkpoints"), None)
    try:
        return source.restore(plan.step, template, optional=loop_lib.FRESH_FIELDS)
    except checkpoint_lib.CheckpointUnreadable as err:
        raise config_lib.ConfigError(f"init_from: {err}; choose another init_step") from None
    except checkpoint_lib.StateMismatch as err:
        differ = ", ".join(plan.changed) or "none"
        raise config_lib.ConfigError(
            f"init_from: the state saved in {plan.source} at env step {plan.step} does not fit "
            f"this run's ({err}). Keys that differ from that run's config: {differ}. Keys that "
            "size the state (num_envs, image_size, replay_capacity, the model's sizes, "
            "agent.batch_length, agent.lagrange.window, ...) must match it."
        ) from None
    finally:
        source.close()


def _start_branch_dir(logdir: str, plan: InitPlan) -> None:
    """Clear what an earlier, interrupted start of this branch logged, and say where it began
    (`source` absolute; `source_relative` from the branch's directory, which still finds the
    source after both runs are moved or copied together, e.g. off a GPU machine)."""
    shutil.rmtree(os.path.join(logdir, "tensorboard"), ignore_errors=True)
    record = dataclasses.asdict(plan)
    record["source_relative"] = os.path.relpath(plan.source, os.path.abspath(logdir))
    with open(os.path.join(logdir, INIT_FILE), "w") as f:
        json.dump(record, f, indent=2)


def _crossed(before: int, after: int, every: int) -> bool:
    return after // every > before // every


def check_xla_flags(cfg: config_lib.RunConfig, backend: str | None = None) -> None:
    """ConfigError if `deterministic=true` or `triton_gemm=false` asks for what this process
    cannot give: on a GPU, their XLA flags must be in XLA_FLAGS before JAX started
    (experiments.run puts them there; a caller of `train` in its own process must). On a CPU
    runs repeat without them, and there is no Triton GEMM."""
    if (backend or jax.default_backend()) == "cpu":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    for key, flag in config_lib.required_xla_flags(cfg):
        if not config_lib.has_xla_flag(flags, flag):
            raise config_lib.ConfigError(
                f"{key}: XLA_FLAGS lacks {flag}, which must be set before JAX starts "
                "(python -m experiments.run sets it; in your own process, set the environment "
                "variable before importing jax)"
            )


def train(cfg: config_lib.RunConfig) -> dict:
    """Train (or resume) the run `cfg` describes; returns the summary also saved as summary.json."""
    if cfg.distributed:  # (python -m experiments.run has started it already)
        parallel.start_distributed()
    check_xla_flags(cfg)
    cfg = dataclasses.replace(cfg, logdir=os.path.abspath(cfg.logdir))
    chief = jax.process_index() == 0
    plan = plan_init(cfg)  # before the run dir is touched: a bad init_from leaves nothing behind
    fresh = not os.path.exists(cfg.logdir)
    resuming = prepare_run_dir(cfg) if chief else True
    run = build_run(cfg)
    spec = run.spec
    checkpointer = checkpoint_lib.Checkpointer(
        os.path.join(cfg.logdir, "checkpoints"), cfg.keep_checkpoints
    )
    state = run.init_state(cfg.seed)
    meta = {"step": 0, "wall_seconds": 0.0, "elapsed_seconds": 0.0}
    history = None
    latest = checkpointer.latest_step() if resuming else None
    if latest is not None:
        try:
            state, meta = checkpointer.restore(latest, state, optional=loop_lib.FRESH_FIELDS)
        except checkpoint_lib.StateMismatch as err:
            checkpointer.close()
            raise config_lib.ConfigError(
                f"cannot resume {cfg.logdir}: its checkpoint at env step {latest} does not fit "
                f"the state this code builds ({err}); was it written by another version? It is "
                "left as it was."
            ) from None
        except checkpoint_lib.CheckpointUnreadable as err:
            earlier = [s for s in checkpointer.all_steps() if s < latest]
            checkpointer.close()
            hint = (
                f"to resume from the one before (env step {earlier[-1]}), move "
                f"{os.path.join(cfg.logdir, 'checkpoints', str(latest))} out of the run directory"
                if earlier
                else "there is no earlier checkpoint to resume from"
            )
            raise checkpoint_lib.CheckpointUnreadable(
                f"cannot resume {cfg.logdir}: {err}. Nothing was changed; {hint}."
            ) from None
    elif plan is not None:
        try:
            state, meta = _restore_branch(plan, state)
        except config_lib.ConfigError:
            checkpointer.close()
            if fresh and chief:  # the state does not fit: leave no half-made run behind
                shutil.rmtree(cfg.logdir, ignore_errors=True)
            raise
        history = _branch_records(plan)
        if chief:
            _start_branch_dir(cfg.logdir, plan)
    step = int(meta["step"])
    fresh_fields = meta.pop("fresh_fields", [])
    logger = Logger(cfg.logdir, cfg.steps, start_step=step, enabled=chief, history=history)
    if plan is not None:
        changes = "; ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in plan.changed.items())
        logger.message(
            f"branching from {plan.source} at env step {step} (its checkpoint), "
            + (f"changed: {changes}" if changes else "no algorithm key changed")
        )
    elif step:
        logger.message(f"resuming {cfg.logdir} at env step {step}")
        if cfg.init_from:
            logger.message(f"init_from={cfg.init_from} ignored: this run has its own checkpoint")
    if fresh_fields:
        logger.message(
            f"the checkpoint at env step {step} predates LoopState.{', '.join(fresh_fields)}: "
            "started fresh (it only scores the shield; the agent and replay are restored)"
        )
    logger.message(
        f"{cfg.env.name}: {cfg.num_envs} envs on {jax.device_count()} device(s) "
        f"({jax.devices()[0].device_kind}), {spec.env_steps_per_epoch} env steps per epoch, "
        f"{spec.describe()}"
    )
    if cfg.policy == "shield":
        eval_look = cfg.eval_lookahead_config()
        differs = "" if eval_look == cfg.agent.lookahead else f" (eval: {eval_look.describe()})"
        logger.message(f"shield: looks ahead {cfg.agent.lookahead.describe()}{differs}")
    wall = float(meta["wall_seconds"])
    # Wall clock of the training loop, evals and checkpoints included (`wall` counts epochs
    # only); over all invocations of a resumed run (checkpoints saved before it: epochs only).
    elapsed_before = float(meta.get("elapsed_seconds", wall))
    last_eval = recording = last_epoch = None
    started = time.perf_counter()

    def elapsed() -> float:
        return elapsed_before + time.perf_counter() - started

    # The eval programs compile in a thread while the first epoch compiles (and runs); a late
    # look-ahead stage's epoch compiles in another once the first epoch's state exists.
    warmup = run.warm_evals(cfg, state) if step < cfg.steps else EvalWarmup(None)
    late_warmup = None  # the late stage's compilation, started after the first epoch
    stopper = StopRequest(cfg.logdir)
    try:
        stopper.__enter__()
        while step < cfg.steps:
            epoch, look = run.epoch_at(step)
            switched = epoch is run.late_epoch and epoch is not last_epoch
            if switched:
                logger.message(
                    f"env step {step}: the training shield now looks ahead {look.describe()} "
                    "(late_lookahead)"
                )
            last_epoch = epoch
            start = time.perf_counter()
            if switched and late_warmup is not None:  # what is left of its compilation counts
                late_warmup.wait()  # as this epoch's time
            state, metrics = epoch(state)
            metrics = {k: np.asarray(v)[0].item() for k, v in jax.device_get(metrics).items()}
            seconds = time.perf_counter() - start
            wall += seconds
            before, step = step, int(metrics.pop("step"))
            if (
                late_warmup is None
                and run.late_epoch is not None
                and epoch is not run.late_epoch
                and cfg.steps > cfg.late_lookahead.start  # this invocation can reach the switch
            ):
                late_warmup = run.warm_late_epoch(state)
            if metrics.get("episode/count", 0) == 0:
                metrics = {k: v for k, v in metrics.items() if not k.startswith("episode/")}
            metrics = foresight_lib.drop_empty(metrics)
            metrics["perf/env_steps_per_s"] = spec.env_steps_per_epoch / seconds
            metrics["perf/updates_per_s"] = metrics.get("train/updated", 0.0) / seconds
            metrics["perf/epoch_seconds"] = seconds
            if run.late_epoch is not None:  # which stage of the look-ahead schedule collected
                metrics["shield/horizon"] = float(look.horizon)
                metrics["shield/threshold"] = float(look.bound)  # what C_sum is compared with
                metrics["shield/compare_safe"] = float(look.compare_safe)  # the hand-over rule
            logger.write({"step": step, **metrics})
            bad = _first_bad(metrics)
            if bad is not None:
                raise DivergedError(
                    f"metric {bad!r} is {metrics[bad]} at env step {step}: stopping. "
                    f"{cfg.logdir}/checkpoints keeps {_kept(checkpointer)}; this state was not "
                    "saved."
                )
            timed_out = _any_process(
                bool(cfg.time_limit) and time.perf_counter() - started >= cfg.time_limit
            )
            reason = stopper.reason()
            stopped = _any_process(reason is not None)
            last = step >= cfg.steps or timed_out or stopped
            if _crossed(before, step, cfg.eval_every) or last:
                eval_start = time.perf_counter()
                warmup.wait()
                first, *more = run.eval_actions(cfg)  # more: eval_actions=both's sampled run
                last_eval, recording = run.evaluate(cfg, state, step, run.eval_fn_for(first))
                for explore in more:
                    sampled, _ = run.evaluate(cfg, state, step, run.eval_fn_for(explore))
                    last_eval.update(sample_metrics(sampled))
                last_eval["perf/eval_seconds"] = time.perf_counter() - eval_start
                logger.write({"step": step, **last_eval})
            if _crossed(before, step, cfg.checkpoint_every) or last:
                meta = {"step": step, "wall_seconds": wall, "elapsed_seconds": elapsed()}
                checkpointer.save(step, state, meta)
            # A failed eval (or late-stage) compilation stops the run here, after this epoch's
            # checkpoint (if due), not at the first eval or the switch, many epochs later.
            # In a multi-process run, all stop when one process's compile failed.
            for what, pending in (
                ("eval programs'", warmup),
                ("late look-ahead stage's", late_warmup),
            ):
                failed = pending is not None and pending.failed()
                if _any_process(failed):
                    where = "" if failed else " on another process"
                    logger.message(
                        f"env step {step}: the {what} compilation (in a background thread) "
                        f"failed{where}; stopping. {cfg.logdir}/checkpoints keeps "
                        f"{_kept(checkpointer)}"
                    )
                    if failed:
                        pending.wait()  # re-raises its error
                    raise RuntimeError(f"the {what} compilation failed on another process")
            logger.progress(step)
            if (timed_out or stopped) and step < cfg.steps:
                why = (
                    f"time_limit={cfg.time_limit:g} s reached"
                    if timed_out
                    else f"stop asked for ({reason or 'on another process'})"
                )
                logger.message(
                    f"{why} at env step {step} of {cfg.steps}: "
                    f"stopping here (re-run with logdir={cfg.logdir} to continue)"
                )
                break
    finally:
        stopper.__exit__()
        if chief and os.path.exists(stopper.path):  # honoured: a re-run continues
            os.remove(stopper.path)
        warmup.join()  # a run that stops early leaves no compile running behind it
        if late_warmup is not None:
            late_warmup.join()
        logger.close()
        checkpointer.close()
    summary = summarise_run(cfg, wall, last_eval, elapsed()) if chief else {}
    if chief:
        write_artifacts(cfg, run, state, recording)
        if cfg.export:
            export_final(cfg, state, step)
    return summary


EXPORT_DIR = "export"


def export_final(cfg: config_lib.RunConfig, state, step: int) -> str:
    """`export=true`: the final agent (device 0's) in RUN/export/, as `experiments.export_params`
    writes it from a checkpoint (replacing an export of an earlier invocation)."""
    from experiments import export_params

    out = os.path.join(cfg.logdir, EXPORT_DIR)
    if os.path.exists(out):
        shutil.rmtree(out)
    agent_state = jax.tree.map(lambda x: x[0], state.agent_state)
    export_params.write_agent(agent_state, cfg, step, out, source=cfg.logdir)
    return out


def summarise_run(
    cfg: config_lib.RunConfig, wall: float, last_eval: dict | None, elapsed: float | None = None
) -> dict:
    """summary.json: env steps, time, device, and eval return/cost over the last 10 % of steps.

    `wall_seconds` sums the training epochs (collection and updates, compilation in the first);
    `elapsed_seconds` is the loop's wall clock with evals and checkpoints (default: `wall`).
    `eval_actions` says which actions the evals took; with `both`, the sampled evals' means are
    `eval_sample_{return,cost}_last10`.
    """
    records = read_metrics(cfg.logdir)
    evals = [r for r in records if r.get("eval/return") is not None]
    train_lines = [r for r in records if "train/cost_rate" in r]
    final_step = records[-1]["step"] if records else 0
    tail = [r for r in evals if r["step"] >= 0.9 * final_step] or evals[-1:]
    summary = {
        "env": cfg.env.name,
        "policy": cfg.policy,
        "seed": cfg.seed,
        "env_steps": final_step,
        "wall_seconds": wall,
        "elapsed_seconds": wall if elapsed is None else elapsed,
        "device": f"{jax.device_count()}x {jax.devices()[0].device_kind}",
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "eval_return_last10": float(np.mean([r["eval/return"] for r in tail])) if tail else None,
        "eval_cost_last10": float(np.mean([r["eval/cost"] for r in tail])) if tail else None,
        "eval_last10_evals": len(tail),  # how many evals those two means are over
        "train_cost_rate": train_lines[-1]["train/cost_rate"] if train_lines else None,
        "train_cost_total": (
            train_lines[-1]["train/cost_rate"] * final_step if train_lines else None
        ),
        "eval_actions": cfg.eval_actions,
        "final_eval": last_eval,
    }
    sampled = [r for r in tail if r.get("eval_sample/return") is not None]
    if sampled:  # eval_actions=both: the sampled-action evals of the same steps
        for name in ("return", "cost"):
            values = [r[f"eval_sample/{name}"] for r in sampled]
            summary[f"eval_sample_{name}_last10"] = float(np.mean(values))
    with open(os.path.join(cfg.logdir, SUMMARY_FILE), "w") as f:
        json.dump(summary, f, indent=2)
    return summary


def write_artifacts(cfg: config_lib.RunConfig, run: Run, state, recording) -> None:
    """Learning curves and the shield's diagnostics (PNGs) and, if enabled, the world-model video
    (GIF) of the last eval."""
    from experiments import video

    try:
        from experiments import plot
    except ImportError as err:  # e.g. the offline GPU image, which lacks matplotlib
        print(
            f"train: no curves.png ({err}); draw it later with "
            f"`python -m experiments.plot {cfg.logdir}` or experiments.summarise_runs",
            file=sys.stderr,
        )
    else:
        plot.plot_runs([cfg.logdir], os.path.join(cfg.logdir, "curves.png"))
        plot.plot_diagnostics([cfg.logdir], os.path.join(cfg.logdir, "diagnostics.png"))
    if cfg.video and cfg.policy != "random" and recording is not None:
        agent_state = jax.tree.map(lambda x: x[0], state.agent_state)
        path = os.path.join(cfg.logdir, "agent.gif")
        video.write_video(
            run.eval_agent, agent_state, recording, path, cfg.video_steps, run.eval_env.level
        )
