"""MJX Safety-Gymnasium Circle envs: `envs.make(name, num_envs, image_size, action_repeat)`."""

from envs.circle import LS_ITERATIONS, CircleEnv
from envs.types import EnvState, Observation

NAMES = tuple(f"{agent}_circle{level}" for agent in ("point", "car") for level in (0, 1, 2))


def make(
    name: str,
    num_envs: int = 1,
    image_size: int = 64,
    action_repeat: int = 1,
    ls_iterations: int = LS_ITERATIONS,
    action_band: bool = False,
) -> CircleEnv:
    """Build a batched Circle env by registry name (`point_circle{0,1,2}`, `car_circle{0,1,2}`).

    `image_size=0` turns pixels off (obs.image is uint8[N, 0, 0, 3]). `ls_iterations` caps MJX's
    line search (envs.circle.LS_ITERATIONS; 50 is MuJoCo's default). `action_band=True` maps an
    action in [-1, 1] onto the force-limited motors' unsaturated range (`envs.circle.action_scale`:
    Point push 0.05, Car wheels 0.02), the original's forces without its saturated part.
    """
    if name not in NAMES:
        raise ValueError(f"unknown env {name!r}; valid names: {', '.join(NAMES)}")
    agent, level = name.split("_circle")
    return CircleEnv(
        agent, int(level), num_envs, image_size, action_repeat, ls_iterations, action_band
    )


__all__ = ["NAMES", "CircleEnv", "EnvState", "Observation", "make"]
