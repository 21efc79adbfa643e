"""Shared pytest setup: CPU only, two fake CPU devices, a persistent compilation cache, and a GPU
marker."""

import os
import re
import subprocess
import sys

# Compile time dominates this CPU suite; XLA's backend optimisations roughly double it for tiny
# shapes while buying nothing measurable. Users' own XLA_FLAGS win.
# Each of the two pytest-xdist workers also runs its Eigen ops on one thread: a multi-threaded
# Eigen pool in each worker competed with the other worker for the two cores.
os.environ.setdefault(
    "XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_cpu_multi_thread_eigen=false"
)
# The suite is CPU-sized (tiny shapes, fake devices); JAX_PLATFORMS=cuda runs it on a GPU anyway.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Two fake CPU devices in every test process (XLA_FLAGS must be set before JAX starts), so that the
# multi-device paths (pmap, the training loop over devices) run in-process and share compiled
# functions with the rest of the suite; single-device code runs on the first. The device count is
# left out of JAX's persistent-cache key, so subprocesses with other counts share the cache.
DEVICES = 2
if "xla_force_host_platform_device_count" not in os.environ["XLA_FLAGS"]:
    os.environ["XLA_FLAGS"] += f" --xla_force_host_platform_device_count={DEVICES}"

import jax  # noqa: E402
import pytest  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# JAX_COMPILATION_CACHE_DIR points the suite at another cache (a cold one, to time compiles).
_CACHE = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(ROOT, ".jax_cache")
jax.config.update("jax_compilation_cache_dir", _CACHE)
# Every program is cached, however quick its compile: the tests' eager code (flax inits, losses
# and gradients outside jit, synthetic batches) compiles hundreds of one-op programs of 10-100 ms
# each, which with JAX's default threshold (1 s; 0.5 s here before 2026-12-24) were compiled
# again on every run: on a warm cache, test_agent_math.py, test_decoder_upsample.py and
# test_observe.py took 42 s instead of 13 s.
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


# The files that take longest on a cold cache, longest first (seconds of the default tier on
# the 2-core machine, 2026-12-24, both workers busy: ≈ 190, 135, 95, 70, 50, 45, 40, 40, 35).
# `make test` runs them first (pytest-xdist `--dist loadfile --no-loadscope-reorder` keeps this
# order), so that the two workers finish together instead of one running a long file alone at
# the end.
LONGEST_FIRST = (
    "test_run_train.py",
    "test_env_fidelity.py",
    "test_env_behaviour.py",
    "test_agent_train.py",
    "test_agent_learning.py",
    "test_joint_imagination.py",
    "test_multiprocess.py",
    "test_agent_act.py",
    "test_env_render.py",
)


def pytest_addoption(parser):
    parser.addoption(
        "--run-slow",
        action="store_true",
        default=False,
        help="also run the @pytest.mark.slow tier (`make test-all`; NIGHTMARE_SLOW=1 too)",
    )


def _run_slow(config) -> bool:
    return config.getoption("--run-slow") or os.environ.get("NIGHTMARE_SLOW") == "1"


def pytest_collection_modifyitems(config, items):
    """Run the longest files first; skip the `slow` tier unless asked for; skip
    `@pytest.mark.gpu` tests when no GPU is visible.

    The slow tier (`make test-all`) holds what the default suite (`make test`, CI) can go without
    and still cover every default code path: equivalence tests of options that are off by default
    (remat, joint imagination on a device axis, safe-control starts, compare_safe, the replay
    critic, the other imitation variants, a 4-layer decoder), the diagnostic tools (compare_modes,
    probe_safety, diagnose), the branch refusal, and the one-time checks that the Car's capped
    line search and its touchdown from step 1 match the originals. Each compiles programs of its
    own, which on this 2-core CPU is most of the time a test takes."""

    def rank(item):
        name = os.path.basename(str(item.path))
        return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: the order within a file, and of the other files, is kept
    if not _run_slow(config):
        skip_slow = pytest.mark.skip(reason="slow tier: `make test-all` (or --run-slow) runs it")
        for item in items:
            if "slow" in item.keywords:
                item.add_marker(skip_slow)
    if any(d.platform == "gpu" for d in jax.devices()):
        return
    skip = pytest.mark.skip(reason="needs a GPU")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


def _python_env(devices: int | None, env: dict | None) -> dict:
    """The environment of a test subprocess: the suite's XLA_FLAGS (so as many fake CPU devices
    as the tests have) and compilation cache (JAX's own, and the one `python -m experiments.run`
    sets); `devices` sets another count; `env` adds variables."""
    extra = {"JAX_COMPILATION_CACHE_DIR": _CACHE, "NIGHTMARE_JAX_CACHE": _CACHE, **(env or {})}
    if devices is not None:
        count = r"\s*--xla_force_host_platform_device_count=\d+"
        flags = re.sub(count, "", os.environ["XLA_FLAGS"])
        extra["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={devices}"
    return {**os.environ, **extra}


def _run_python(
    args: list[str], timeout: float, devices: int | None = None, env: dict | None = None
) -> subprocess.CompletedProcess:
    """`python ARGS...` in the repo root, its output captured, in `_python_env(devices, env)`."""
    return subprocess.run(
        [sys.executable, *args],
        cwd=ROOT,
        env=_python_env(devices, env),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _start_python(
    args: list[str], devices: int | None = None, env: dict | None = None, **popen
) -> subprocess.Popen:
    """`python ARGS...` started in the repo root and not waited for, in `_python_env(devices,
    env)`; `popen`: subprocess.Popen's keywords (where its output goes)."""
    return subprocess.Popen(
        [sys.executable, *args], cwd=ROOT, env=_python_env(devices, env), **popen
    )


@pytest.fixture(scope="session")
def jax_cache_dir() -> str:
    """The suite's persistent compilation cache, for subprocesses that set their own."""
    return _CACHE


@pytest.fixture(scope="session")
def run_python():
    """The tests' one way to run a subprocess: `run_python(args, timeout, devices=, env=)`."""
    return _run_python


@pytest.fixture(scope="session")
def start_python():
    """Subprocesses that run side by side: `start_python(args, devices=, env=, **popen)`."""
    return _start_python
