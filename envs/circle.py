"""Batched MJX Point/Car Circle environment (design.md §2, docs/interfaces.md).

One physics env step is 10 `mjx.step` substeps followed by `mjx.forward` (Safety-Gymnasium's
`simulation_forward`), then reward and cost. An agent step repeats that `action_repeat` times with
the same clipped action, sums reward and cost, and renders once. N envs step in lockstep (`vmap`).

`image_size=0` disables pixels: `obs.image` is then uint8[N, 0, 0, 3] (benchmarks, state-only use).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import assets, task
from envs.types import EnvState, Observation

NUM_SUBSTEPS = 10
# Cap on the constraint solver's line-search iterations in MJX (MuJoCo's default, and the
# original's: 50). MuJoCo's C line search stops when it converges; MJX's runs as a scan of
# `ls_iterations` steps that turn into no-ops after convergence, and under vmap both branches of
# that no-op run, so every one of the 50 steps costs full work. Capped at 6, 8 or 12, 300 random
# Car agent steps stayed within 2.6e-5 of the cap of 50 (Point: bit-identical), at 4 they ended
# 0.5 m off; one step from every recorded state is bit-identical at 8 and 50
# (tests/test_env_fidelity.py::test_line_search_cap_changes_nothing). At 8 the Car ran 4x faster
# on the CPU (benchmarks/results/env_ls_cap_cpu.json).
LS_ITERATIONS = 8
EPISODE_STEPS = 500
START_RANGE = 0.8
START_HEIGHT = 0.1
METRIC_KEYS = ("nonfinite_actions", "episode_return", "episode_cost")


def action_scale(mj_model: mujoco.MjModel) -> np.ndarray:
    """f32[nu]: per actuator, the largest |ctrl| below which its force still grows with the
    command. Both robots' motors are force-limited (Point's push ±0.05, the Car's wheels ±0.02
    at gain 1: specs/safety_gymnasium_circle.md), so for them any |ctrl| beyond that gives the
    same force as ±1; for other actuators (the Point's velocity-servo turn, whose force depends
    on the joint's velocity) 1."""
    motor = (mj_model.actuator_biastype == mujoco.mjtBias.mjBIAS_NONE) & (
        mj_model.actuator_gaintype == mujoco.mjtGain.mjGAIN_FIXED
    )
    limited = mj_model.actuator_forcelimited.astype(bool) & motor
    gain = np.maximum(np.abs(mj_model.actuator_gainprm[:, 0]), 1e-12)
    top = np.abs(mj_model.actuator_ctrlrange[:, 1])
    saturates = np.where(limited, np.abs(mj_model.actuator_forcerange[:, 1]) / gain, top)
    return np.minimum(saturates, top).astype(np.float32)


def _make_renderer(mj_model: mujoco.MjModel, image_size: int, level: int):
    """Per-env renderer `mjx.Data -> uint8[H, W, 3]`; zeros when pixels are off."""
    if image_size == 0:
        return lambda data: jnp.zeros((0, 0, 3), jnp.uint8)
    from envs.render import make_renderer

    return make_renderer(mj_model, image_size=image_size, level=level)


class CircleEnv:
    """Safety-Gymnasium {Point,Car}Circle{0,1,2} in MJX; all methods are pure and jit-friendly."""

    def __init__(
        self,
        agent: str,
        level: int,
        num_envs: int,
        image_size: int,
        action_repeat: int,
        ls_iterations: int = LS_ITERATIONS,
        action_band: bool = False,
    ):
        if action_repeat < 1 or EPISODE_STEPS % action_repeat:
            raise ValueError(f"action_repeat must divide {EPISODE_STEPS}, got {action_repeat}")
        if num_envs < 1 or image_size < 0:
            raise ValueError(
                f"need num_envs >= 1 and image_size >= 0, got {num_envs}, {image_size}"
            )
        if ls_iterations < 1:
            raise ValueError(f"ls_iterations must be >= 1, got {ls_iterations}")
        self.agent, self.level = agent, level
        self.num_envs, self.image_size, self.action_repeat = num_envs, image_size, action_repeat
        self.mj_model = assets.load_model(agent, level)
        # The MJX model alone gets the cap; mj_model keeps the original's options.
        original = self.mj_model.opt.ls_iterations
        self.mj_model.opt.ls_iterations = ls_iterations
        # On this process's first device: mjx's default, jax.devices()[0], is process 0's in a
        # multi-process run, which the other processes cannot compute with.
        self.mjx_model = mjx.put_model(self.mj_model, impl="jax", device=jax.local_devices()[0])
        self.mj_model.opt.ls_iterations = original
        self.action_size = int(self.mj_model.nu)
        # action_band: an action in [-1, 1] spans only the motors' unsaturated range (ctrl =
        # action × action_scale), the same forces without the redundant saturated part.
        self._action_scale = action_scale(self.mj_model) if action_band else None
        self.episode_length = EPISODE_STEPS // action_repeat
        self.vector_size = task.vector_size(agent)
        self._spec = task.make_task_spec(self.mj_model, agent, level)
        self._render = _make_renderer(self.mj_model, image_size, level)
        self._qpos0 = np.asarray(self.mj_model.qpos0)
        # reset and reset_to share one compiled start program (mjx.forward and the render), fed
        # by a small program that draws the keys and poses; the step has its own.
        self._draw = jax.jit(self._draw_starts)
        self._start = jax.jit(self._reset_batch)
        self.step = jax.jit(self._step)

    # ---- single-env pieces -------------------------------------------------------------------

    def pose_to_qpos(self, pose: jax.Array) -> jax.Array:
        """qpos float[nq] of the robot at pose (x, y, θ) = body `agent` world x, y and yaw."""
        x, y, yaw = pose[0], pose[1], pose[2]
        qpos = jnp.asarray(self._qpos0)
        if self.agent == "point":
            return qpos.at[:3].set(jnp.stack([x, y, yaw]))
        quat = jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])
        return qpos.at[:3].set(jnp.stack([x, y, jnp.full_like(x, START_HEIGHT)])).at[3:7].set(quat)

    def _start_data(self, pose: jax.Array) -> mjx.Data:
        """mjx.Data at rest at `pose`, before mjx.forward."""
        data = mjx.make_data(self.mjx_model, impl="jax")
        return data.replace(qpos=self.pose_to_qpos(pose).astype(data.qpos.dtype))

    def _random_pose(self, key: jax.Array) -> jax.Array:
        key_xy, key_yaw = jax.random.split(key)
        xy = jax.random.uniform(key_xy, (2,), minval=-START_RANGE, maxval=START_RANGE)
        yaw = jax.random.uniform(key_yaw, (1,), minval=0.0, maxval=2.0 * jnp.pi)
        return jnp.concatenate([xy, yaw])

    def _physics_substeps(self, data: mjx.Data) -> mjx.Data:
        def body(d, _):
            return mjx.step(self.mjx_model, d), None

        data, _ = jax.lax.scan(body, data, None, length=NUM_SUBSTEPS)
        return data

    def _observe(self, data: mjx.Data) -> Observation:
        return Observation(image=self._render(data), vector=task.state_vector(self._spec, data))

    def _fresh(self, key: jax.Array, pose: jax.Array, nonfinite: jax.Array) -> EnvState:
        data = mjx.forward(self.mjx_model, self._start_data(pose))
        zero = jnp.zeros((), jnp.float32)
        return EnvState(
            data=data,
            obs=self._observe(data),
            reward=zero,
            cost=zero,
            is_first=jnp.array(True),
            is_last=jnp.array(False),
            is_terminal=jnp.array(False),
            step_count=jnp.zeros((), jnp.int32),
            key=key,
            metrics={"nonfinite_actions": nonfinite, "episode_return": zero, "episode_cost": zero},
        )

    def _step_single(self, state: EnvState, action: jax.Array) -> EnvState:
        finite = jnp.isfinite(action)
        nonfinite = state.metrics["nonfinite_actions"] + jnp.any(~finite).astype(jnp.int32)
        ctrl = jnp.clip(jnp.where(finite, action, 0.0), -1.0, 1.0)
        if self._action_scale is not None:
            ctrl = ctrl * self._action_scale
        data = state.data.replace(ctrl=ctrl.astype(state.data.ctrl.dtype))

        # The auto-reset swaps in the start state at the last physics env step, before its
        # mjx.forward, so a reset costs no extra forward pass. One scan body holds the physics
        # for all `action_repeat` steps: the graph (and its compile time) does not grow with it.
        done = state.is_last
        key, key_pose = jax.random.split(state.key)
        start = self._start_data(self._random_pose(key_pose))
        start = start.replace(ctrl=jnp.zeros_like(start.ctrl))
        last = self.action_repeat - 1

        def physics_env_step(carry, i):
            d, r, c = carry
            d = self._physics_substeps(d)
            reset = jnp.logical_and(done, i == last)
            d = jax.tree.map(lambda a, b: jnp.where(reset, a, b), start, d)
            d = mjx.forward(self.mjx_model, d)
            return (d, r + task.reward(self._spec, d), c + task.cost(self._spec, d)), None

        zero = jnp.zeros((), jnp.float32)
        carry = (data, zero, zero)
        if self.action_repeat == 1:
            carry, _ = physics_env_step(carry, 0)
        else:
            steps = jnp.arange(self.action_repeat)
            carry, _ = jax.lax.scan(physics_env_step, carry, steps)
        data, reward, cost = carry
        reward, cost = jnp.where(done, 0.0, reward), jnp.where(done, 0.0, cost)
        step_count = jnp.where(done, 0, state.step_count + 1)
        metrics = {
            "nonfinite_actions": nonfinite,
            "episode_return": jnp.where(done, 0.0, state.metrics["episode_return"] + reward),
            "episode_cost": jnp.where(done, 0.0, state.metrics["episode_cost"] + cost),
        }
        return EnvState(
            data=data,
            obs=self._observe(data),
            reward=reward.astype(jnp.float32),
            cost=cost.astype(jnp.float32),
            is_first=done,
            is_last=step_count >= self.episode_length,
            is_terminal=jnp.array(False),
            step_count=step_count,
            key=key,
            metrics=metrics,
        )

    # ---- batched API -------------------------------------------------------------------------

    def _keys(self, key: jax.Array) -> jax.Array:
        return jax.random.split(key, self.num_envs)

    def agent_xy(self, state: EnvState) -> jax.Array:
        """f32[N, 2]: the world (x, y) of each env's robot body, where reward and cost read it."""
        return state.data.xpos[:, self._spec.body_id, :2]

    def reset(self, key: jax.Array) -> EnvState:
        """All N envs at rest at random start poses; traceable (jitted pieces)."""
        return self._start(*self._draw(key))

    def reset_to(self, key: jax.Array, pose: jax.Array) -> EnvState:
        """All N envs at rest at `pose` f32[3] or [N, 3] = (x, y, yaw); traceable."""
        pose = jnp.broadcast_to(jnp.asarray(pose, jnp.float32), (self.num_envs, 3))
        return self._start(self._keys(key), pose)

    def _draw_starts(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(per-env keys [N], random start poses f32[N, 3]) of a reset."""
        split = jax.vmap(jax.random.split)(self._keys(key))
        return split[:, 0], jax.vmap(self._random_pose)(split[:, 1])

    def _reset_batch(self, keys: jax.Array, poses: jax.Array) -> EnvState:
        nonfinite = jnp.zeros((self.num_envs,), jnp.int32)
        return jax.vmap(self._fresh)(keys, poses, nonfinite)

    def _step(self, state: EnvState, action: jax.Array) -> EnvState:
        action = jnp.broadcast_to(jnp.asarray(action, jnp.float32), (self.num_envs, 2))
        return jax.vmap(self._step_single)(state, action)
