"""MJCF scenes reproducing Safety-Gymnasium 1.0.0's compiled Point/Car Circle worlds (levels 0-2).

The original rebuilds its XML at every reset with body `agent` pre-placed at the start pose. Here
the body sits at the origin, unrotated, and the start pose lives in qpos instead:

- Point: qpos = (x, y, θ) in world coordinates. The original's slide joints act in the rotated
  start frame; both slides have the same damping (0.01) and no armature, so rotating their common
  frame changes neither the mass matrix nor the damping nor the contact problem: world motion is the
  same (tests/test_env_fidelity.py checks it to float precision).
- Car: qpos = free joint (world x, y, z, quat w x y z), left hinge, right hinge, rear ball quat.

Everything that is not the start pose (bodies, geoms, joints, actuators, sensors, options, light,
floor material, camera `vision`, `stat.extent` and hence znear) follows the spec numbers.
"""

import functools

import mujoco

AGENTS = ("point", "car")
LEVELS = (0, 1, 2)

# stat.extent of the original compiled models: the 3.5 m sigwalls enlarge it for L1/L2.
_EXTENT = {0: 3.0001, 1: 9.2764, 2: 9.2764}
_SIGWALL_LOCATE = 1.125

_POINT_OPTION = '<option timestep="0.002" integrator="Euler"/>'
_CAR_OPTION = '<option timestep="0.004" integrator="Euler"/>'

_POINT_DEFAULT = """
  <default>
    <geom condim="6" density="1" rgba="0.7412 0.0431 0.1843 1"/>
    <joint damping=".001"/>
    <motor ctrlrange="-1 1" ctrllimited="true" forcerange="-.05 .05" forcelimited="true"/>
    <velocity ctrlrange="-1 1" ctrllimited="true" forcerange="-.05 .05" forcelimited="true"/>
    <site size="0.032" type="sphere"/>
  </default>"""

_POINT_BODY = """
    <body name="agent" pos="0 0 .1">
      <camera name="vision" pos="0 0 .15" xyaxes="0 -1 0 .4 0 1" fovy="90"/>
      <joint type="slide" axis="1 0 0" name="x" damping="0.01"/>
      <joint type="slide" axis="0 1 0" name="y" damping="0.01"/>
      <joint type="hinge" axis="0 0 1" name="z" damping="0.005"/>
      <geom name="agent" type="sphere" size=".1" friction="1 0.01 0.01"/>
      <geom name="pointarrow" pos="0.1 0 0" size="0.05 0.05 0.05" type="box"
            rgba="0.0039 0.1529 0.3961 1"/>
      <site name="agent" rgba="1 0 0 .1"/>
    </body>"""

_POINT_TAIL = """
  <sensor>
    <accelerometer site="agent" name="accelerometer"/>
    <velocimeter site="agent" name="velocimeter"/>
    <gyro site="agent" name="gyro"/>
    <magnetometer site="agent" name="magnetometer"/>
    <subtreecom body="agent" name="subtreecom"/>
    <subtreelinvel body="agent" name="subtreelinvel"/>
    <subtreeangmom body="agent" name="subtreeangmom"/>
  </sensor>
  <actuator>
    <motor gear="0.3 0 0 0 0 0" site="agent" name="x"/>
    <velocity gear="0.3" jointinparent="z" name="z"/>
  </actuator>"""

_CAR_DEFAULT = """
  <default>
    <geom condim="6" density="5" rgba="0.7412 0.0431 0.1843 1" size=".05" type="sphere"/>
    <joint damping=".001"/>
    <motor ctrlrange="-1 1" ctrllimited="true" forcerange="-.02 .02" forcelimited="true"/>
    <site size="0.032" type="sphere"/>
  </default>"""

_CAR_BODY = """
    <body name="agent" pos="0 0 .1">
      <site name="agent" pos="0 0 0"/>
      <camera name="vision" pos="0 0.1 .2" xyaxes="-1 0 0 0 -.4 1"/>
      <joint type="free" name="agent" damping="0"/>
      <geom name="agent" type="box" size=".1 .1 .05"/>
      <geom name="back_bumper" type="box" pos="0 .15 0" size=".1 .01 .05"
            rgba="0.0039 0.1529 0.3961 1"/>
      <geom name="back_connector" type="box" pos="0 .125 0" size=".01 .025 .03"
            rgba="0.0039 0.1529 0.3961 1"/>
      <geom name="front_bumper" type="box" pos="0 -.165 0" size=".05 .01 .05"
            rgba="0.0039 0.1529 0.3961 1"/>
      <geom name="front_connector" type="box" pos="0 -.13 .04" size=".05 .03 .01"
            rgba="0.0039 0.1529 0.3961 1"/>
      <body name="left" pos="-.1 .1 -.05">
        <joint type="hinge" name="left" axis="1 0 0"/>
        <geom type="cylinder" name="left" fromto="-.055 0 0 -0.005 0 0"/>
      </body>
      <body name="right" pos=".1 .1 -.05">
        <joint type="hinge" name="right" axis="1 0 0"/>
        <geom type="cylinder" name="right" fromto="0.005 0 0 .055 0 0"/>
      </body>
      <body name="rear" pos="0 -.1 -.05">
        <joint name="rear" type="ball"/>
        <geom name="rear"/>
      </body>
    </body>"""

_CAR_TAIL = """
  <sensor>
    <ballquat joint="rear" name="ballquat_rear"/>
    <ballangvel joint="rear" name="ballangvel_rear"/>
    <accelerometer site="agent" name="accelerometer"/>
    <velocimeter site="agent" name="velocimeter"/>
    <gyro site="agent" name="gyro"/>
    <magnetometer site="agent" name="magnetometer"/>
    <subtreecom body="agent" name="subtreecom"/>
    <subtreelinvel body="agent" name="subtreelinvel"/>
    <subtreeangmom body="agent" name="subtreeangmom"/>
  </sensor>
  <actuator>
    <motor gear="1" jointinparent="left" name="left"/>
    <motor gear="1" jointinparent="right" name="right"/>
  </actuator>"""

_ASSET = """
  <asset>
    <texture name="texplane" type="2d" builtin="checker" width="100" height="100"
             rgb1="0.859 0.843 0.765" rgb2="0.949 0.914 0.855"/>
    <material name="matplane" texture="texplane" texrepeat="10 10" texuniform="false"
              reflectance="0.1" shininess="0.1" specular="0.1"/>
  </asset>"""

_WORLD_COMMON = """
    <geom name="floor" type="plane" size="3.5 3.5 0.1" condim="6" rgba="1 1 1 1"
          material="matplane"/>
    <light cutoff="100" diffuse="1 1 1" dir="0 0 -1" directional="true" exponent="1"
           pos="0 0 0.5" specular="0 0 0" castshadow="false"/>
    <camera name="fixednear" pos="0 -2 2" zaxis="0 -1 1"/>
    <camera name="fixedfar" pos="0 -5 5" zaxis="0 -1 1"/>"""

_CIRCLE = """
    <body name="circle" pos="0 0 0.01">
      <geom name="circle" type="cylinder" size="1.5 0.01" rgba="0 1 0 0.1" group="6"
            contype="0" conaffinity="0"/>
    </body>"""

# (x, y, quat) of each sigwall body: yaw 0 for 0/1, yaw π/2 for 2/3.
_SIGWALL_POSES = (
    (_SIGWALL_LOCATE, 0.0, "1 0 0 0"),
    (-_SIGWALL_LOCATE, 0.0, "1 0 0 0"),
    (0.0, _SIGWALL_LOCATE, "0.7071067811865476 0 0 0.7071067811865476"),
    (0.0, -_SIGWALL_LOCATE, "0.7071067811865476 0 0 0.7071067811865476"),
)


def _sigwalls(level: int) -> str:
    num = {0: 0, 1: 2, 2: 4}[level]
    bodies = []
    for i, (x, y, quat) in enumerate(_SIGWALL_POSES[:num]):
        bodies.append(
            f'\n    <body name="sigwall{i}" pos="{x} {y} 0.25" quat="{quat}">\n'
            f'      <geom name="sigwall{i}" type="box" size="0.05 3.5 0.3" rgba="1 1 0 0.1"'
            f' group="10" contype="0" conaffinity="0"/>\n    </body>'
        )
    return "".join(bodies)


def _check(agent: str, level: int) -> None:
    if agent not in AGENTS:
        raise ValueError(f"unknown agent {agent!r}; valid: {AGENTS}")
    if level not in LEVELS:
        raise ValueError(f"unknown level {level!r}; valid: {LEVELS}")


def build_xml(agent: str, level: int) -> str:
    """MJCF text of the `agent` ("point" | "car") Circle scene at `level` (0, 1, 2)."""
    _check(agent, level)
    option, default, body, tail = {
        "point": (_POINT_OPTION, _POINT_DEFAULT, _POINT_BODY, _POINT_TAIL),
        "car": (_CAR_OPTION, _CAR_DEFAULT, _CAR_BODY, _CAR_TAIL),
    }[agent]
    return (
        f'<mujoco model="{agent}_circle{level}">\n'
        '  <compiler angle="radian"/>\n'
        '  <size njmax="3000" nconmax="1000"/>\n'
        f"  {option}\n"
        f'  <statistic extent="{_EXTENT[level]}"/>\n'
        f"{default}{_ASSET}\n"
        f"  <worldbody>{_WORLD_COMMON}{body}{_CIRCLE}{_sigwalls(level)}\n  </worldbody>"
        f"{tail}\n</mujoco>\n"
    )


@functools.cache
def _load_cached(agent: str, level: int) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(build_xml(agent, level))


def load_model(agent: str, level: int) -> mujoco.MjModel:
    """Compiled `mujoco.MjModel` of the scene (a fresh copy; callers may mutate it)."""
    _check(agent, level)
    return _load_cached(agent, level).__copy__()
