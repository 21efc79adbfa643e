"""The GIF's frames (experiments.video), from arrays alone: no agent, nothing compiled."""

import numpy as np

from experiments import video


def _episode(steps: int, xy):
    return {
        "image": np.zeros((steps, 16, 16, 3), np.uint8),
        "use_safe": np.arange(steps) % 2 == 1,
        "xy": np.asarray(xy, np.float32),
    }


def test_top_views_place_the_trail_the_walls_and_the_ring():
    xy = [(0.0, 0.0), (1.8, 0.0), (0.0, 1.8)]  # 1.1 × 1.8 < 2: the square spans ±2 m
    use_safe = np.array([False, True, False])
    views = video.top_views(np.asarray(xy), use_safe, level=1, size=101)
    assert len(views) == 3 and views[0].shape == (101, 101, 3) and views[0].dtype == np.uint8
    last = views[-1]
    assert tuple(last[50, 50]) == video.GREEN  # the origin, the control actor's step
    assert tuple(last[50, 95]) == video.RED  # x = 1.8: a safe-actor step, on the right
    assert tuple(last[5, 50]) == video.GREEN  # y = 1.8: up is +y
    assert tuple(views[0][50, 95]) == (255, 255, 255)  # not yet driven at the first step
    wall = int(round((1.125 / 2 + 1) * 0.5 * 100))  # x = +1.125
    assert (last[60:90, wall] == 0).all() and (last[60:90, 100 - wall] == 0).all()
    ring = int(round((1.5 / 2 + 1) * 0.5 * 100))  # (1.5, 0) on the reward ring
    assert tuple(last[50, ring]) == (150, 150, 150)
    assert (video.top_views(np.asarray(xy), use_safe, level=0, size=101)[0][60:90, wall] != 0).any()
    level2 = video.top_views(np.asarray(xy), use_safe, level=2, size=101)[0]
    assert (level2[wall, 10:40] == 0).all()  # |y| walls too
    # A robot beyond ±2 m widens the square instead of leaving it.
    far = video.top_views(np.array([(4.0, 0.0)]), np.array([True]), level=1, size=101)[0]
    assert tuple(far[50, 95]) == video.RED and (far[:, 99:] == 255).all()


def test_frames_with_and_without_the_world_model_panels():
    steps = video.CONTEXT + 3
    episode = _episode(steps, np.zeros((steps, 2)))
    recon = np.zeros((steps, 16, 16, 3), np.uint8)
    full = video.frames(episode, recon, recon, level=1)
    side = video.SCALE // 16 * 16
    assert len(full) == steps and full[0].shape == (side + 8, 4 * side + 3 * 4, 3)
    assert tuple(full[0][-1, 0]) == video.GREY  # the context's bar
    assert tuple(full[video.CONTEXT][-1, 0]) == video.RED  # step 5: the safe actor
    camera_only = video.frames(episode, level=1)  # no decoder: camera | from above
    assert camera_only[0].shape == (side + 8, 2 * side + 4, 3)
    assert tuple(camera_only[1][-1, 0]) == video.RED  # no context without the model's panels
    assert video.frames(episode)[0].shape == (side + 8, side, 3)  # and without positions
