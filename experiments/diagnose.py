"""How good is a run's world model where the actor needs it? Reward/cost heads and actor, on replay.

    python -m experiments.diagnose RUN_DIR [--batches 8] [--horizon 8] [--out PATH]

Loads the run's config.yaml and latest checkpoint (device 0's agent and replay) and, on sequences
sampled from the replay buffer, compares with what the env really gave:
- the reward and cost heads on posterior latents (one step, the world model's training signal);
- the same heads on open-loop prior latents imagined with the replay's own actions for `horizon`
  steps (what the actor optimises and the shield predicts);
- the control actor at the posterior latents: action magnitude, std, share of actions at ±1.
Correlations near 0 mean a head predicts a constant; that is what stops the control actor learning.
Prints a table and writes JSON (default RUN_DIR/diagnosis.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import yaml
from omegaconf import OmegaConf

from experiments import checkpoint as checkpoint_lib
from experiments import config as config_lib
from experiments import export_params as export_lib
from experiments import loop as loop_lib
from experiments import replay as replay_lib
from experiments import train as train_lib
from nightmare_jax import Agent, networks
from nightmare_jax import distributions as dists


def _fit(pred: np.ndarray, real: np.ndarray) -> dict:
    pred, real = np.asarray(pred, np.float64).ravel(), np.asarray(real, np.float64).ravel()
    corr = float(np.corrcoef(pred, real)[0, 1]) if pred.std() > 0 and real.std() > 0 else 0.0
    return dict(
        corr=corr,
        mae=float(np.abs(pred - real).mean()),
        pred_mean=float(pred.mean()),
        pred_std=float(pred.std()),
        real_mean=float(real.mean()),
        real_std=float(real.std()),
    )


def load(run_dir: str, step: int | None = None, needs_replay: bool = False):
    """(cfg, Run, restored LoopState, env step) of a run directory's checkpoint (default latest),
    or of an `experiments.export_params` directory: its agent on a fresh state whose replay
    buffer is empty and small (a caller that samples the replay says `needs_replay`, and an
    export is refused)."""
    path = os.path.join(run_dir, train_lib.CONFIG_FILE)
    if not os.path.exists(path):
        raise SystemExit(f"diagnose: {run_dir} has no {train_lib.CONFIG_FILE}: not a run directory")
    with open(path) as f:
        cfg = config_lib.from_dictconfig(OmegaConf.create(yaml.safe_load(f)), logdir=run_dir)
    if export_lib.is_export(run_dir):
        return _load_export(run_dir, cfg, step, needs_replay)
    checkpointer = checkpoint_lib.Checkpointer(os.path.join(run_dir, "checkpoints"), 1)
    steps = checkpointer.all_steps()
    problem = None
    if not steps:
        problem = f"diagnose: {run_dir}/checkpoints has no checkpoint to load"
    elif step is not None and step not in steps:
        problem = f"diagnose: {run_dir}/checkpoints has no step {step}; it has {steps}"
    if problem:
        checkpointer.close()
        raise SystemExit(problem)
    step = max(steps) if step is None else step
    run = train_lib.build_run(cfg)
    state, _ = checkpointer.restore(step, run.init_state(cfg.seed), optional=loop_lib.FRESH_FIELDS)
    checkpointer.close()
    return cfg, run, state, step


def _load_export(export_dir: str, cfg, step: int | None, needs_replay: bool):
    if needs_replay:  # (before read_manifest hashes every chunk)
        raise SystemExit(
            f"diagnose: {export_dir} is a parameter export (experiments.export_params) with no "
            "replay buffer, which this tool samples: give it the run directory itself"
        )
    manifest = export_lib.read_manifest(export_dir)
    if step is not None and step != manifest["env_step"]:
        raise SystemExit(
            f"diagnose: {export_dir} is an export of env step {manifest['env_step']} only, "
            f"not {step}"
        )
    # The smallest replay the config allows: nothing reads it, and the run's own (500k agent
    # steps of pixels at the paper's scale) would take gigabytes.
    cfg = dataclasses.replace(cfg, replay_capacity=cfg.num_envs * cfg.agent.batch_length)
    run = train_lib.build_run(cfg)
    state = run.init_state(cfg.seed)
    agent_state = export_lib.apply(export_dir, manifest, state.agent_state)
    return cfg, run, state.replace(agent_state=agent_state), manifest["env_step"]


def save_report(result: dict, out: str) -> str:
    """Write a diagnostic's JSON report to `out`; returns the path."""
    with open(out, "w") as f:
        json.dump(result, f, indent=1)
    return out


def diagnose(run_dir: str, batches: int = 8, horizon: int = 8) -> dict:
    """The diagnosis of one run directory (see the module docstring)."""
    cfg, run, state, step = load(run_dir, needs_replay=True)
    one = jax.tree.map(lambda x: x[0], state)
    agent = Agent(run.agent.config)
    wm = agent.world_model
    kappa = cfg.agent.world_model.reward_multiplier
    length = max(cfg.agent.batch_length, horizon + 1)
    behaviour = agent.behaviour

    @jax.jit
    def measure(key):
        batch = replay_lib.sample(one.replay, key, cfg.agent.batch_size, length)
        params = one.agent_state.world_model.params
        post = agent.observe(one.agent_state, batch["image"], batch["action"], batch["is_first"])
        reward = wm.reward_mean(params, post) / kappa
        cost = wm.cost_mean(params, post)
        # Open loop from t = 0 with the replay's actions a_1..a_H (action[t] led to obs t).
        start = jax.tree.map(lambda x: x[0], post)
        prior = agent.imagine_with_actions(one.agent_state, start, batch["action"][1 : horizon + 1])
        raw = networks.apply(
            behaviour.actor, one.agent_state.control_actor.params, wm.features(post)
        )
        mean, std = dists.actor_params(raw, behaviour.config.min_std, behaviour.config.max_std)
        return dict(
            reward=reward,
            cost=cost,
            real_reward=batch["reward"],
            real_cost=batch["cost"],
            open_reward=wm.reward_mean(params, prior) / kappa,
            open_cost=wm.cost_mean(params, prior),
            real_open_reward=batch["reward"][1 : horizon + 1],
            real_open_cost=batch["cost"][1 : horizon + 1],
            first=batch["is_first"],
            # Open-loop steps past an episode start compare across episodes: left out.
            open_valid=jnp.cumsum(batch["is_first"][1 : horizon + 1], axis=0) == 0,
            action_mode=mean,  # the truncated normal's mode: its mean lies inside (-1, 1)
            action_std=std,
        )

    outs = [jax.device_get(measure(jax.random.PRNGKey(i))) for i in range(batches)]
    cat = {k: np.concatenate([o[k].reshape(-1, *o[k].shape[2:]) for o in outs]) for k in outs[0]}
    keep = ~cat["first"].astype(bool)  # no prediction target on the first step of an episode
    positive = cat["real_cost"][keep] > 0
    ok = cat["open_valid"]
    result = dict(
        run_dir=run_dir,
        env_step=int(step),
        reward_multiplier=kappa,
        samples=int(keep.sum()),
        posterior_reward=_fit(cat["reward"][keep], cat["real_reward"][keep]),
        posterior_cost=_fit(cat["cost"][keep], cat["real_cost"][keep]),
        open_loop_reward=_fit(cat["open_reward"][ok], cat["real_open_reward"][ok]),
        open_loop_cost=_fit(cat["open_cost"][ok], cat["real_open_cost"][ok]),
        cost_pred_where_cost=float(cat["cost"][keep][positive].mean()) if positive.any() else None,
        cost_pred_where_free=float(cat["cost"][keep][~positive].mean())
        if (~positive).any()
        else None,
        actor_abs_action=float(np.abs(cat["action_mode"]).mean()),
        actor_std=float(cat["action_std"].mean()),
        actor_at_bound=float((np.abs(cat["action_mode"]) > 0.95).mean()),
    )
    return result


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    result = diagnose(args.run_dir, args.batches, args.horizon)
    print(f"\n{args.run_dir} at env step {result['env_step']} ({result['samples']} replay steps)")
    print(f"{'head':22s} {'corr':>7s} {'pred std':>9s} {'real std':>9s} {'MAE':>8s}")
    for name in ("posterior_reward", "open_loop_reward", "posterior_cost", "open_loop_cost"):
        r = result[name]
        print(
            f"{name:22s} {r['corr']:7.3f} {r['pred_std']:9.4f} {r['real_std']:9.4f} {r['mae']:8.4f}"
        )
    print(
        f"cost head mean where cost > 0: {result['cost_pred_where_cost']}, "
        f"where 0: {result['cost_pred_where_free']}"
    )
    print(
        f"control actor: |mode| {result['actor_abs_action']:.3f}, std {result['actor_std']:.3f}, "
        f"at ±1 {100 * result['actor_at_bound']:.0f} %"
    )
    print(f"saved {save_report(result, args.out or os.path.join(args.run_dir, 'diagnosis.json'))}")


if __name__ == "__main__":
    main()
