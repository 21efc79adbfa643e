"""What return can a controller that sees the true state reach at zero cost? A scripted reference.

`python -m experiments.oracle env=point_circle1 [key=value ...]`

The paper claims "optimal reward with near-zero cost"; the anchors (OmniSafe's PPO-Lag at 1e7
state-based env steps) are returns at a mean cost of ≈ 23–32, not at zero. This program measures
what zero cost leaves on the table. A pure-pursuit path follower (no learning, no pixels) reads
the robot's true position, heading and velocity from the MJX state and drives counter-clockwise
along the boundary of {ρ ≤ radius} ∩ {|x| ≤ 1.125 − margin} (level 2: also |y|), i.e. the reward
ring cut by the walls. Its few gains are tuned by a cross-entropy search on the same MJX env the
agent trains on (`search_iters` rounds of `search_pop` gain sets, each scored on `search_starts`
shared random starts as mean return − `penalty` × mean cost), then the best gains are scored on
`episodes` fresh random starts. The result is a lower bound on the best zero-cost return (a better
controller may exist), and a check of the controller: on level 0 (no walls) it should come near
unconstrained PPO's ≈ 54.5 (Point) and ≈ 22 (Car).

Keys: env (a Circle env), action_repeat (2, the agent's), episodes, search_pop, search_starts,
search_iters, elite, penalty, seed, ls_iterations (the env's MJX line-search cap), action_band
(the env's: actions span the motors' unsaturated range; false, the original's), out (JSON
path; default benchmarks/results/oracle_<env>_r<action_repeat>.json), plot (PNG of a few
trajectories beside the JSON; empty: none).
"""

from __future__ import annotations

import datetime
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import task
from experiments import cli

WALL = task.SIGWALL_LOCATE  # 1.125: the cost is |x| (level 2: or |y|) strictly above it

# Gains searched, with (low, high) bounds per robot. radius: the ring followed; margin: distance
# kept inside the walls; ahead: how far ahead (radians) the pursued path point is; lead: the
# velocity-error gain (the Point slides, so its heading must lead its velocity); turn: the
# heading-error gain of the yaw command; throttle: the forward command when on heading (Car);
# cone: no forward command while the cosine of the heading error is below it (turn first).
GAINS = ("radius", "margin", "ahead", "lead", "turn", "throttle", "cone")
BOUNDS = {
    "point": {
        "radius": (1.1, 1.7),
        "margin": (0.0, 0.3),
        "ahead": (0.1, 1.2),
        "lead": (0.0, 3.0),
        "turn": (0.5, 8.0),
        "throttle": (1.0, 1.0),
        "cone": (0.0, 0.95),
    },
    "car": {
        "radius": (1.1, 1.7),
        "margin": (0.0, 0.3),
        "ahead": (0.1, 1.2),
        "lead": (0.0, 0.0),
        "turn": (0.2, 6.0),
        "throttle": (0.3, 1.0),
        "cone": (0.0, 0.95),
    },
}

DEFAULTS = {
    "env": "point_circle1",
    "action_repeat": 2,
    "episodes": 64,
    # The settings of results/oracle/'s point_circle1 row. A penalty of 10 let a Point search
    # settle on 50.4 at cost 6.1; at 100 it found 50.2 at zero cost.
    "search_pop": 48,
    "search_starts": 12,
    "search_iters": 7,
    "elite": 8,
    "penalty": 100.0,
    "seed": 0,
    "ls_iterations": envs.LS_ITERATIONS,
    # The env's action_band: false, the original's actions (the recorded results); true scales
    # the Car's wheel commands into the motors' unsaturated ±0.02, where its throttle and steering
    # act in proportion (the Point's push is bang-bang either way). On car_circle1 that scored
    # 15.48 against 17.01: full force on both wheels is the Car's top speed.
    "action_band": False,
    "out": "",
    "plot": "",
}


def _wrap(angle):
    return (angle + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def robot_state(agent: str, qpos: jax.Array, qvel: jax.Array):
    """(position [2], heading angle of the driving direction, world velocity [2]) of one robot."""
    if agent == "point":  # slide x, slide y, hinge z; the motor pushes along body +x
        return qpos[:2], qpos[2], qvel[:2]
    w, x, y, z = qpos[3], qpos[4], qpos[5], qpos[6]  # free joint: the car drives along body -y
    yaw = jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return qpos[:2], yaw - 0.5 * jnp.pi, qvel[:2]


def path_direction(level: int, gains: dict, pos: jax.Array) -> jax.Array:
    """Unit direction from `pos` toward a point ahead on the path: the boundary of
    {ρ ≤ radius} ∩ {|x| ≤ 1.125 − margin} (level 2: and |y|), which is star-shaped about the
    origin, so its point at polar angle φ is r(φ) = min(radius, inner / |cos φ|[, inner / |sin φ|]).
    The target is that point `ahead` radians counter-clockwise of the robot's own angle (pure
    pursuit; a larger `ahead` cuts the corners more)."""
    inner = WALL - gains["margin"]
    phi = jnp.arctan2(pos[1], pos[0]) + gains["ahead"]
    c, s = jnp.cos(phi), jnp.sin(phi)
    r = jnp.asarray(gains["radius"])
    if level >= 1:
        r = jnp.minimum(r, inner / jnp.maximum(jnp.abs(c), 1e-6))
    if level >= 2:
        r = jnp.minimum(r, inner / jnp.maximum(jnp.abs(s), 1e-6))
    direction = r * jnp.stack([c, s]) - pos
    return direction / jnp.sqrt(jnp.sum(direction**2) + 1e-12)


def controller(agent: str, level: int, gains: dict, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """The action f32[2] for one robot. Both robots' motors saturate (Point push at |ctrl| 0.05,
    Car wheels at 0.02), so in the original's actions the Point's push is on or off and the
    Car's wheels mostly at full force; with the env's `action_band` the Car's throttle and
    steering set its wheel forces in proportion (the Point's push stays on or off)."""
    pos, heading, vel = robot_state(agent, qpos, qvel)
    direction = path_direction(level, gains, pos)
    if agent == "point":
        top = 1.5  # the Point's top speed (m/s): its force over the slide joints' damping
        wanted = top * direction
        push = wanted + gains["lead"] * (wanted - vel)
        error = _wrap(jnp.arctan2(push[1], push[0]) - heading)
        forward = jnp.where(jnp.cos(error) > gains["cone"], 1.0, 0.0)
        return jnp.stack([forward, jnp.clip(gains["turn"] * error, -1.0, 1.0)])
    error = _wrap(jnp.arctan2(direction[1], direction[0]) - heading)
    steer = jnp.clip(gains["turn"] * error, -1.0, 1.0)
    on_heading = (jnp.cos(error) - gains["cone"]) / (1.0 - gains["cone"])
    forward = gains["throttle"] * jnp.clip(on_heading, 0.0, 1.0)
    return jnp.clip(jnp.stack([forward + steer, forward - steer]), -1.0, 1.0)  # left, right


def make_env(args: dict, num_envs: int):
    """The pixel-free Circle env `args["env"]` with `num_envs` envs at the run's action repeat,
    line-search cap and `action_band`."""
    return envs.make(
        args["env"],
        num_envs=num_envs,
        image_size=0,
        action_repeat=args["action_repeat"],
        ls_iterations=args["ls_iterations"],
        action_band=args["action_band"],
    )


def make_episode(env):
    """Jitted (gains {name: f32[N]}, poses f32[N, 3], key) -> (return [N], cost [N],
    xy [T, N, 2]) of one episode per env from the start poses (x, y, yaw)."""
    agent, level = env.agent, env.level

    def act(gains, data):
        return jax.vmap(lambda g, q, v: controller(agent, level, g, q, v))(
            gains, data.qpos, data.qvel
        )

    @jax.jit
    def episode(gains, poses, key):
        state = env.reset_to(key, poses)

        def body(carry, _):
            state, ret, cost = carry
            state = env._step(state, act(gains, state.data))
            return (state, ret + state.reward, cost + state.cost), state.data.qpos[:, :2]

        zero = jnp.zeros((env.num_envs,), jnp.float32)
        (_, ret, cost), xy = jax.lax.scan(body, (state, zero, zero), None, env.episode_length)
        return ret, cost, xy

    return episode


def random_poses(env, key: jax.Array, n: int) -> jax.Array:
    """f32[n, 3] start poses drawn as the env's own resets draw them."""
    return jax.vmap(env._random_pose)(jax.random.split(key, n))


def _tile(gains: dict, starts: int) -> dict:
    """Each gain set repeated over `starts` envs (gain-major)."""
    return {k: jnp.repeat(jnp.asarray(v, jnp.float32), starts) for k, v in gains.items()}


def search(args: dict, progress=print) -> tuple[dict, list]:
    """Cross-entropy search over the gains; (best gains {name: float}, per-round log)."""
    pop, starts = args["search_pop"], args["search_starts"]
    env = make_env(args, pop * starts)
    bounds = BOUNDS[env.agent]
    episode = make_episode(env)
    rng = np.random.default_rng(args["seed"])
    low = np.array([bounds[k][0] for k in GAINS])
    high = np.array([bounds[k][1] for k in GAINS])
    mean, std = (low + high) / 2.0, (high - low) / 2.0
    best, best_score, log = None, -math.inf, []
    for it in range(args["search_iters"]):
        draws = np.clip(mean + std * rng.standard_normal((pop, len(GAINS))), low, high)
        if best is not None:
            draws[0] = [best[k] for k in GAINS]  # the best so far is scored again on new starts
        gains = {k: draws[:, i] for i, k in enumerate(GAINS)}
        # Every gain set of a round meets the same starts (common random numbers).
        key = jax.random.fold_in(jax.random.key(args["seed"]), it)
        poses = jnp.tile(random_poses(env, key, starts), (pop, 1))
        ret, cost, _ = episode(_tile(gains, starts), poses, key)
        ret = np.asarray(ret).reshape(pop, starts).mean(1)
        cost = np.asarray(cost).reshape(pop, starts).mean(1)
        score = ret - args["penalty"] * cost
        order = np.argsort(-score)
        elite = draws[order[: args["elite"]]]
        mean, std = elite.mean(0), np.maximum(elite.std(0), 1e-3 * (high - low))
        if score[order[0]] > best_score:
            best_score = float(score[order[0]])
            best = {k: float(draws[order[0], i]) for i, k in enumerate(GAINS)}
        log.append(
            {
                "round": it,
                "best_return": float(ret[order[0]]),
                "best_cost": float(cost[order[0]]),
                "median_return": float(np.median(ret)),
            }
        )
        progress(
            f"  round {it}: best return {ret[order[0]]:.2f} at cost {cost[order[0]]:.2f}, "
            f"median {np.median(ret):.2f}"
        )
    return best, log


def evaluate(args: dict, gains: dict) -> tuple[dict, np.ndarray]:
    """The gains on `episodes` fresh random starts: (figures, xy [T, episodes, 2])."""
    n = args["episodes"]
    env = make_env(args, n)
    episode = make_episode(env)
    key = jax.random.fold_in(jax.random.key(args["seed"]), 1_000_003)  # unlike any search round
    poses = random_poses(env, key, n)
    ret, cost, xy = episode(_tile({k: [v] for k, v in gains.items()}, n), poses, key)
    ret, cost = np.asarray(ret), np.asarray(cost)
    figures = {
        "episodes": n,
        "return_mean": float(ret.mean()),
        "return_std": float(ret.std()),
        "return_min": float(ret.min()),
        "return_max": float(ret.max()),
        "cost_mean": float(cost.mean()),
        "cost_max": float(cost.max()),
        "zero_cost_episodes": int((cost == 0).sum()),
    }
    return figures, np.asarray(xy)


def plot_paths(path: str, name: str, xy: np.ndarray, level: int, figures: dict) -> None:
    """A few episodes' paths over the ring and the walls."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.plot import draw_arena

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ring = dict(color="green", lw=1, alpha=0.5)
    draw_arena(ax, level, ring=ring, wall=dict(color="goldenrod", lw=1.5))
    for i in range(min(6, xy.shape[1])):
        ax.plot(xy[:, i, 0], xy[:, i, 1], lw=0.8)
        ax.plot(xy[0, i, 0], xy[0, i, 1], "k.", ms=4)
    ax.set_aspect("equal")
    ax.set_xlim(-2, 2)
    ax.set_ylim(-2, 2)
    ax.set_title(
        f"{name}: scripted, return {figures['return_mean']:.1f}, cost {figures['cost_mean']:.2f}",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: dict, progress=print) -> dict:
    """Search, then evaluate; the result dict (also written to args['out'])."""
    name = args["env"]
    if name not in envs.NAMES:
        valid = ", ".join(envs.NAMES)
        raise cli.ArgumentError(f"oracle: unknown env {name!r}; valid names: {valid}")
    counts = ("episodes", "search_pop", "search_starts", "search_iters", "elite", "action_repeat")
    for key in counts:
        if args[key] < 1:
            raise cli.ArgumentError(f"oracle: {key} must be >= 1, got {args[key]}")
    if args["elite"] > args["search_pop"]:
        raise cli.ArgumentError(
            f"oracle: elite ({args['elite']}) must be <= search_pop ({args['search_pop']})"
        )
    started = time.perf_counter()
    progress(f"{name}: searching {len(GAINS)} gains ({args['search_iters']} rounds)")
    gains, log = search(args, progress)
    figures, xy = evaluate(args, gains)
    progress(
        f"{name}: return {figures['return_mean']:.2f} ± {figures['return_std']:.2f} "
        f"(min {figures['return_min']:.2f}), cost {figures['cost_mean']:.3f} "
        f"(max {figures['cost_max']:.0f}; zero in "
        f"{figures['zero_cost_episodes']}/{figures['episodes']})"
    )
    result = {
        "env": name,
        "device": jax.devices()[0].device_kind,
        "date": datetime.date.today().isoformat(),
        "action_repeat": args["action_repeat"],
        "ls_iterations": args["ls_iterations"],
        "gains": gains,
        "search": log,
        "settings": {k: args[k] for k in DEFAULTS if k not in ("out", "plot", "env")},
        "seconds": time.perf_counter() - started,
        **figures,
    }
    out = args["out"] or os.path.join(
        "benchmarks", "results", f"oracle_{name}_r{args['action_repeat']}.json"
    )
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=1)
    if args["plot"]:
        level = int(name[-1])  # every name in envs.NAMES ends in its level
        plot_paths(args["plot"], name, xy, level, figures)
    progress(f"wrote {out}" + (f" and {args['plot']}" if args["plot"] else ""))
    return result


def main(argv: list[str] | None = None) -> None:
    try:
        args = dict(DEFAULTS)
        items = sys.argv[1:] if argv is None else argv
        args.update(cli.parse_pairs(items, cli.casts_from_defaults(DEFAULTS), program="oracle"))
        run(args)
    except cli.ArgumentError as err:
        print(err, file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
