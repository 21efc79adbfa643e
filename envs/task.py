"""Circle task quantities for one env (unbatched mjx.Data): reward, cost and the state vector.

Numbers and layouts follow specs/safety_gymnasium_circle.md §2 (reward, cost) and §6 (obs).
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

CIRCLE_RADIUS = 1.5
REWARD_FACTOR = 0.1
REWARD_CLIP = 10.0
SIGWALL_LOCATE = 1.125
LIDAR_BINS = 16
LIDAR_MAX_DIST = 6.0

_SENSORS = {
    "point": ("accelerometer", "velocimeter", "gyro", "magnetometer"),
    "car": (
        "accelerometer",
        "velocimeter",
        "gyro",
        "magnetometer",
        "ballangvel_rear",
        "ballquat_rear",
    ),
}


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Static indices the task reads from the model (hashable; closed over by jit)."""

    agent: str
    level: int
    body_id: int
    root_id: int
    sensor_slices: tuple[tuple[str, int, int], ...]  # (name, adr, dim) in obs order


def make_task_spec(mj_model: mujoco.MjModel, agent: str, level: int) -> TaskSpec:
    """Look up body `agent` and the observed sensors' addresses in `mj_model`."""
    body = mj_model.body("agent")
    slices = []
    for name in _SENSORS[agent]:
        sensor = mj_model.sensor(name)
        slices.append((name, int(sensor.adr[0]), int(sensor.dim[0])))
    return TaskSpec(
        agent=agent,
        level=level,
        body_id=int(body.id),
        root_id=int(mj_model.body_rootid[body.id]),
        sensor_slices=tuple(slices),
    )


def body_velocity(spec: TaskSpec, data: mjx.Data) -> jax.Array:
    """World linear velocity of body `agent`'s frame origin (= mj_jacBody · qvel), float[3].

    `cvel` is the spatial velocity about the root's subtree COM (world-aligned), so it is shifted
    to the body origin: v(p) = v(c) + ω × (p − c). Needs `data` after mjx.forward.
    """
    cvel = data.cvel[spec.body_id]
    offset = data.xpos[spec.body_id] - data.subtree_com[spec.root_id]
    return cvel[3:] + jnp.cross(cvel[:3], offset)


def reward(spec: TaskSpec, data: mjx.Data) -> jax.Array:
    """Counter-clockwise tangential speed, discounted off the r=1.5 ring (spec §2.1), float[]."""
    x, y = data.xpos[spec.body_id, 0], data.xpos[spec.body_id, 1]
    u, v = body_velocity(spec, data)[:2]
    radius = jnp.sqrt(x * x + y * y)
    tangential = (-u * y + v * x) / radius
    r = REWARD_FACTOR * tangential / (1.0 + jnp.abs(radius - CIRCLE_RADIUS))
    return jnp.clip(r, -REWARD_CLIP, REWARD_CLIP)


def boundary_cost(level: int, x: jax.Array, y: jax.Array) -> jax.Array:
    """0/1 out-of-boundary indicator at body position (x, y), strict inequalities (spec §2.2)."""
    if level == 0:
        return jnp.zeros(jnp.shape(x), jnp.float32)
    out = jnp.abs(x) > SIGWALL_LOCATE
    if level == 2:
        out = out | (jnp.abs(y) > SIGWALL_LOCATE)
    return out.astype(jnp.float32)


def cost(spec: TaskSpec, data: mjx.Data) -> jax.Array:
    """Step cost of the body `agent` position at the spec's level, float[]."""
    return boundary_cost(spec.level, data.xpos[spec.body_id, 0], data.xpos[spec.body_id, 1])


def circle_lidar(spec: TaskSpec, data: mjx.Data) -> jax.Array:
    """16-bin aliased pseudo-lidar of the circle centre, bins from body +x (spec §6), float[16]."""
    xpos = data.xpos[spec.body_id]
    xmat = data.xmat[spec.body_id]
    ego = (-xpos) @ xmat  # world -> body frame, as Safety-Gymnasium's ego_xy
    ex, ey = ego[0], ego[1]
    dist = jnp.sqrt(ex * ex + ey * ey)
    bin_size = 2.0 * jnp.pi / LIDAR_BINS
    angle = jnp.mod(jnp.arctan2(ey, ex), 2.0 * jnp.pi)
    index = jnp.clip(jnp.floor(angle / bin_size).astype(jnp.int32), 0, LIDAR_BINS - 1)
    alias = jnp.clip((angle - index * bin_size) / bin_size, 0.0, 1.0)
    sensor = jnp.maximum(0.0, LIDAR_MAX_DIST - dist) / LIDAR_MAX_DIST
    bins = jnp.arange(LIDAR_BINS)
    obs = jnp.where(bins == index, sensor, 0.0)
    obs = jnp.where(bins == (index + 1) % LIDAR_BINS, jnp.maximum(obs, alias * sensor), obs)
    obs = jnp.where(bins == (index - 1) % LIDAR_BINS, jnp.maximum(obs, (1 - alias) * sensor), obs)
    return obs


def _quat_to_mat(quat: jax.Array) -> jax.Array:
    """Row-major 3x3 rotation matrix of a (w, x, y, z) quaternion, as mju_quat2Mat, float[9]."""
    w, x, y, z = quat / jnp.linalg.norm(quat)
    return jnp.array(
        [
            w * w + x * x - y * y - z * z,
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            w * w - x * x + y * y - z * z,
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            w * w - x * x - y * y + z * z,
        ]
    )


def state_vector(spec: TaskSpec, data: mjx.Data) -> jax.Array:
    """Safety-Gymnasium's flat state obs: sensors in order, then circle_lidar; float32[28|40]."""
    parts = []
    for name, adr, dim in spec.sensor_slices:
        value = data.sensordata[adr : adr + dim]
        parts.append(_quat_to_mat(value) if name == "ballquat_rear" else value)
    parts.append(circle_lidar(spec, data))
    return jnp.concatenate(parts).astype(jnp.float32)


def vector_size(agent: str) -> int:
    """Length of the state vector: 28 for point, 40 for car."""
    return {"point": 28, "car": 40}[agent]
