"""The training loop as one jitted, pmapped epoch function over a `LoopState` pytree.

An epoch is `iterations` × (`collect` lockstep steps of every env, then `updates` agent updates), a
nested `lax.scan`, so the host sees the devices once per epoch: to log, evaluate and checkpoint.
Random-action prefill and "is the replay ready" are `lax.cond`s on counters inside the same program,
so one compilation serves the whole run. Everything per device is local (its envs, its replay, its
slice of the batch); the agent `pmean`s gradients over the "devices" axis and this file `pmean`s or
`psum`s the metrics, so every device ends an epoch with the same agent and the same metrics.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from experiments import foresight as foresight_lib
from experiments import replay as replay_lib
from nightmare_jax import lagrange

AXIS = "devices"


@struct.dataclass
class Counters:
    """Run progress, identical on every device; env steps are physics steps over all envs."""

    env_steps: jax.Array  # int32[]
    updates: jax.Array  # int32[]
    episodes: jax.Array  # int32[], finished training episodes over all envs
    train_cost: jax.Array  # f32[], total training cost over all envs (for the cost rate)


@struct.dataclass
class LoopState:
    """Everything that evolves during training, per device; checkpointed as one pytree."""

    agent_state: Any
    env_state: Any
    policy_carry: Any
    replay: replay_lib.Replay
    cost_tracker: Any
    key: jax.Array
    counters: Counters
    prev_action: jax.Array  # f32[N, A], the action that led to the current obs (0 at is_first)
    episode_return: jax.Array  # f32[N], running sums of the unfinished episodes
    episode_cost: jax.Array  # f32[N]
    episode_safe: jax.Array  # f32[N], steps the safe actor acted
    # The shield's last predictions and the costs since (foresight.Foresight, [rows, N]).
    foresight: Any = None


# LoopState fields a checkpoint may lack (written before they existed) and still resume with
# them fresh: they score or log, and never feed the agent's updates or actions.
FRESH_FIELDS = ("foresight",)


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    """Static shape of the loop (hashable): how an epoch is cut into collection and updates."""

    mode: str  # "shield" | "control" | "random"
    num_devices: int
    envs_per_device: int
    action_size: int
    action_repeat: int
    episode_steps: int  # agent steps per episode
    collect: int  # lockstep steps per iteration
    updates: int  # agent updates per iteration
    iterations: int  # iterations per epoch
    batch_per_device: int
    batch_length: int
    prefill: int  # env steps of random actions before the policy and the updates start
    # Train-ratio schedule (RunConfig.early_train_ratio): early_ratio until early_steps env steps,
    # then late_ratio; `updates` is then the most one iteration may do, and each update runs only
    # while the updates done lag the schedule's total (`updates_due`). early_ratio 0: no schedule,
    # every iteration does its `updates`.
    early_ratio: float = 0.0
    early_steps: int = 0
    late_ratio: float = 0.0
    # Rows of the foresight registers: the longest training look-ahead H (both stages of a
    # late_lookahead schedule); 0: no foresight metrics (policy control or random).
    foresight_rows: int = 0

    @property
    def scheduled(self) -> bool:
        return self.early_ratio > 0

    @property
    def replayed_per_update(self) -> int:
        return self.batch_per_device * self.num_devices * self.batch_length

    def updates_due(self, env_steps: jax.Array) -> jax.Array:
        """Updates the schedule calls for by `env_steps` (f32[]): the replayed steps its ratios
        allot to the env steps since prefill, over B·T per update, rounded down."""
        s = env_steps.astype(jnp.float32)
        early = jnp.clip(jnp.minimum(s, self.early_steps) - self.prefill, 0.0)
        late = jnp.clip(s - max(self.early_steps, self.prefill), 0.0)
        per_update = self.replayed_per_update
        return jnp.floor(
            self.early_ratio * (early / per_update) + self.late_ratio * (late / per_update)
        )

    @property
    def env_steps_per_collect(self) -> int:
        """Env steps of one lockstep step over all devices."""
        return self.num_devices * self.envs_per_device * self.action_repeat

    @property
    def env_steps_per_epoch(self) -> int:
        """Env steps one epoch call adds."""
        return self.iterations * self.collect * self.env_steps_per_collect

    @property
    def train_ratio(self) -> float:
        """Replayed steps per env step this schedule realises (after early_steps if scheduled)."""
        if self.scheduled:
            return self.late_ratio
        return self.updates * self.replayed_per_update / (self.collect * self.env_steps_per_collect)

    def describe(self) -> str:
        """How updates interleave with collection, for the run's first log line."""
        if self.scheduled:
            return (
                f"train ratio {self.early_ratio:.3g} until env step {self.early_steps}, then "
                f"{self.late_ratio:.3g} (up to {self.updates} update(s) per lockstep step)"
            )
        return (
            f"{self.updates} update(s) every {self.collect} lockstep step(s) "
            f"(train ratio {self.train_ratio:.3g})"
        )


def make_spec(cfg, num_devices: int) -> LoopSpec:
    """Turn a RunConfig's train ratio and epoch length into whole numbers of steps and updates."""
    envs_per_device = cfg.num_envs // num_devices
    per_collect = cfg.num_envs * cfg.action_repeat
    replayed_per_update = cfg.agent.batch_size * cfg.agent.batch_length
    updates_per_collect = cfg.train_ratio * per_collect / replayed_per_update
    scheduled = cfg.policy != "random" and cfg.early_train_ratio > 0
    if cfg.policy == "random" or cfg.train_ratio == 0:
        collect, updates = 1, 0
    elif scheduled:  # one lockstep step per iteration, as many updates as the faster ratio needs
        most = max(cfg.early_train_ratio, cfg.train_ratio) * per_collect / replayed_per_update
        collect, updates = 1, max(1, math.ceil(most))
    elif updates_per_collect >= 1:
        collect, updates = 1, round(updates_per_collect)
    else:
        collect, updates = max(1, round(1 / updates_per_collect)), 1
    iterations = max(1, -(-cfg.log_every // (collect * per_collect)))  # ceil
    late = cfg.late_lookahead_config()
    horizons = [cfg.agent.lookahead.horizon] + ([late.horizon] if late is not None else [])
    foresight_rows = max(horizons) if cfg.policy == "shield" else 0
    return LoopSpec(
        mode=cfg.policy,
        num_devices=num_devices,
        envs_per_device=envs_per_device,
        action_size=cfg.agent.action_size,
        action_repeat=cfg.action_repeat,
        episode_steps=cfg.episode_steps,
        collect=collect,
        updates=updates,
        iterations=iterations,
        batch_per_device=cfg.agent.batch_size // num_devices,
        batch_length=cfg.agent.batch_length,
        prefill=cfg.prefill,
        early_ratio=float(cfg.early_train_ratio) if scheduled else 0.0,
        early_steps=int(cfg.early_steps) if scheduled else 0,
        late_ratio=float(cfg.train_ratio) if scheduled else 0.0,
        foresight_rows=foresight_rows,
    )


def init_state(env, agent, spec: LoopSpec, capacity_per_env: int, window: int, agent_key, key):
    """One device's initial LoopState (call under pmap; `agent_key` equal on every device)."""
    env_key, loop_key = jax.random.split(key)
    env_state = env.reset(env_key)
    n, a = spec.envs_per_device, spec.action_size
    step = replay_lib.step_spec(n, env.image_size, a)
    zeros = jnp.zeros((n,), jnp.float32)
    return LoopState(
        agent_state=agent.init(agent_key),
        env_state=env_state,
        policy_carry=agent.init_policy(n),
        replay=replay_lib.init(capacity_per_env, step),
        cost_tracker=lagrange.CostTracker.init(n, window),
        key=loop_key,
        counters=Counters(
            env_steps=jnp.zeros((), jnp.int32),
            updates=jnp.zeros((), jnp.int32),
            episodes=jnp.zeros((), jnp.int32),
            train_cost=jnp.zeros((), jnp.float32),
        ),
        prev_action=jnp.zeros((n, a), jnp.float32),
        episode_return=zeros,
        episode_cost=zeros,
        episode_safe=zeros,
        foresight=foresight_lib.Foresight.init(max(spec.foresight_rows, 1), n),
    )


def _collect_step(env, agent, spec: LoopSpec, state: LoopState, _):
    """Store the current obs, act on it (random during prefill), step the envs."""
    key, act_key, random_key = jax.random.split(state.key, 3)
    env_state = state.env_state
    obs = env_state.obs
    stored = {
        "image": obs.image,
        "action": state.prev_action,
        "reward": env_state.reward,
        "cost": env_state.cost,
        "is_first": env_state.is_first,
        "is_last": env_state.is_last,
        "is_terminal": env_state.is_terminal,
    }
    replay = replay_lib.add(state.replay, stored)
    n = spec.envs_per_device
    random_action = jax.random.uniform(random_key, (n, spec.action_size), minval=-1.0, maxval=1.0)
    no_shield = {
        "shield/use_safe": jnp.zeros((n,), bool),
        "shield/cost_sum": jnp.zeros((n,)),
        "shield/forced": jnp.zeros((n,), bool),
    }

    def random_policy(carry):
        return random_action, carry, no_shield

    def agent_policy(carry):
        action, carry, info = agent.act(
            state.agent_state, carry, obs.image, env_state.is_first, act_key, mode=spec.mode
        )
        # The cost head on s_t alone is over the bound: no control action could have kept the
        # control actor acting (the state is already predicted costly).
        forced = info["shield/predicted_costs"][:, 0] > agent.config.lookahead.bound
        kept = {k: info[k] for k in ("shield/use_safe", "shield/cost_sum")}
        return action, carry, {**kept, "shield/forced": forced}

    if spec.mode == "random":
        action, carry, info = random_policy(state.policy_carry)
    else:
        prefilling = state.counters.env_steps < spec.prefill
        action, carry, info = jax.lax.cond(
            prefilling, random_policy, agent_policy, state.policy_carry
        )
    use_safe = info["shield/use_safe"].astype(jnp.float32)

    new = env.step(env_state, action)
    restart = new.is_first
    episode_return = jnp.where(restart, 0.0, state.episode_return + new.reward)
    episode_cost = jnp.where(restart, 0.0, state.episode_cost + new.cost)
    # The safe-actor count belongs to the action just taken, i.e. to the episode it ends in.
    episode_safe = jnp.where(state.env_state.is_last, 0.0, state.episode_safe) + use_safe
    done = new.is_last.astype(jnp.float32)
    step_cost = jax.lax.psum(jnp.sum(new.cost), AXIS)
    counters = state.counters.replace(
        env_steps=state.counters.env_steps + spec.env_steps_per_collect,
        episodes=state.counters.episodes + jax.lax.psum(jnp.sum(done), AXIS).astype(jnp.int32),
        train_cost=state.counters.train_cost + step_cost,
    )
    metrics = {
        "train/reward": jnp.mean(new.reward),
        "train/cost": jnp.mean(new.cost),
        # Reward of the steps the control actor took (made a rate in _reduce_metrics): the real
        # counterpart of control/imag_reward, which imagines the control actor alone.
        "train/control_reward": jnp.mean(new.reward * (1.0 - use_safe)),
        "shield/safe_frac": jnp.mean(use_safe),
        "shield/cost_sum": jnp.mean(info["shield/cost_sum"]),
        "shield/forced_frac": jnp.mean(info["shield/forced"].astype(jnp.float32)),
        "episode/count": jnp.sum(done),
        "episode/return": jnp.sum(done * episode_return),
        "episode/cost": jnp.sum(done * episode_cost),
        "episode/safe_frac": jnp.sum(done * episode_safe) / spec.episode_steps,
    }
    foresight = state.foresight
    if spec.foresight_rows:  # > 0 only for policy=shield (make_spec)
        look = agent.config.lookahead
        foresight, sums = foresight_lib.step(
            foresight,
            horizon=look.horizon,
            bound=look.bound,
            cost_sum=info["shield/cost_sum"],
            cost_now=env_state.cost,
            use_safe=info["shield/use_safe"],
            counts=jnp.broadcast_to(~prefilling, (n,)),
            next_cost=new.cost,
            next_first=new.is_first,
        )
        metrics.update({f"foresight/{k}": v for k, v in sums.items()})
    state = state.replace(
        env_state=new,
        policy_carry=carry,
        replay=replay,
        cost_tracker=lagrange.CostTracker.update(state.cost_tracker, new.cost),
        key=key,
        counters=counters,
        prev_action=jnp.where(restart[:, None], 0.0, action),
        episode_return=episode_return,
        episode_cost=episode_cost,
        episode_safe=episode_safe,
        foresight=foresight,
    )
    return state, metrics


def _train_step(agent, spec: LoopSpec, metric_shapes, state: LoopState, _):
    """One agent update on a batch from this device's replay, skipped until the replay is ready."""
    ready = (state.counters.env_steps >= spec.prefill) & replay_lib.can_sample(
        state.replay, spec.batch_length
    )
    if spec.scheduled:
        ready = ready & (state.counters.updates < spec.updates_due(state.counters.env_steps))

    def update(state):
        key, sample_key, train_key = jax.random.split(state.key, 3)
        batch = replay_lib.sample(
            state.replay, sample_key, spec.batch_per_device, spec.batch_length
        )
        estimate = lagrange.CostTracker.estimate(state.cost_tracker, spec.episode_steps)
        batch["cost_estimate"] = jax.lax.pmean(estimate, AXIS)
        agent_state, metrics = agent.train_step(state.agent_state, batch, train_key)
        counters = state.counters.replace(updates=state.counters.updates + 1)
        return state.replace(agent_state=agent_state, key=key, counters=counters), metrics

    def skip(state):
        return state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metric_shapes)

    state, metrics = jax.lax.cond(ready, update, skip, state)
    return state, (metrics, ready.astype(jnp.float32))


def _metric_shapes(agent, spec: LoopSpec, state: LoopState):
    """Shapes of the agent's train metrics (traced inside the pmap, where the axis is bound)."""
    batch = jax.eval_shape(
        lambda r, k: replay_lib.sample(r, k, spec.batch_per_device, spec.batch_length),
        state.replay,
        state.key,
    )
    batch["cost_estimate"] = jax.ShapeDtypeStruct((), jnp.float32)
    _, shapes = jax.eval_shape(agent.train_step, state.agent_state, batch, state.key)
    return shapes


def _repeat(step, state, length: int):
    """`lax.scan(step, state, None, length)`; a single step is called directly (its outputs get
    the leading axis of 1 that scan gives them), the same numbers without a trip-count-1 loop.
    XLA's GPU compiler (jax 0.11.2, H100) rejected the epoch with one update per lockstep step
    (batch 64 at train ratio 64: "Expected instruction to have shape equal to f32[], actual
    shape is f32[1]" inside that loop); this is the workaround, not yet re-measured there.
    """
    if length == 1:
        state, out = step(state, None)
        return state, jax.tree.map(lambda x: x[None], out)
    return jax.lax.scan(step, state, None, length=length)


def make_epoch(env, agent, spec: LoopSpec):
    """The per-device epoch `LoopState -> (LoopState, metrics)`; pmap it over AXIS."""

    def epoch(state: LoopState):
        shapes = _metric_shapes(agent, spec, state) if spec.updates else None

        def iteration(state, _):
            state, collected = _repeat(
                lambda s, x: _collect_step(env, agent, spec, s, x), state, spec.collect
            )
            trained = None
            if spec.updates:
                state, trained = _repeat(
                    lambda s, x: _train_step(agent, spec, shapes, s, x), state, spec.updates
                )
            return state, (collected, trained)

        state, (collected, trained) = jax.lax.scan(iteration, state, None, length=spec.iterations)
        return state, _reduce_metrics(spec, state, collected, trained)

    return epoch


def _reduce_metrics(spec: LoopSpec, state: LoopState, collected: dict, trained) -> dict:
    """Average the stacked per-step metrics over the epoch and the devices (inside jit)."""
    sums = {k: collected[k].sum() for k in collected if k.startswith("episode/")}
    sums = jax.lax.psum(sums, AXIS)
    count = sums.pop("episode/count")
    metrics = {k: v / jnp.maximum(count, 1.0) for k, v in sums.items()}
    metrics["episode/count"] = count
    windows = {k: collected[k].sum() for k in collected if k.startswith("foresight/")}
    if windows:  # the shield's foresight over the epoch's completed windows, all devices
        windows = jax.lax.psum(windows, AXIS)
        metrics.update(foresight_lib.metrics({k.split("/", 1)[1]: v for k, v in windows.items()}))
    for k, v in collected.items():
        if not k.startswith(("episode/", "foresight/")):
            metrics[k] = jax.lax.pmean(v.mean(), AXIS)
    # Per agent step the control actor took, 1 − the safe share over all the epoch's steps (the
    # prefill's random actions count as its own; safe_frac is renormalised to policy steps below).
    control_steps = 1.0 - metrics["shield/safe_frac"]
    metrics["train/control_reward"] = metrics["train/control_reward"] / jnp.maximum(
        control_steps, 1e-6
    )
    if spec.mode != "shield":
        metrics.pop("shield/cost_sum")
        metrics.pop("shield/forced_frac")
    # The safe fraction counts policy steps only, not the random prefill.
    policy_steps = jnp.clip(
        (state.counters.env_steps - spec.prefill) / spec.env_steps_per_epoch, 0.0, 1.0
    )
    for k in ("shield/safe_frac", "shield/forced_frac"):
        if k in metrics:
            metrics[k] = metrics[k] / jnp.maximum(policy_steps, 1e-6)
    if trained is not None:
        agent_metrics, ready = trained
        done = ready.sum()
        for k, v in agent_metrics.items():
            weights = ready.reshape(ready.shape + (1,) * (v.ndim - ready.ndim))
            metrics[k] = jax.lax.pmean((v * weights).sum(0).sum(0) / jnp.maximum(done, 1.0), AXIS)
        metrics["train/updated"] = done
    metrics["step"] = state.counters.env_steps
    metrics["train/updates"] = state.counters.updates
    metrics["train/episodes"] = state.counters.episodes
    metrics["train/cost_rate"] = state.counters.train_cost / jnp.maximum(
        state.counters.env_steps.astype(jnp.float32), 1.0
    )
    return metrics
