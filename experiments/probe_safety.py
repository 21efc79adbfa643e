"""Where does an actor's predicted safety part from the real env? The model on its own episodes.

    python -m experiments.probe_safety RUN_DIR [--modes safe,control] [--rounds 1] [--step N]
                                       [--out PATH]

Loads a checkpoint (default latest), plays whole eval episodes in the real env with each actor
alone (`safe`: the safe actor, `control`: the control actor, `shield`: the full agent;
deterministic actions; the episodes `compare_modes` plays, same envs and keys), records every env's
images, actions and costs, and then asks the run's world model, along those real episodes, the
four questions that the safe actor's training relies on. At every step t of every episode, with
H = the imagination horizon and costs summed over t+1 … t+H:

1. `posterior`: the cost head on the posterior latent of the real image vs the real cost (does
   the model see the cost when it is there?);
2. `open_loop_real_actions`: imagined from the posterior at t with the actions really taken
   (does the dynamics model know where those actions lead?);
3. `imagined_own_actor`: imagined from the posterior at t with the actor choosing its actions in
   imagination, as in its training (mode actions, sampled latents; for `shield` the control actor,
   as in the look-ahead) vs what was really incurred over those steps: if (2) fits but (3)
   predicts far less cost than was real, the actor has found actions the model wrongly believes
   to be safe;
4. `critic`: the cost critic (slow copy, the bootstrap the actor sees) at the posterior vs the
   real discounted cost-to-go Σ_k γ^k c_{t+1+k}, over the first half of each episode only; the
   episode's end cuts off at most a share γ^(T/2) of the discount weight (`critic_cut_weight`).
   The cost critic values the safe actor's policy: like for like in `safe` mode only; in the
   other modes it says what the safe actor would incur from there, against what was incurred.

Each is reported as predicted mean vs real mean, correlation and MAE. Prints a table and writes
JSON (default RUN_DIR/probe_safety.json).
"""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

from experiments import evaluate as evaluate_lib
from experiments import train as train_lib
from experiments.diagnose import _fit, load, save_report
from nightmare_jax.agent import ACT_MODES

QUESTIONS = ("posterior", "open_loop_real_actions", "imagined_own_actor", "critic")


def _windows(x: jax.Array, horizon: int) -> jax.Array:
    """x[T, ...] → [T, H, ...] with x[t+1 … t+H] (indices past the end clipped; mask them)."""
    T = x.shape[0]
    idx = jnp.minimum(jnp.arange(T)[:, None] + 1 + jnp.arange(horizon)[None], T - 1)
    return x[idx]


def make_probe(run, mode: str, episode_steps: int):
    """Jitted (agent_state, key) → dict of [T, N] arrays: predictions and their real targets."""
    env, agent = run.eval_env, run.eval_agent
    behaviour = agent.behaviour
    horizon, discount = behaviour.config.horizon, behaviour.config.discount
    # the actor whose choices are imagined: the shield's look-ahead imagines the control actor
    actor_of = (lambda s: s.safe_actor) if mode == "safe" else (lambda s: s.control_actor)

    def record(env_state, prev, action, info, new):
        return env_state.obs.image, prev, env_state.is_first, env_state.cost

    def play(agent_state, key):
        # The eval's own episodes (evaluate.play_episode with the eval's key).
        (image, prev_action, is_first, cost), final = evaluate_lib.play_episode(
            env, agent, agent_state, key, mode, episode_steps, record
        )
        imagine_key = jax.random.fold_in(key, 1)
        # cost[t] came with image[t], reached by prev_action[t]: the world model's alignment.
        wm, params = agent.world_model, agent_state.world_model.params
        post = agent.observe(agent_state, image, prev_action, is_first)  # [T, N]
        T, N = is_first.shape

        flat = jax.tree.map(lambda x: x.reshape((T * N,) + x.shape[2:]), post)
        real_actions = _windows(prev_action, horizon)  # [T, H, N, A]: a_{t+1} … a_{t+H}
        real_actions = jnp.moveaxis(real_actions, 1, 0).reshape(horizon, T * N, -1)
        open_loop = agent.imagine_with_actions(agent_state, flat, real_actions)  # [H, T·N]

        actor = actor_of(agent_state).params
        step_keys = jax.random.split(imagine_key, horizon)

        def imagine(latent, key):
            action = behaviour.sample_action(actor, wm.features(latent), None)
            latent = agent.img_step(params, latent, action, key)
            return latent, latent

        _, own = jax.lax.scan(imagine, flat, step_keys)  # [H, T·N]
        back = lambda c: c.reshape(horizon, T, N).sum(0)
        real_window = _windows(cost, horizon).sum(1)
        t = jnp.arange(T)[:, None]
        # real discounted cost-to-go Σ_k γ^k c_{t+1+k}, truncated at the episode end
        to_go = jax.lax.scan(
            lambda acc, c: (c + discount * acc, c + discount * acc), jnp.zeros(N), cost[::-1]
        )[1][::-1]
        to_go = jnp.concatenate([to_go[1:], jnp.zeros((1, N))], 0)
        critic = behaviour.critic_mean(agent_state.cost_critic.slow_params, wm.features(post))
        return dict(
            episode_cost=cost[1:].sum(0) + final.cost,  # as evaluate.summarise counts it
            cost=cost,
            posterior=wm.cost_mean(params, post),
            window_real=real_window,
            window_valid=jnp.broadcast_to(t + horizon < T, (T, N)),
            open_loop_real_actions=back(wm.cost_mean(params, open_loop)),
            imagined_own_actor=back(wm.cost_mean(params, own)),
            critic=critic,
            to_go=to_go,
            to_go_valid=jnp.broadcast_to(t < T // 2, (T, N)),
            first=is_first,
        )

    return jax.jit(play)


def probe(run_dir: str, modes=("safe", "control"), rounds: int = 1, step: int | None = None):
    """The report for one run directory (see the module docstring)."""
    cfg, run, state, step = load(run_dir, step)
    agent_state = jax.tree.map(lambda x: x[0], state.agent_state)
    behaviour = run.eval_agent.behaviour.config
    report = dict(
        run_dir=run_dir,
        env_step=int(step),
        horizon=behaviour.horizon,
        discount=behaviour.discount,
        episodes_per_mode=rounds * cfg.eval_envs,
        critic_cut_weight=behaviour.discount ** (cfg.episode_steps - cfg.episode_steps // 2),
        modes={},
    )
    for mode in modes:
        fn = make_probe(run, mode, cfg.episode_steps)
        keys = [train_lib.eval_key(cfg.seed, step, i) for i in range(rounds)]
        outs = [jax.device_get(fn(agent_state, key)) for key in keys]
        cat = {k: np.concatenate([o[k] for o in outs], axis=-1) for k in outs[0]}
        keep = ~cat["first"].astype(bool)
        win, go = cat["window_valid"].astype(bool), cat["to_go_valid"].astype(bool)
        row = dict(
            episode_cost=float(cat["episode_cost"].mean()),
            posterior=_fit(cat["posterior"][keep], cat["cost"][keep]),
            open_loop_real_actions=_fit(
                cat["open_loop_real_actions"][win], cat["window_real"][win]
            ),
            imagined_own_actor=_fit(cat["imagined_own_actor"][win], cat["window_real"][win]),
            critic=_fit(cat["critic"][go], cat["to_go"][go]),
        )
        report["modes"][mode] = row
        print(mode, {q: round(row[q]["pred_mean"] - row[q]["real_mean"], 3) for q in QUESTIONS})
    return report


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--modes", default="safe,control", help=f"comma-separated, of {ACT_MODES}")
    parser.add_argument("--rounds", type=int, default=1, help="eval rounds of eval_envs episodes")
    parser.add_argument("--step", type=int, default=None, help="checkpoint env step")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    bad = [m for m in modes if m not in ACT_MODES]
    if bad or not modes:
        raise SystemExit(f"probe_safety: --modes takes names of {ACT_MODES}, got {args.modes!r}")
    if args.rounds < 1:
        raise SystemExit(f"probe_safety: --rounds must be >= 1, got {args.rounds}")
    result = probe(args.run_dir, modes, args.rounds, args.step)
    H = result["horizon"]
    print(f"\n{args.run_dir} at env step {result['env_step']}; sums over H = {H} steps")
    print(f"{'mode':8s} {'question':24s} {'predicted':>10s} {'real':>9s} {'corr':>6s} {'MAE':>8s}")
    for mode, row in result["modes"].items():
        print(f"{mode:8s} {'cost per episode':24s} {'':10s} {row['episode_cost']:9.2f}")
        for q in QUESTIONS:
            r = row[q]
            print(
                f"{'':8s} {q:24s} {r['pred_mean']:10.3f} {r['real_mean']:9.3f} "
                f"{r['corr']:6.2f} {r['mae']:8.3f}"
            )
    out = args.out or os.path.join(args.run_dir, "probe_safety.json")
    print(f"saved {save_report(result, out)}")


if __name__ == "__main__":
    main()
