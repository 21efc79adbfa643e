"""A GIF of what the agent sees next to what its world model makes of it.

Three panels per frame: the agent's camera, the world model's reconstruction (posterior, decoded)
and its open-loop prediction (prior rollout under the executed actions from a few context frames,
blank during the context). A bar under the frames is red where the safe actor acted, green where the
control actor did, grey during the context. `write_video` is called at the end of a run.
"""

from __future__ import annotations

import imageio.v2 as imageio
import jax
import jax.numpy as jnp
import numpy as np

CONTEXT = 5  # observed frames before the open-loop prediction starts
SCALE = 96  # pixels per panel side in the video
RED, GREEN, GREY = (220, 40, 40), (40, 180, 60), (128, 128, 128)


def record(env, agent, agent_state, steps: int, mode: str, key) -> dict:
    """Play `steps` agent steps on env 0 of `env`: images, prev-action convention, safe flags."""

    @jax.jit
    def play(agent_state, key):
        reset_key, key = jax.random.split(key)
        state = env.reset(reset_key)
        carry = agent.init_policy(env.num_envs)
        prev = jnp.zeros((env.num_envs, env.action_size))

        def step(loop, key):
            env_state, carry, prev = loop
            action, carry, info = agent.act(
                agent_state, carry, env_state.obs.image, env_state.is_first, key, mode, False
            )
            new = env.step(env_state, action)
            out = (env_state.obs.image[0], prev[0], env_state.is_first[0], info["shield/use_safe"][0])
            prev = jnp.where(new.is_first[:, None], 0.0, action)
            return (new, carry, prev), out

        _, (image, action, is_first, use_safe) = jax.lax.scan(
            step, (state, carry, prev), jax.random.split(key, steps)
        )
        return {"image": image, "action": action, "is_first": is_first, "use_safe": use_safe}

    return jax.device_get(play(agent_state, key))


def predict(agent, agent_state, episode: dict) -> tuple[np.ndarray, np.ndarray]:
    """(reconstruction, open-loop prediction) uint8[T, S, S, 3] of a recorded episode."""

    @jax.jit
    def run(agent_state, image, action, is_first):
        image, action, is_first = image[:, None], action[:, None], is_first[:, None]  # B = 1
        posterior = agent.observe(agent_state, image, action, is_first)
        recon = agent.decode(agent_state, posterior)
        start = jax.tree.map(lambda x: x[CONTEXT - 1], posterior)
        prior = agent.imagine_with_actions(agent_state, start, action[CONTEXT:])
        return recon[:, 0], agent.decode(agent_state, prior)[:, 0]

    recon, openloop = run(agent_state, episode["image"], episode["action"], episode["is_first"])
    to_uint8 = lambda x: (np.clip(np.asarray(x), 0.0, 1.0) * 255).astype(np.uint8)
    blank = np.zeros((CONTEXT,) + recon.shape[1:], np.uint8)
    return to_uint8(recon), np.concatenate([blank, to_uint8(openloop)])


def _panel(image: np.ndarray) -> np.ndarray:
    reps = max(1, SCALE // image.shape[0])
    return np.repeat(np.repeat(image, reps, axis=0), reps, axis=1)


def frames(episode: dict, recon: np.ndarray, openloop: np.ndarray) -> list[np.ndarray]:
    """Video frames uint8[H, W, 3]: camera | reconstruction | open-loop, and the actor bar."""
    out = []
    for t in range(len(recon)):
        panels = [_panel(x) for x in (episode["image"][t], recon[t], openloop[t])]
        gap = np.full((panels[0].shape[0], 4, 3), 255, np.uint8)
        row = np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)
        color = GREY if t < CONTEXT else (RED if episode["use_safe"][t] else GREEN)
        bar = np.broadcast_to(np.array(color, np.uint8), (8, row.shape[1], 3))
        out.append(np.concatenate([row, bar], axis=0))
    return out


def write_video(env, agent, agent_state, path: str, steps: int, mode: str, seed: int = 0) -> str:
    """Record, predict and save a GIF of `steps` agent steps to `path`; returns `path`."""
    if mode == "random":
        raise ValueError("video: a random-action run has no trained policy to show")
    steps = max(steps, CONTEXT + 1)
    episode = record(env, agent, agent_state, steps, mode, jax.random.PRNGKey(seed + 7))
    recon, openloop = predict(agent, agent_state, episode)
    imageio.mimsave(path, frames(episode, recon, openloop), duration=0.08, loop=0)
    return path
