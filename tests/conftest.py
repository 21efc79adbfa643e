"""Shared pytest setup: CPU only, a persistent compilation cache, and a GPU marker."""

import os
import subprocess
import sys

# Compile time dominates this CPU suite; XLA's backend optimisations roughly double it for tiny
# shapes while buying nothing measurable. Users' own XLA_FLAGS win.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")

import jax  # noqa: E402
import pytest  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_CACHE = os.path.join(ROOT, ".jax_cache")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def pytest_collection_modifyitems(config, items):
    """Skip `@pytest.mark.gpu` tests when no GPU is visible."""
    del config
    if any(d.platform == "gpu" for d in jax.devices()):
        return
    skip = pytest.mark.skip(reason="needs a GPU")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


def _run_python(
    args: list[str], timeout: float, devices: int = 1, env: dict | None = None
) -> subprocess.CompletedProcess:
    """`python ARGS...` in the repo root, its output captured; `devices` > 1 fakes that many CPU
    devices (XLA_FLAGS must be set before JAX starts, hence a subprocess); `env` adds variables."""
    extra = dict(env or {})
    if devices > 1:
        # The suite's XLA_FLAGS (backend optimisation off) plus the device count.
        flags = os.environ.get("XLA_FLAGS", "")
        extra["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={devices}"
    return subprocess.run(
        [sys.executable, *args],
        cwd=ROOT,
        env={**os.environ, **extra},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="session")
def jax_cache_dir() -> str:
    """The suite's persistent compilation cache, for subprocesses that set their own."""
    return _CACHE


@pytest.fixture(scope="session")
def run_python():
    """The tests' one way to run a subprocess: `run_python(args, timeout, devices=1, env=None)`."""
    return _run_python
