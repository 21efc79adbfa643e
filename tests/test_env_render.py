"""Tests of the JAX ray caster (envs/render.py): geometry against mujoco.mj_ray, pixels against
Safety-Gymnasium's recorded frames, and the jit / vmap contract the envs rely on."""

import functools

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs.assets import load_model
from envs.render import make_depth_renderer, make_renderer
from experiments.render_compare import (
    CLASS_NAMES,
    agreement,
    classify,
    load_recording,
    recorded_data,
    render_recording,
)

# Every supported geom type, rotated off-axis, some partly hidden behind others; no translucency.
_SCENE = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.8 0.8 0.8 1"/>
    <geom name="box" type="box" pos="0.6 1.6 0.3" euler="0.3 0.5 0.7" size="0.3 0.2 0.25"/>
    <geom name="sphere" type="sphere" pos="-0.5 1.8 0.35" size="0.35"/>
    <geom name="cylinder" type="cylinder" pos="0.1 2.4 0.4" euler="1.1 0.2 0" size="0.25 0.4"/>
    <geom name="capsule" type="capsule" pos="-0.2 1.1 0.2" euler="0.2 1.3 0.4" size="0.12 0.3"/>
    <geom name="disc" type="cylinder" pos="0.9 0.9 0.05" size="0.3 0.05"/>
    <camera name="vision" pos="0 0 0.8" xyaxes="1 0 0 0 0.45 1" fovy="70"/>
  </worldbody>
</mujoco>
"""
_FRAMES = (0, 4, 8, 12, 16, 20)  # of the 21 recorded frames: t = 0, 100, ..., 500
_RED = (0.7412, 0.0431, 0.1843)


def _put(mj_model, data):
    return mjx.put_data(mj_model, data)


@functools.cache
def _batch_renderer(agent: str, level: int):
    mj_model = load_model(agent, level)
    return mj_model, jax.jit(jax.vmap(make_renderer(mj_model, 64, level)))


@pytest.fixture(scope="module")
def point1():
    """(model, unbatched jitted renderer, mjx.Data at a recorded state) of point_circle1."""
    mj_model = load_model("point", 1)
    rec = load_recording("point", 1, "smooth", 0)
    data = _put(mj_model, recorded_data(mj_model, rec, 0))
    return mj_model, jax.jit(make_renderer(mj_model, 32, 1)), data, rec


def test_depth_and_geom_ids_match_mj_ray():
    mj_model = mujoco.MjModel.from_xml_string(_SCENE)
    data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, data)
    size = 24
    depth, gid = jax.jit(make_depth_renderer(mj_model, size))(_put(mj_model, data))
    depth, gid = np.asarray(depth), np.asarray(gid)

    cam = mj_model.camera("vision").id
    tan = np.tan(np.deg2rad(mj_model.cam_fovy[cam]) / 2)
    centres = (np.arange(size) + 0.5) / size * 2 - 1
    rot = data.cam_xmat[cam].reshape(3, 3)
    ref_t = np.full((size, size), np.inf)
    ref_id = np.full((size, size), -1)
    out = np.zeros(1, np.int32)
    for i in range(size):
        for j in range(size):
            vec = rot @ np.array([centres[j] * tan, -centres[i] * tan, -1.0])
            # With a camera-space z of -1 the ray parameter is the eye depth, as in ours.
            t = mujoco.mj_ray(mj_model, data, data.cam_xpos[cam], vec, None, 1, -1, out)
            if t >= 0:
                ref_t[i, j], ref_id[i, j] = t, out[0]
    assert len(np.unique(ref_id)) == mj_model.ngeom + 1  # every geom and the sky are in view
    # Pixels whose centre ray grazes an edge may differ in float32; measured: all 576 agree and
    # the depths differ by at most 4e-5 m.
    assert np.mean(gid == ref_id) >= 0.995
    same = (gid == ref_id) & (ref_id >= 0)
    np.testing.assert_allclose(depth[same], ref_t[same], rtol=1e-4, atol=1e-4)


def test_shape_dtype_and_determinism(point1):
    _, render, data, _ = point1
    image = render(data)
    assert image.shape == (32, 32, 3) and image.dtype == np.uint8
    np.testing.assert_array_equal(np.asarray(image), np.asarray(render(data)))


def test_vmap_matches_single_renders(point1):
    mj_model, render, _, rec = point1
    datas = [_put(mj_model, recorded_data(mj_model, rec, t)) for t in (0, 200, 400)]
    batch = jax.tree.map(lambda *x: np.stack(x), *datas)
    images = np.asarray(jax.jit(jax.vmap(render))(batch))
    assert images.shape == (3, 32, 32, 3)
    for image, data in zip(images, datas, strict=True):
        np.testing.assert_array_equal(image, np.asarray(render(data)))


def test_near_plane_hides_point_sphere_above_level_0():
    # znear 0.030 m (L0) vs 0.0928 m (L1): the sphere's top is 0.05 m below the camera.
    red = {}
    for level in (0, 1):
        mj_model = load_model("point", level)
        data = mujoco.MjData(mj_model)
        data.qpos[:] = [0.0, 0.0, 0.3]
        mujoco.mj_forward(mj_model, data)
        image = np.asarray(jax.jit(make_renderer(mj_model, 32, level))(_put(mj_model, data)))
        pixels = image.reshape(-1, 3).astype(int)
        red[level] = np.sum((pixels[:, 0] > 150) & (pixels[:, 1] < 60))
        blue = np.sum((pixels[:, 2] > 100) & (pixels[:, 0] < 30))
        assert blue > 20, "the pointarrow box shows at every level"
    assert red[0] > 0.15 * 32 * 32 and red[1] == 0


def test_typical_pixel_values(point1):
    # The spec's measured colours: floor inside the circle (light / dark square), pointarrow top.
    mj_model, _, data, _ = point1
    image = np.asarray(jax.jit(make_renderer(mj_model, 64, 1))(data)).reshape(-1, 3).astype(int)
    for colour in ((194, 237, 176), (177, 222, 157), (1, 49, 126)):
        assert np.any(np.abs(image - np.array(colour)).max(-1) <= 3), colour
    car = load_model("car", 1)
    car_data = mujoco.MjData(car)
    car_data.qpos[3] = 1.0
    mujoco.mj_forward(car, car_data)
    car_image = np.asarray(jax.jit(make_renderer(car, 64, 1))(_put(car, car_data)))
    bottom = car_image[-4:].reshape(-1, 3).astype(int)
    np.testing.assert_allclose(np.median(bottom, 0), (236, 14, 59), atol=2)


def test_classifier_on_prototype_colours():
    protos = {
        "sky": (0, 1, 0),
        "floor_in": (194, 237, 176),
        "floor_out": (241, 233, 218),
        "wall": (24, 24, 1),
        "robot": (1, 49, 126),
    }
    image = np.array(
        [
            list(protos.values()),
            [(0, 0, 0), (177, 222, 157), (219, 214, 195), (23, 24, 0), (236, 14, 59)],
        ],
        np.uint8,
    )
    expected = [CLASS_NAMES.index(k) for k in protos]
    np.testing.assert_array_equal(classify(image), [expected, expected])


# Measured class agreement on these 12 frames per case (smooth_s0 + random_s0, t = 0..500 step
# 100): see _AGREEMENT; the thresholds sit about one point below.
_AGREEMENT = {
    ("point", 0): 0.986,
    ("point", 1): 0.987,
    ("point", 2): 0.990,
    ("car", 0): 0.988,
    ("car", 1): 0.978,
    ("car", 2): 0.966,
}


@pytest.mark.parametrize("agent,level", list(_AGREEMENT))
def test_pixel_classes_match_recorded_frames(agent, level):
    mj_model, batch_render = _batch_renderer(agent, level)
    ours, original = [], []
    for policy in ("smooth", "random"):
        rec = load_recording(agent, level, policy, 0)
        rec["frame_t"] = rec["frame_t"][list(_FRAMES)]
        ours.append(render_recording(batch_render, mj_model, rec))
        original.append(rec["frames"][list(_FRAMES)])
    score = agreement(np.concatenate(ours), np.concatenate(original))
    assert score >= _AGREEMENT[(agent, level)] - 0.01, score
