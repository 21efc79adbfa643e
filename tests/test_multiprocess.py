"""Multi-process runs (`distributed=true`): two CPU processes of one fake device each, joined
through `jax.distributed` (gloo collectives), as two hosts would be.

The default tier checks what broke such runs before 2026-12-24: the process count and id that
JAX does not read from the environment, and MJX placing every process's model on process 0's
device (`jax.devices()[0]`), which made process 1's first env reset fail. The slow tier trains
and resumes a whole `python -m experiments.run distributed=true` run over the two processes.
"""

import json
import os
import socket
import subprocess

import pytest

# One process of two: the env on its own device, a pmapped reset over both processes' devices, a
# psum; then a checkpoint of a state whose values differ per process, restored. Each part prints
# its result line (or its traceback), so that each test below reads its own from one run.
SCRIPT = """
import sys, traceback
from nightmare_jax import parallel
parallel.start_distributed()
import jax, jax.numpy as jnp, numpy as np
try:
    import envs
    env = envs.make("point_circle1", num_envs=1, image_size=8)
    on = env.mjx_model.opt.timestep.devices()
    assert on == {jax.local_devices()[0]}, "model off this process"
    first = jax.process_index() * jax.local_device_count()
    keys = jax.random.split(jax.random.PRNGKey(0), jax.device_count())[first : first + 1]
    def reset(key):
        leaves = jax.tree.leaves(env.reset(key))
        finite = jnp.all(jnp.asarray([jnp.isfinite(x).all() for x in leaves]))
        return jax.lax.psum(finite.astype(jnp.float32), "i")
    out = parallel.pmap(reset, axis_name="i")(keys)
    psum = float(out.addressable_shards[0].data[0])
    print("RESULT", jax.process_count(), jax.device_count(), psum)
    from experiments.train import _any_process  # what stops every process at the same epoch
    print("ANY", _any_process(jax.process_index() == 1), _any_process(False))
except Exception:
    traceback.print_exc()
    print("RESET FAILED")
sys.stdout.flush()
from experiments import checkpoint as checkpoint_lib
me = jax.process_index()
dev = jax.local_devices()[0]
state = {"envs": jax.device_put(np.full((1, 3), 10.0 + me, np.float32), dev),
         "empty": jax.device_put(np.zeros((1, 0), np.float32), dev)}
ckpt = checkpoint_lib.Checkpointer(sys.argv[1], 2)
ckpt.save(7, state, {"step": 7})
template = jax.tree.map(lambda x: jax.device_put(np.zeros(x.shape, x.dtype), dev), state)
restored, meta = ckpt.restore(7, template)
ckpt.close()
print("RESTORED", me, restored["envs"].tolist(), restored["empty"].shape, meta["step"])
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes(start_python, args, timeout: float, tmp_path) -> list[subprocess.CompletedProcess]:
    """`python ARGS...` as processes 0 and 1 of one distributed run (one fake device each),
    started together; their outputs once both have ended."""
    coordinator = {"JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{_free_port()}", "JAX_NUM_PROCESSES": "2"}
    logs = [open(tmp_path / f"process{i}.log", "w+") for i in range(2)]
    procs = [
        start_python(
            args,
            devices=1,
            env={**coordinator, "JAX_PROCESS_ID": str(i)},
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


@pytest.fixture(scope="module")
def two_processes(start_python, tmp_path_factory) -> list[subprocess.CompletedProcess]:
    """SCRIPT's two processes, run once for the tests below (each pair of processes costs
    seconds of imports and compilation)."""
    tmp_path = tmp_path_factory.mktemp("two_processes")
    return _processes(start_python, ["-c", SCRIPT, str(tmp_path / "checkpoints")], 300, tmp_path)


def test_two_processes_reset_their_envs_and_meet_in_a_collective(two_processes):
    for i, result in enumerate(two_processes):
        assert result.returncode == 0, f"process {i}:\n{result.stdout[-3000:]}"
        # 2 processes, 2 devices in all, and the psum saw one 1.0 from each
        assert "RESULT 2 2 2.0" in result.stdout, result.stdout[-3000:]
        # process 1's flag stops process 0 too; no flag stops neither
        assert "ANY True False" in result.stdout, result.stdout[-3000:]


def test_each_process_restores_its_own_part_of_a_checkpoint(two_processes):
    """orbax writes a numpy leaf from process 0 alone: before checkpoint._global, process 1
    resumed with process 0's envs, replay and keys (and a resumed run drifted from a straight
    one)."""
    for i, result in enumerate(two_processes):
        assert result.returncode == 0, f"process {i}:\n{result.stdout[-3000:]}"
        want = f"RESTORED {i} [[{10.0 + i}, {10.0 + i}, {10.0 + i}]] (1, 0) 7"
        assert want in result.stdout, result.stdout[-3000:]


def test_start_distributed_names_a_bad_process_count():
    from nightmare_jax import parallel

    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES='two' is not an integer"):
        parallel.start_distributed({"JAX_NUM_PROCESSES": "two"})


def _records(logdir):
    with open(logdir / "metrics.jsonl") as f:
        return [
            {k: v for k, v in json.loads(line).items() if not k.startswith("perf/")} for line in f
        ]


@pytest.mark.slow
def test_a_distributed_run_trains_and_resumes_over_two_processes(start_python, tmp_path):
    """512 env steps, resumed to 1024, equal in every logged figure to 1024 in one go."""
    args = ["-m", "experiments.run", "env=point_circle1", "preset=debug", "distributed=true"]
    args += ["eval_every=512", "checkpoint_every=512"]
    resumed, straight = tmp_path / "resumed", tmp_path / "straight"
    for steps, logdir in ((512, resumed), (1024, resumed), (1024, straight)):
        run = [*args, f"steps={steps}", f"logdir={logdir}"]
        results = _processes(start_python, run, 900, tmp_path)
        for i, result in enumerate(results):
            assert result.returncode == 0, f"process {i}:\n{result.stdout[-3000:]}"
        summary = json.loads((logdir / "summary.json").read_text())
        assert summary["env_steps"] == steps and summary["device"] == "2x cpu"
        if logdir == resumed and steps == 1024:
            assert f"resuming {logdir} at env step 512" in results[0].stdout
    assert {"512", "1024"} <= set(os.listdir(resumed / "checkpoints"))
    got, want = _records(resumed), _records(straight)
    assert [r["step"] for r in got] == [r["step"] for r in want] and got[-1]["step"] == 1024
    assert got == want
