"""Multi-process runs (`distributed=true`): two CPU processes of one fake device each, joined
through `jax.distributed` (gloo collectives), as two hosts would be.

The default tier checks what broke such runs before 2026-12-24: the process count and id that
JAX does not read from the environment, and MJX placing every process's model on process 0's
device (`jax.devices()[0]`), which made process 1's first env reset fail. The slow tier trains
and resumes a whole `python -m experiments.run distributed=true` run over the two processes.
"""

import json
import os
import re
import socket
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# One process: the env on its own device, a pmapped reset over both processes' devices, a psum.
RESET = """
from nightmare_jax import parallel
parallel.start_distributed()
import jax, jax.numpy as jnp, numpy as np
import envs
env = envs.make("point_circle1", num_envs=1, image_size=8)
assert env.mjx_model.opt.timestep.devices() == {jax.local_devices()[0]}, "model off this process"
first = jax.process_index() * jax.local_device_count()
keys = jax.random.split(jax.random.PRNGKey(0), jax.device_count())[first : first + 1]
def reset(key):
    finite = jnp.all(jnp.asarray([jnp.isfinite(x).all() for x in jax.tree.leaves(env.reset(key))]))
    return jax.lax.psum(finite.astype(jnp.float32), "i")
out = parallel.pmap(reset, axis_name="i")(keys)
print("RESULT", jax.process_count(), jax.device_count(), float(out.addressable_shards[0].data[0]))
from experiments.train import _any_process  # what stops every process at the same epoch
print("ANY", _any_process(jax.process_index() == 1), _any_process(False))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes(args: list[str], timeout: float, tmp_path) -> list[subprocess.CompletedProcess]:
    """`python ARGS...` as processes 0 and 1 of one distributed run (one fake device each),
    started together; their outputs once both have ended."""
    flags = re.sub(r"\s*--xla_force_host_platform_device_count=\d+", "", os.environ["XLA_FLAGS"])
    base = {
        **os.environ,
        "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count=1",
        "JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{_free_port()}",
        "JAX_NUM_PROCESSES": "2",
    }
    logs = [open(tmp_path / f"process{i}.log", "w+") for i in range(2)]
    procs = [
        subprocess.Popen(
            [sys.executable, *args],
            cwd=ROOT,
            env={**base, "JAX_PROCESS_ID": str(i)},
            stdout=logs[i],
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    results = []
    try:
        for proc, log in zip(procs, logs, strict=True):
            proc.wait(timeout=timeout)
            log.seek(0)
            results.append(subprocess.CompletedProcess(proc.args, proc.returncode, log.read(), ""))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
        for log in logs:
            log.close()
    return results


def test_two_processes_reset_their_envs_and_meet_in_a_collective(tmp_path):
    for i, result in enumerate(_processes(["-c", RESET], 300, tmp_path)):
        assert result.returncode == 0, f"process {i}:\n{result.stdout[-3000:]}"
        # 2 processes, 2 devices in all, and the psum saw one 1.0 from each
        assert "RESULT 2 2 2.0" in result.stdout, result.stdout[-3000:]
        # process 1's flag stops process 0 too; no flag stops neither
        assert "ANY True False" in result.stdout, result.stdout[-3000:]


def test_start_distributed_names_a_bad_process_count():
    from nightmare_jax import parallel

    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES='two' is not an integer"):
        parallel.start_distributed({"JAX_NUM_PROCESSES": "two"})


@pytest.mark.slow
def test_a_distributed_run_trains_and_resumes_over_two_processes(tmp_path):
    logdir = tmp_path / "run"
    args = ["-m", "experiments.run", "env=point_circle1", "preset=debug", "distributed=true"]
    args += ["eval_every=512", "checkpoint_every=512", f"logdir={logdir}"]
    for steps in (512, 1024):  # the second resumes the first's checkpoint
        results = _processes([*args, f"steps={steps}"], 900, tmp_path)
        for i, result in enumerate(results):
            assert result.returncode == 0, f"process {i}:\n{result.stdout[-3000:]}"
        summary = json.loads((logdir / "summary.json").read_text())
        assert summary["env_steps"] == steps and summary["device"] == "2x cpu"
    assert f"resuming {logdir} at env step 512" in results[0].stdout
    assert {"512", "1024"} <= set(os.listdir(logdir / "checkpoints"))
    steps = [json.loads(line)["step"] for line in open(logdir / "metrics.jsonl")]
    assert steps == sorted(steps) and steps[-1] == 1024
