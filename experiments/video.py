"""A GIF of what the agent sees next to what its world model makes of it.

Three panels per frame: the agent's camera, the world model's reconstruction (posterior, decoded)
and its open-loop prediction (prior rollout under the executed actions from a few context frames,
blank during the context). A bar under the frames is red where the safe actor acted, green where the
control actor did, grey during the context. `write_video` is called at the end of a run.
"""

from __future__ import annotations

import imageio.v2 as imageio
import jax
import numpy as np

CONTEXT = 5  # observed frames before the open-loop prediction starts
SCALE = 96  # pixels per panel side in the video
RED, GREEN, GREY = (220, 40, 40), (40, 180, 60), (128, 128, 128)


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


def write_video(agent, agent_state, recording, path: str, steps: int) -> str:
    """Save a GIF of the first `steps` eval steps of env 0 (an `EvalStep` on host) to `path`."""
    steps = max(CONTEXT + 1, min(steps, len(recording.frame)))
    episode = {
        "image": np.asarray(recording.frame[:steps]),
        "action": np.asarray(recording.frame_action[:steps], np.float32),
        "is_first": np.asarray(recording.frame_first[:steps]),
        "use_safe": np.asarray(recording.use_safe[:steps, 0]),
    }
    recon, openloop = predict(agent, agent_state, episode)
    imageio.mimsave(path, frames(episode, recon, openloop), duration=0.08, loop=0)
    return path
