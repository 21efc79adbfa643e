"""Evaluation on separate envs: whole episodes with the run's policy, and how well the shield saw.

Each round resets `eval_envs` envs and plays one whole episode, as one jitted `lax.scan`, with each
actor's mode (the default, `eval_actions=mode`) or with every action sampled as in training
(`eval_actions=sample`; `both` plays each eval's episodes both ways, a second compiled program).
Besides episodic return and cost (the paper's numbers), it checks the shield: at every step t the
look-ahead predicts C_sum = ĉ_t + ĉ_{t+1} + … + ĉ_{t+H}; the realised counterpart is the sum of
the costs actually incurred over the same H+1 steps of the episode (steps whose window runs past
the episode end are left out). The executed actions are the shield's, not the control actor's
that the look-ahead imagined, so a good shield over-predicts where it then steers away.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments import foresight
from nightmare_jax import shield as shield_lib


class EvalStep(NamedTuple):
    """What one eval step records, per env."""

    reward: jax.Array
    cost: jax.Array  # cost of the obs the policy acted on (the previous transition's)
    use_safe: jax.Array
    cost_sum: jax.Array
    frame: jax.Array  # uint8[S, S, 3], env 0's obs, kept for the video
    frame_action: jax.Array  # f32[A], the action that led to it (0 at is_first)
    frame_first: jax.Array  # bool[], env 0's is_first
    cost_now: jax.Array | None = None  # the cost head on s_t, C_sum's first term (shield rows)
    xy: jax.Array | None = None  # f32[2], the robot's world (x, y) at the obs it acted on


def play_episode(
    env, agent, agent_state, key, mode: str, episode_steps: int, record, explore: bool = False
):
    """One episode from a reset in each of env's N envs (traceable): each actor's mode (in the
    look-ahead too), or with `explore` every action sampled as training does.

    `record(env_state, prev_action, action, info, new_state)` gives what to keep of each step
    (prev_action: the action that led to env_state's obs, 0 at is_first; info: `Agent.act`'s,
    or None in mode "random"). Returns (records stacked [L, ...], final env state). The key use
    is fixed here, so every caller with the same key plays the same episodes.
    """
    reset_key, key = jax.random.split(key)
    state = env.reset(reset_key)
    carry = agent.init_policy(env.num_envs)
    prev = jnp.zeros((env.num_envs, env.action_size))

    def step(loop, key):
        env_state, carry, prev = loop
        if mode == "random":
            shape = (env.num_envs, env.action_size)
            action, info = jax.random.uniform(key, shape, minval=-1.0, maxval=1.0), None
        else:
            action, carry, info = agent.act(
                agent_state,
                carry,
                env_state.obs.image,
                env_state.is_first,
                key,
                mode=mode,
                explore=explore,
            )
        new = env.step(env_state, action)
        kept = record(env_state, prev, action, info, new)
        prev = jnp.where(new.is_first[:, None], 0.0, action)
        return (new, carry, prev), kept

    keys = jax.random.split(key, episode_steps)
    (final, _, _), records = jax.lax.scan(step, (state, carry, prev), keys)
    return records, final


def _recorder(env):
    """`play_episode`'s `record` for the eval: EvalStep of one step (frames of env 0)."""

    def record(env_state, prev, action, info, new):
        n = env.num_envs
        if info is None:  # random actions: no shield
            use_safe, cost_sum, cost_now = jnp.zeros((n,), bool), jnp.zeros((n,)), jnp.zeros((n,))
        else:
            use_safe, cost_sum = info["shield/use_safe"], info["shield/cost_sum"]
            cost_now = info["shield/predicted_costs"][:, 0]
        return EvalStep(
            new.reward,
            env_state.cost,
            use_safe,
            cost_sum,
            env_state.obs.image[0],
            prev[0],
            env_state.is_first[0],
            cost_now,
            env.agent_xy(env_state),
        )

    return record


def make_eval(env, agent, mode: str, episode_steps: int):
    """Jitted `(agent_state, key) -> (EvalStep of [L, N] arrays, final cost f32[N])`.

    One compiled program per run; the video reuses its recording of env 0 instead of compiling
    the env step and the policy a third time (they dominate compile time on a CPU).
    """
    record = _recorder(env)

    def play(agent_state, key):
        records, final = play_episode(env, agent, agent_state, key, mode, episode_steps, record)
        return records, final.cost

    return jax.jit(play)


def hold_switch(
    use_safe: jax.Array, remaining: jax.Array, is_first: jax.Array, hold
) -> tuple[jax.Array, jax.Array]:
    """(safe actor acts bool[N], steps of latch left int32[N]) for the shield's use_safe bool[N].

    A hand-over (use_safe) starts a latch of `hold` steps (an int, or an int32 array), the
    hand-over step included, or restarts it; an episode start clears it.
    """
    remaining = jnp.where(is_first, 0, remaining)
    acts = use_safe | (remaining > 0)
    remaining = jnp.where(use_safe, hold - 1, jnp.maximum(remaining - 1, 0))
    return acts, remaining.astype(jnp.int32)


SELECT_MODES = ("shield", "control", "safe")


class Selection(NamedTuple):
    """Which policy a `make_selectable_eval` program plays. Runtime values: every mode, hand-over
    bound and latch length shares one compiled program (only the look-ahead's horizon, samples
    and aggregate change the graph)."""

    mode: jax.Array  # int32[]: index into SELECT_MODES
    bound: jax.Array  # f32[]: the shield hands over where C_sum > bound
    hold: jax.Array  # int32[] >= 1: after a hand-over the safe actor acts at least this many steps

    @classmethod
    def of(cls, mode: str = "shield", bound: float = 1.0, hold: int = 1) -> Selection:
        if mode not in SELECT_MODES:
            raise ValueError(f"Selection: mode must be one of {SELECT_MODES}, got {mode!r}")
        if int(hold) != hold or hold < 1:
            raise ValueError(f"Selection: hold must be an integer >= 1, got {hold!r}")
        return cls(
            jnp.asarray(SELECT_MODES.index(mode), jnp.int32),
            jnp.asarray(bound, jnp.float32),
            jnp.asarray(hold, jnp.int32),
        )


class _SelectedPolicy:
    """`agent`'s policy as `selection` says: the control actor, the safe actor, or the shield
    with its own bound and a latch of `hold` steps (`hold_switch`; 1 is the plain shield)."""

    def __init__(self, agent, selection: Selection):
        self.agent, self.selection = agent, selection

    def init_policy(self, num_envs: int):
        return self.agent.init_policy(num_envs), jnp.zeros((num_envs,), jnp.int32)

    def act(self, state, carry, image, is_first, key, mode="shield", explore=False):
        del mode  # the selection's
        policy_carry, remaining = carry
        _, policy_carry, info = self.agent.act(
            state, policy_carry, image, is_first, key, mode="shield", explore=explore
        )
        sel = self.selection
        alarm = shield_lib.hand_over(
            info["shield/cost_sum"], sel.bound, info.get("shield/safe_cost_sum")
        )
        latched, remaining = hold_switch(alarm, remaining, is_first, sel.hold)
        use_safe = jnp.where(sel.mode == 0, latched, sel.mode == 2)
        action = jnp.where(
            use_safe[:, None], info["shield/safe_action"], info["shield/control_action"]
        )
        info = {**info, "shield/use_safe": use_safe}
        return action, (policy_carry.replace(prev_action=action), remaining), info


def make_selectable_eval(env, agent, episode_steps: int, explore: bool = False):
    """Jitted `(agent_state, key, Selection) -> (EvalStep of [L, N] arrays, final cost f32[N])`:
    `make_eval`'s episodes under the policy the Selection names, one compiled program for all.

    The look-ahead and the safe action are computed at every step in every mode (as `Agent.act`
    does), so the control and safe rows play exactly what `make_eval`'s modes play. `explore`
    (static: another program) samples every action instead; the key, and so the resets, are the
    same either way, so mode and sampled rows are paired.
    """
    record = _recorder(env)

    def play(agent_state, key, selection):
        policy = _SelectedPolicy(agent, selection)
        records, final = play_episode(
            env, policy, agent_state, key, "shield", episode_steps, record, explore
        )
        return records, final.cost

    return jax.jit(play)


def _window_sums(x: np.ndarray, length: int, steps: int) -> np.ndarray:
    """x[t : t + length].sum(0) for t = 0 .. steps - 1, over the leading (time) axis."""
    total = np.cumsum(np.concatenate([np.zeros_like(x[:1]), x]), axis=0)
    return total[length : length + steps] - total[:steps]


EPISODE_PARTS = 4  # eval/safe_frac_q1 .. q4


def summarise(rounds: list, horizon: int, threshold: float, shield: bool) -> dict:
    """Eval metrics from the host copies of `make_eval` outputs (one per round)."""
    reward = np.concatenate([np.asarray(r.reward) for r, _ in rounds], axis=1)  # [L, E]
    seen = np.concatenate([np.asarray(r.cost) for r, _ in rounds], axis=1)
    final = np.concatenate([np.asarray(c) for _, c in rounds], axis=0)
    use_safe = np.concatenate([np.asarray(r.use_safe) for r, _ in rounds], axis=1)
    cost_sum = np.concatenate([np.asarray(r.cost_sum) for r, _ in rounds], axis=1)
    # costs[t] is the cost of obs t, t = 0..L; the reset obs costs nothing.
    costs = np.concatenate([seen, final[None]], axis=0)
    episode_cost = costs[1:].sum(0)
    metrics = {
        "eval/return": reward.sum(0).mean(),
        "eval/return_std": reward.sum(0).std(),
        "eval/cost": episode_cost.mean(),
        "eval/cost_std": episode_cost.std(),
        "eval/cost_rate": episode_cost.mean() / 500.0,  # per env step of a 500-step episode
        "eval/safe_frac": use_safe.mean(),
        "eval/episodes": float(reward.shape[1]),
    }
    if shield:
        # Who acted when the cost came: costs[t + 1] follows action t. The two sum to eval/cost.
        acted = costs[1:]
        metrics["eval/cost_safe_acting"] = (acted * use_safe).sum(0).mean()
        metrics["eval/cost_control_acting"] = (acted * ~use_safe).sum(0).mean()
        # The same split of the return (reward[t] follows action t); the two sum to eval/return.
        metrics["eval/return_safe_acting"] = (reward * use_safe).sum(0).mean()
        metrics["eval/return_control_acting"] = (reward * ~use_safe).sum(0).mean()
        # Hand-overs per episode: steps where the safe actor acts and did not the step before
        # (the first step counts when the safe actor starts).
        before = np.concatenate([np.zeros_like(use_safe[:1]), use_safe[:-1]], axis=0)
        metrics["eval/handovers"] = (use_safe & ~before).sum(0).mean()
        # The safe actor's share in each quarter of the episode. A safe actor that takes the
        # wheel early and keeps it shows as shares rising towards 1 in the later quarters;
        # brief hand-overs leave all four alike. (In seed 3's paper-scale run the training
        # steps' share rose from ≈ 0.3 to ≈ 0.95 within each lockstep episode.)
        if use_safe.shape[0] >= EPISODE_PARTS:  # (fewer steps would leave a quarter empty)
            for quarter, part in enumerate(np.array_split(use_safe, EPISODE_PARTS, axis=0), 1):
                metrics[f"eval/safe_frac_q{quarter}"] = part.mean()
        if all(r.cost_now is not None for r, _ in rounds):
            # Steps where the cost head on s_t alone is over the bound: the state is already
            # predicted costly, whatever the control actor would do (a forced hand-over).
            cost_now = np.concatenate([np.asarray(r.cost_now) for r, _ in rounds], axis=1)
            metrics["eval/shield/forced_frac"] = (cost_now > threshold).mean()
    steps = costs.shape[0] - horizon  # windows [t, t+H] inside the episode
    if shield and steps > 0:
        realised = _window_sums(costs, horizon + 1, steps)
        predicted = cost_sum[:steps]
        # The realised cost came under the shield, after any hand-over: an alarm whose cost the
        # safe actor averted counts as false in the precision. Windows in which the control actor
        # took every action (t .. t+H-1) are free of that: their cost is the control actor's own,
        # and the ones whose cost went over the bound are the shield's true misses.
        control = _window_sums(use_safe.astype(int), horizon, steps) == 0
        counts = np.ones(predicted.shape)  # float64 weights: numpy sums in float64 on the host
        sums = foresight.window_sums(predicted, realised, counts, control.astype(float), threshold)
        scored = foresight.drop_empty(foresight.metrics(sums))
        metrics.update({f"eval/{k}": v for k, v in scored.items() if k != "shield/windows"})
    return {k: float(v) for k, v in metrics.items()}
