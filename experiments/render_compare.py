"""Compare the JAX ray caster with Safety-Gymnasium's recorded 64x64 `vision` frames.

Puts each model into recorded states, renders them, classes every pixel of both images (sky, floor
inside the circle, floor outside, wall, robot), prints the class agreement per robot and level, and
writes side-by-side PNGs (ours | original, 4x nearest) to
docs/images/render_<agent>_circle<level>.png.

    python -m experiments.render_compare [--out docs/images] [--policies smooth random drive]
"""

import argparse
import os

import jax
import mujoco
import numpy as np
from mujoco import mjx
from PIL import Image

from envs.assets import load_model
from envs.render import make_renderer

REFERENCE = os.path.join(
    os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
    "shared",
    "reference",
    "safety_gymnasium",
)
CLASS_NAMES = ("sky", "floor_in", "floor_out", "wall", "robot")


def load_recording(agent: str, level: int, policy: str, seed: int) -> dict:
    """Arrays of one recorded trajectory (`{agent}_circle{level}_{policy}_s{seed}.npz`)."""
    path = os.path.join(REFERENCE, f"{agent}_circle{level}_{policy}_s{seed}.npz")
    with np.load(path) as rec:
        return {k: rec[k] for k in rec.files}


def recorded_data(mj_model: mujoco.MjModel, rec: dict, t: int) -> mujoco.MjData:
    """MjData with body `agent` at the recorded world pose of step t (forward kinematics done)."""
    data = mujoco.MjData(mj_model)
    xpos, xmat = rec["xpos"][t], rec["xmat"][t]
    if str(rec["agent"]).lower() == "point":
        # The original's Point qpos is relative to its rotated start frame; ours is world x, y, yaw.
        data.qpos[:] = [xpos[0], xpos[1], np.arctan2(xmat[3], xmat[0])]
    else:
        # Same layout as ours: free joint (7), left and right wheel hinges, rear ball quaternion.
        data.qpos[:] = rec["qpos"][t]
    mujoco.mj_forward(mj_model, data)
    return data


def classify(image: np.ndarray) -> np.ndarray:
    """Class index int8[..., H, W] (see CLASS_NAMES) of each pixel of uint8[..., H, W, 3] frames."""
    rgb = image.astype(np.int32)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    top = rgb.max(-1)
    cls = np.full(image.shape[:-1], 2, np.int8)  # floor outside the circle, the bright default
    cls[g > r + 10] = 1  # the green disc tints the floor inside the circle
    # Blue pointarrow / bumpers (and their purple edges) and the red sphere / chassis.
    robot = ((b > r + 40) & (b > g + 30)) | ((r > 100) & (g < 90))
    cls[robot] = 4
    # The sky seen through a sigwall is a dark yellow, about (24, 24, 1).
    cls[(top >= 12) & (top < 100) & (2 * b < np.minimum(r, g))] = 3
    cls[top < 12] = 0
    return cls


def agreement(ours: np.ndarray, original: np.ndarray) -> float:
    """Fraction of pixels whose class agrees between two uint8[..., H, W, 3] image stacks."""
    return float(np.mean(classify(ours) == classify(original)))


def render_recording(batch_render, mj_model: mujoco.MjModel, rec: dict) -> np.ndarray:
    """Our uint8[F, H, W, 3] frames at the recorded times; batch_render = jit(vmap(render))."""
    datas = [mjx.put_data(mj_model, recorded_data(mj_model, rec, int(t))) for t in rec["frame_t"]]
    return np.asarray(batch_render(jax.tree.map(lambda *x: np.stack(x), *datas)))


def side_by_side(ours: np.ndarray, original: np.ndarray, scale: int = 4) -> np.ndarray:
    """Two (ours | original) pairs per row (even count), upscaled `scale`x by nearest: uint8."""
    gap = np.full((ours.shape[1], 2, 3), 128, np.uint8)
    rows = [np.concatenate([a, gap, b], 1) for a, b in zip(ours, original, strict=True)]
    wide = np.full((ours.shape[1], 6, 3), 255, np.uint8)
    pairs = [np.concatenate([rows[i], wide, rows[i + 1]], 1) for i in range(0, len(rows) - 1, 2)]
    grid = np.concatenate(pairs, 0)
    return grid.repeat(scale, 0).repeat(scale, 1)


def main() -> None:
    """Print class agreements for every robot and level and write the comparison PNGs."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/images")
    parser.add_argument("--policies", nargs="+", default=["smooth", "random", "drive"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--supersample", type=int, default=1)
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for agent in ("point", "car"):
        for level in (0, 1, 2):
            mj_model = load_model(agent, level)
            render = make_renderer(mj_model, 64, level, supersample=args.supersample)
            batch_render = jax.jit(jax.vmap(render))
            ours_all, orig_all = [], []
            for policy in args.policies:
                for seed in args.seeds:
                    rec = load_recording(agent, level, policy, seed)
                    ours_all.append(render_recording(batch_render, mj_model, rec))
                    orig_all.append(rec["frames"])
            ours, orig = np.concatenate(ours_all), np.concatenate(orig_all)
            diff = np.abs(ours.astype(np.int32) - orig.astype(np.int32))
            print(
                f"{agent}_circle{level}: {len(ours)} frames, class agreement "
                f"{agreement(ours, orig):.4f}, mean |diff| {diff.mean():.2f}/255"
            )
            # The first two trajectories' frames at t = 0, 100, 200, 300 show floor, walls, robot.
            pick = [0, 4, 8, 12, 21, 25, 29, 33]
            png = side_by_side(ours[pick], orig[pick])
            Image.fromarray(png).save(os.path.join(args.out, f"render_{agent}_circle{level}.png"))


if __name__ == "__main__":
    main()
