"""A GIF of what the agent sees next to what its world model makes of it, and where it drives.

Panels per frame: the agent's camera, the world model's reconstruction (posterior, decoded), its
open-loop prediction (prior rollout under the executed actions from a few context frames, blank
during the context) and the arena from above (the reward ring dotted, the walls beyond which a
step costs in black, the robot's trail so far). A bar under the frames, and the trail, are red
where the safe actor acted and green where the control actor did; the bar is grey during the
context. `write_video` is called at the end of a run.

    python -m experiments.video RUN_DIR [--out GIF] [--steps N] [--step ENV_STEP]

draws one from a run's checkpoint (default the latest) or from an `experiments.export_params`
directory, on the run's first eval episode of env 0. An export without the decoder (its default)
gets the camera and the view from above only: the world-model panels need the decoder.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

if __package__ in (None, ""):  # `python experiments/video.py`
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import imageio.v2 as imageio  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

CONTEXT = 5  # observed frames before the open-loop prediction starts
SCALE = 96  # pixels per panel side in the video
RED, GREEN, GREY = (220, 40, 40), (40, 180, 60), (128, 128, 128)
DECODER = "world_model.params.decoder"  # the export part the world-model panels need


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
    reps = max(1, -(-SCALE // image.shape[0]))  # at least SCALE pixels
    return np.repeat(np.repeat(image, reps, axis=0), reps, axis=1)


def top_views(xy: np.ndarray, use_safe: np.ndarray, level: int, size: int) -> list[np.ndarray]:
    """uint8[size, size, 3] views from above, one per step: the arena (the reward ring dotted in
    grey; from level 1 the walls at |x| = 1.125, at level 2 |y| too, in black) and the trail
    of `xy` f32[T, 2] up to that step, red where `use_safe` bool[T], green elsewhere, the
    current position larger. The square spans ±2 m, or more when the robot goes further."""
    from envs import task

    xy = np.asarray(xy, np.float64)
    extent = max(2.0, 1.1 * float(np.abs(xy).max(initial=0.0)))
    to_px = lambda v: np.clip(np.round((v / extent + 1.0) * 0.5 * (size - 1)), 0, size - 1)
    col = to_px(xy[:, 0]).astype(int)
    row = to_px(-xy[:, 1]).astype(int)  # image rows grow downwards, y upwards
    base = np.full((size, size, 3), 255, np.uint8)
    theta = np.linspace(0.0, 2 * np.pi, 90, endpoint=False)
    ring = task.CIRCLE_RADIUS * np.stack([np.cos(theta), np.sin(theta)], -1)
    base[to_px(-ring[:, 1]).astype(int), to_px(ring[:, 0]).astype(int)] = 150
    for sign in (-1, 1) if level >= 1 else ():
        line = int(to_px(sign * task.SIGWALL_LOCATE))
        base[:, line] = 0
        if level >= 2:
            base[line, :] = 0
    views, canvas = [], base.copy()
    for t in range(len(xy)):
        color = np.array(RED if use_safe[t] else GREEN, np.uint8)
        canvas[max(row[t] - 1, 0) : row[t] + 1, max(col[t] - 1, 0) : col[t] + 1] = color
        view = canvas.copy()
        view[max(row[t] - 3, 0) : row[t] + 4, max(col[t] - 3, 0) : col[t] + 4] = color
        views.append(view)
    return views


def frames(
    episode: dict,
    recon: np.ndarray | None = None,
    openloop: np.ndarray | None = None,
    level: int | None = None,
) -> list[np.ndarray]:
    """Video frames uint8[H, W, 3]: camera | reconstruction | open-loop (when given) | the view
    from above (when `level` is given and the episode has "xy"), and the actor bar."""
    steps = len(episode["image"])
    tops = None
    if level is not None and episode.get("xy") is not None:
        tops = top_views(
            episode["xy"], episode["use_safe"], level, _panel(episode["image"][0]).shape[0]
        )
    context = CONTEXT if recon is not None else 0
    out = []
    for t in range(steps):
        panels = [_panel(episode["image"][t])]
        if recon is not None:
            panels += [_panel(recon[t]), _panel(openloop[t])]
        if tops is not None:
            panels.append(tops[t])
        gap = np.full((panels[0].shape[0], 4, 3), 255, np.uint8)
        row = np.concatenate([p for panel in panels for p in (gap, panel)][1:], axis=1)
        color = GREY if t < context else (RED if episode["use_safe"][t] else GREEN)
        bar = np.broadcast_to(np.array(color, np.uint8), (8, row.shape[1], 3))
        out.append(np.concatenate([row, bar], axis=0))
    return out


def write_video(
    agent,
    agent_state,
    recording,
    path: str,
    steps: int,
    level: int | None = None,
    decoder: bool = True,
) -> str:
    """Save a GIF of the first `steps` eval steps of env 0 (an `EvalStep` on host) to `path`:
    with the world-model panels if `decoder` (the agent state holds a trained decoder), with the
    view from above if `level` is given and the recording has positions."""
    steps = max(CONTEXT + 1, min(steps, len(recording.frame)))
    episode = {
        "image": np.asarray(recording.frame[:steps]),
        "action": np.asarray(recording.frame_action[:steps], np.float32),
        "is_first": np.asarray(recording.frame_first[:steps]),
        "use_safe": np.asarray(recording.use_safe[:steps, 0]),
        "xy": None if recording.xy is None else np.asarray(recording.xy[:steps, 0]),
    }
    recon, openloop = predict(agent, agent_state, episode) if decoder else (None, None)
    imageio.mimsave(path, frames(episode, recon, openloop, level), duration=0.08, loop=0)
    return path


def draw(run_dir: str, out: str | None = None, steps: int | None = None, step: int | None = None):
    """The GIF of `run_dir`'s checkpoint `step` (default the latest) or export: the run's first
    eval episode of env 0, its first `steps` agent steps (default the whole episode). Returns
    (path, whether the world-model panels are in it)."""
    from experiments import diagnose
    from experiments import export_params as export_lib

    cfg, run, state, step = diagnose.load(run_dir, step)
    if cfg.policy == "random":
        raise SystemExit(f"video: {run_dir} is a random-action run: there is no agent to draw")
    # (load has checked an export's files; whether it kept the decoder is in export.json)
    decoder = not (export_lib.is_export(run_dir) and export_lib.drops(run_dir, DECODER))
    one_round = dataclasses.replace(cfg, eval_episodes=cfg.eval_envs)
    _, recording = run.evaluate(one_round, state, step)
    out = out or os.path.join(run_dir, f"agent_{int(step)}.gif")
    agent_state = jax.tree.map(lambda x: x[0], state.agent_state)
    steps = len(recording.frame) if steps is None else steps
    write_video(run.eval_agent, agent_state, recording, out, steps, run.eval_env.level, decoder)
    return out, decoder


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--out", help="GIF path (default: RUN_DIR/agent_<env step>.gif)")
    parser.add_argument("--steps", type=int, help="agent steps (default: the whole episode)")
    parser.add_argument("--step", type=int, help="checkpoint env step")
    args = parser.parse_args(argv)
    if args.steps is not None and args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    path, decoder = draw(args.run_dir, args.out, args.steps, args.step)
    what = (
        "camera | reconstruction | open-loop | from above"
        if decoder
        else ("camera | from above (the export has no decoder for the world-model panels)")
    )
    print(f"video: {path} ({what})")


if __name__ == "__main__":
    main()
