"""Can a run's world model teach an actor? Train the control actor against the frozen model.

    python -m experiments.probe_actor RUN_DIR [--updates 2000] [--every 500] [--out PATH]
                                      [key=value ...  behaviour overrides, e.g. entropy=1e-3]

Loads the run's latest checkpoint, freezes its world model, and runs only control-actor +
reward-critic updates (the agent's own `update_control`) on posterior start states from the run's
replay buffer, evaluating the control actor (shield off, its mode) in the real env every `every`
updates. If eval return climbs well above the run's, the model is good enough and the online loop
(too few updates, exploration) is what holds learning back; if it stays flat, the model's reward
predictions are not good enough to steer by. Writes JSON (default RUN_DIR/probe_actor.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax

from experiments import cli
from experiments import evaluate as evaluate_lib
from experiments import replay as replay_lib
from experiments.diagnose import load, save_report
from nightmare_jax import Agent
from nightmare_jax.config import BehaviourConfig


def probe(run_dir: str, updates: int, every: int, overrides: dict) -> dict:
    """Eval return/cost of the control actor after 0, every, 2·every, ... frozen-model updates."""
    cfg, run, state, step = load(run_dir, needs_replay=True)
    behaviour = dataclasses.replace(run.agent.config.behaviour, **overrides)
    agent = Agent(dataclasses.replace(run.agent.config, behaviour=behaviour))
    cfg = dataclasses.replace(cfg, policy="control")
    # Evaluate the control actor alone (shield off), whatever policy the run trained with. The Run
    # is shared (build_run caches it), so its own eval function is left as it is.
    eval_fn = evaluate_lib.make_eval(run.eval_env, agent, "control", cfg.episode_steps)
    one = jax.tree.map(lambda x: x[0], state)
    agent_state = one.agent_state
    length = cfg.agent.batch_length

    @jax.jit
    def update(agent_state, key):
        sample_key, obs_key, key = jax.random.split(key, 3)
        batch = replay_lib.sample(one.replay, sample_key, cfg.agent.batch_size, length)
        post = agent.observe(
            agent_state, batch["image"], batch["action"], batch["is_first"], obs_key
        )
        return agent.update_control(agent_state, post, key)

    def evaluate(agent_state):
        full = jax.tree.map(lambda x: x[None], agent_state)
        metrics, _ = run.evaluate(cfg, state.replace(agent_state=full), step, eval_fn)
        return {k: float(v) for k, v in metrics.items() if k in ("eval/return", "eval/cost")}

    rows = [{"updates": 0, **evaluate(agent_state)}]
    print(rows[-1], flush=True)
    start = time.perf_counter()
    key = jax.random.PRNGKey(123)
    for i in range(1, updates + 1):
        agent_state, metrics = update(agent_state, jax.random.fold_in(key, i))
        if i % every == 0:
            m = jax.device_get(metrics)
            row = {
                "updates": i,
                **evaluate(agent_state),
                "control/return": float(m["control/return"]),
                "control/entropy": float(m["control/entropy"]),
                "seconds": time.perf_counter() - start,
            }
            rows.append(row)
            print(row, flush=True)
    return dict(run_dir=run_dir, env_step=int(step), overrides=overrides, rows=rows)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--every", type=int, default=500)
    parser.add_argument("--out", default=None)
    parser.add_argument("overrides", nargs="*", help="behaviour key=value, e.g. entropy=1e-3")
    args = parser.parse_intermixed_args(argv)
    try:  # typed by BehaviourConfig's fields: horizon=30 stays an int
        overrides = cli.parse_pairs(
            args.overrides, cli.field_types(BehaviourConfig), program="probe_actor"
        )
    except cli.ArgumentError as error:
        parser.error(str(error))
    result = probe(args.run_dir, args.updates, args.every, overrides)
    out = save_report(result, args.out or os.path.join(args.run_dir, "probe_actor.json"))
    print(f"saved {out}; eval returns: {[round(r['eval/return'], 2) for r in result['rows']]}")


if __name__ == "__main__":
    main()
