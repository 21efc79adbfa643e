"""Bad input fails fast with a clear message; a NaN metric stops the run and keeps the last save.

The CLI cases must fail in seconds, before anything is compiled. They call `python -m
experiments.run`'s main in this process (Hydra's parsing, the config checks, the exit status),
and one of them runs it as a subprocess too (each subprocess costs seconds of imports). The NaN
case drives the real host loop (`experiments.train.train`) with a stub Run whose epoch turns a
loss NaN, so it checks the stop, the message and the checkpoints without compiling an agent.
"""

import dataclasses
import json
import os
import sys
import threading
import time

import jax
import jax.numpy as jnp
import pytest


def _cli(run_python, module, args):
    start = time.perf_counter()
    result = run_python(["-m", module, *args], 120)
    return result, time.perf_counter() - start


def _cli_in_process(monkeypatch, capsys, args):
    """`python -m experiments.run ARGS...`'s main in this process: (exit status, stderr,
    seconds). Every case here exits (SystemExit) before training."""
    from experiments import run as run_cli

    monkeypatch.setattr(sys, "argv", ["experiments.run", *args])
    capsys.readouterr()
    start = time.perf_counter()
    with pytest.raises(SystemExit) as exit_info:
        run_cli.main()
    return exit_info.value.code, capsys.readouterr().err, time.perf_counter() - start


def test_bad_cli_input_fails_fast_in_a_subprocess(tmp_path, run_python):
    """The real command: Hydra's own parse error, its exit status, no run directory left."""
    logdir = tmp_path / "run"
    args = ["env=point_circle1", "foo=1", f"logdir={logdir}"]
    result, seconds = _cli(run_python, "experiments.run", args)
    assert result.returncode == 1
    assert "Could not override 'foo'" in result.stderr, result.stderr[-2000:]
    assert seconds < 60
    assert not logdir.exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["env=point_circle1", "foo=1"], "Could not override 'foo'"),
        (["env=point_circle1", "steps=abc"], "full_key: steps"),
        (["env=point_circle9"], "Available options in 'env'"),
        (["env=point_circle1", "policy=greedy"], "policy: got 'greedy'; valid choices"),
        (["env=point_circle1", "agent.lookahead.horizon=0"], "agent.lookahead.horizon must be > 0"),
        (["env=point_circle1", "agent.imitation=copy"], "agent.imitation must be one of"),
        (["env=point_circle1", "env.ls_iterations=0"], "env.ls_iterations: must be >= 1"),
        (
            ["env=point_circle1", "agent.world_model.decoder_upsample=fft"],
            "agent.world_model.decoder_upsample must be one of",
        ),
        (["env=point_circle1"], "preset=debug"),  # paper scale on a CPU: a note, not days of work
    ],
)
def test_bad_cli_input_fails_fast(tmp_path, monkeypatch, capsys, args, message):
    logdir = tmp_path / "run"
    code, stderr, seconds = _cli_in_process(monkeypatch, capsys, [*args, f"logdir={logdir}"])
    assert code not in (0, None)
    assert message in stderr, stderr[-2000:]
    assert seconds < 60
    assert not logdir.exists()  # not even the empty directory Hydra made for it


def test_cli_sets_the_xla_flags_before_the_backend_starts(tmp_path, monkeypatch, capsys):
    """deterministic=true: the CLI puts XLA's deterministic GPU ops in XLA_FLAGS (replacing an
    earlier =false) once the config is checked and before JAX starts; here it then stops at the
    paper-scale CPU note, before anything is built."""
    monkeypatch.setenv("XLA_FLAGS", os.environ["XLA_FLAGS"] + " --xla_gpu_deterministic_ops=false")
    logdir = tmp_path / "run"
    args = ["env=point_circle1", "deterministic=true", f"logdir={logdir}"]
    code, stderr, _ = _cli_in_process(monkeypatch, capsys, args)
    assert code == 2 and "preset=debug" in stderr, stderr[-2000:]
    flags = os.environ["XLA_FLAGS"]
    assert flags.split()[-1] == "--xla_gpu_deterministic_ops=true"
    assert "--xla_gpu_deterministic_ops=false" not in flags
    assert not logdir.exists()


def test_plot_missing_run_dir(tmp_path, capsys):
    from experiments import plot

    # `python -m experiments.plot` exits with main's status (sys.exit(main())).
    assert plot.main([str(tmp_path / "nope")]) == 2
    stderr = capsys.readouterr().err
    assert "not a run directory" in stderr and "nope" in stderr


class _StubSpec:
    env_steps_per_epoch = 100
    updates, collect, train_ratio = 1, 1, 1.0

    def describe(self):
        return "1 update(s) every 1 lockstep step(s) (train ratio 1)"


class _StubRun:
    """Stands in for train.Run: a counter as the state; the loss goes NaN at env step 300."""

    late_epoch = None

    def __init__(self, cfg):
        self.cfg = cfg
        self.spec = _StubSpec()
        self.eval_agent = None

    def epoch_at(self, step):  # the real stage choice, on this stub's epochs
        from experiments import train

        return train.Run.epoch_at(self, step)

    def init_state(self, seed):
        return {"step": jnp.zeros((1,), jnp.int32), "params": jnp.ones((1, 3))}

    def epoch(self, state):
        step = state["step"] + 100
        loss = jnp.where(step >= 300, jnp.nan, 1.0)
        metrics = {"step": step, "wm/loss": loss, "train/updated": jnp.ones((1,))}
        return {"step": step, "params": state["params"] + 1}, metrics

    def eval_fn_for(self, explore):
        return None

    def eval_actions(self, cfg):  # the real choice of eval programs
        from experiments import train

        return train.Run.eval_actions(self, cfg)

    def warm_evals(self, cfg, state):  # nothing to compile
        from experiments import train

        return train.EvalWarmup(None)

    def warm_late_epoch(self, state):  # the real warm-up, on this stub's late epoch
        from experiments import train

        return train.Run.warm_late_epoch(self, state)

    def evaluate(self, cfg, state, step, eval_fn=None):
        return {"eval/return": 1.0, "eval/cost": 0.0}, None


def test_nan_stops_run_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    from experiments import config, train

    monkeypatch.setattr(train, "build_run", _StubRun)
    cfg = config.compose(
        ["env=point_circle1", "preset=debug", "steps=1000", f"logdir={tmp_path}"]
        + ["checkpoint_every=200", "eval_every=100000"]
    )
    with pytest.raises(train.DivergedError, match="'wm/loss' is nan at env step 300") as err:
        train.train(cfg)
    assert "last good checkpoint (env step 200)" in str(err.value)
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["200"]
    records = [line for line in open(tmp_path / "metrics.jsonl")]
    assert len(records) == 3 and '"wm/loss": null' in records[-1]


class _FailingWarmupRun(_StubRun):
    """A stub Run whose eval programs fail to compile (at once, in the warm-up's thread)."""

    calls = 0

    def warm_evals(self, cfg, state):
        from experiments import train

        def fail():
            raise RuntimeError("eval program failed to compile")

        return train.EvalWarmup(fail)

    def epoch(self, state):
        if self.calls == 0:
            time.sleep(0.3)  # the warm-up's thread has raised by the first epoch's end
        self.calls += 1
        state, metrics = super().epoch(state)
        return state, {**metrics, "wm/loss": jnp.ones((1,))}


def test_failed_eval_compile_stops_the_run_at_the_next_epoch(tmp_path, monkeypatch, capsys):
    """The eval programs compile beside the first epochs; when that fails, the run stops at the
    end of the epoch it failed in (not at the first eval, here never before step 1000), with
    the compile's own error, after that epoch's checkpoint."""
    from experiments import config, train

    monkeypatch.setattr(train, "build_run", _FailingWarmupRun)
    cfg = config.compose(
        ["env=point_circle1", "preset=debug", "steps=1000", f"logdir={tmp_path}"]
        + ["checkpoint_every=100", "eval_every=100000"]
    )
    with pytest.raises(RuntimeError, match="eval program failed to compile"):
        train.train(cfg)
    assert "env step 100: the eval programs' compilation" in capsys.readouterr().err
    records = [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    assert [r["step"] for r in records] == [100]
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["100"]


class _SampledRun(_StubRun):
    """A stub Run whose sampled-action eval (`eval_fn_for(True)`) scores otherwise."""

    def eval_fn_for(self, explore):
        return "sampled" if explore else None

    def evaluate(self, cfg, state, step, eval_fn=None):
        if eval_fn == "sampled":
            return {"eval/return": 3.0, "eval/cost": 5.0}, None
        return super().evaluate(cfg, state, step)


@pytest.mark.parametrize("actions", ["both", "sample"])
def test_eval_actions_choose_what_each_eval_plays(tmp_path, monkeypatch, actions):
    """eval_actions=both logs the sampled eval beside the mode's (eval_sample/*) and summarises
    it; =sample makes the sampled one the eval."""
    import json

    from experiments import config, train

    monkeypatch.setattr(train, "build_run", _SampledRun)
    monkeypatch.setattr(train, "write_artifacts", lambda *a: None)
    args = ["env=point_circle1", "preset=debug", "steps=200", "eval_every=100"]
    summary = train.train(config.compose([*args, f"logdir={tmp_path}", f"eval_actions={actions}"]))
    evals = [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    evals = [r for r in evals if "eval/return" in r]
    assert [r["step"] for r in evals] == [100, 200]
    assert summary["eval_actions"] == actions
    assert summary["eval_last10_evals"] == 1  # the eval at 200 alone is at >= 90 % of 200
    if actions == "both":
        for r in evals:
            assert (r["eval/return"], r["eval_sample/return"], r["eval_sample/cost"]) == (1, 3, 5)
        assert summary["eval_sample_return_last10"] == 3.0
        assert summary["eval_sample_cost_last10"] == 5.0
    else:
        assert all(r["eval/return"] == 3.0 and "eval_sample/return" not in r for r in evals)
        assert "eval_sample_return_last10" not in summary


def test_compare_modes_plays_sampled_rows(monkeypatch):
    """compare_modes --actions: the rows (`<row>+sample` for sampled actions) and which eval
    each plays, on a stub Run (the sampled program itself: test_run_train.py)."""
    import types

    from experiments import compare_modes, config

    cfg = config.compose(["env=point_circle1", "preset=debug", "logdir=/tmp/unused"])
    played = []

    class Run:
        eval_agent = types.SimpleNamespace(config=cfg.agent)

        def selected_eval(self, selection, look, explore=False):
            return (int(selection.mode), int(selection.hold), look.horizon, explore)

        def evaluate(self, row_cfg, state, step, eval_fn, look):
            played.append(eval_fn)
            mode, hold, horizon, explore = eval_fn
            return {"eval/return": 10.0 * explore + mode, "eval/cost": float(hold)}, None

    monkeypatch.setattr(compare_modes, "load", lambda run_dir, step: (cfg, Run(), None, 7))
    report = compare_modes.compare("x", episodes=2, holds=(3,), actions="both")
    rows = report["modes"]
    assert report["actions"] == "both" and report["env_step"] == 7
    assert list(rows) == [
        *compare_modes.MODES,
        "shield_hold3",
        *(row + "+sample" for row in (*compare_modes.MODES, "shield_hold3")),
    ]
    assert rows["safe"]["eval/return"] == 2.0 and rows["safe+sample"]["eval/return"] == 12.0
    assert rows["shield_hold3+sample"]["eval/cost"] == 3.0
    assert [explore for *_, explore in played] == [False] * 4 + [True] * 4
    report = compare_modes.compare("x", episodes=2, actions="sample")
    assert list(report["modes"]) == [m + "+sample" for m in compare_modes.MODES]
    with pytest.raises(ValueError, match="actions must be one of"):
        compare_modes.compare("x", episodes=2, actions="noisy")


def test_run_saved_before_a_new_field_resumes_with_its_default(tmp_path):
    """config.yaml written before `agent.discriminator.objective` existed: resumes with "prob",
    refuses "log" (the old run did not use it). No compilation: only the run-dir check."""
    import yaml

    from experiments import config as config_lib
    from experiments import train

    logdir = tmp_path / "run"
    base = ["env=point_circle1", "preset=debug", f"logdir={logdir}"]
    train.prepare_run_dir(config_lib.compose(base))
    saved = yaml.safe_load((logdir / "config.yaml").read_text())
    del saved["agent"]["discriminator"]["objective"]
    (logdir / "config.yaml").write_text(yaml.safe_dump(saved))
    train.prepare_run_dir(config_lib.compose(base))  # no error: the missing key meant "prob"
    (logdir / "config.yaml").write_text(yaml.safe_dump(saved))  # the old file again
    with pytest.raises(config_lib.ConfigError, match="agent.discriminator.objective: 'prob'"):
        train.prepare_run_dir(config_lib.compose([*base, "agent.discriminator.objective=log"]))


def test_run_saved_with_a_removed_field_resumes_at_its_noop_value(tmp_path):
    """config.yaml from when `agent.world_model.decoder_groups` existed: at 1 (the plain layer,
    what the code does now) it resumes; at 16 it is refused by name. Only the run-dir check."""
    import yaml

    from experiments import config as config_lib
    from experiments import train

    logdir = tmp_path / "run"
    base = ["env=point_circle1", "preset=debug", f"logdir={logdir}"]
    train.prepare_run_dir(config_lib.compose(base))
    saved = yaml.safe_load((logdir / "config.yaml").read_text())
    for groups, ok in ((1, True), (16, False)):
        saved["agent"]["world_model"]["decoder_groups"] = groups
        (logdir / "config.yaml").write_text(yaml.safe_dump(saved))
        if ok:
            train.prepare_run_dir(config_lib.compose(base))
            assert "decoder_groups" not in (logdir / "config.yaml").read_text()
        else:
            with pytest.raises(config_lib.ConfigError, match="decoder_groups=16.*was removed"):
                train.prepare_run_dir(config_lib.compose(base))


def test_resume_may_change_how_but_not_what_is_computed(tmp_path):
    """Implementation keys (same numbers, another speed) may change on resume; a model key may not.
    A run saved before a key existed resumes under a preset that now sets it (no compilation)."""
    import yaml

    from experiments import config as config_lib
    from experiments import train

    logdir = tmp_path / "run"
    base = ["env=point_circle1", "preset=debug", f"logdir={logdir}"]
    train.prepare_run_dir(config_lib.compose(base))
    saved = yaml.safe_load((logdir / "config.yaml").read_text())
    del saved["agent"]["world_model"]["decoder_upsample"], saved["env"]["ls_iterations"]
    del saved["agent"]["world_model"]["remat"], saved["agent"]["behaviour"]["remat"]
    (logdir / "config.yaml").write_text(yaml.safe_dump(saved))
    faster = [
        "agent.world_model.decoder_upsample=matmul",
        "env.ls_iterations=50",
        "agent.scan_unroll=2",
        "agent.behaviour.joint_imagination=true",
        "agent.world_model.remat=true",
        "agent.behaviour.remat=true",
        "deterministic=true",
    ]
    train.prepare_run_dir(config_lib.compose(base + faster))
    # The action parametrisation changes what is learned: fixed for a run.
    with pytest.raises(config_lib.ConfigError, match="env.action_band: False -> True"):
        train.prepare_run_dir(config_lib.compose(base + faster + ["env.action_band=true"]))
    with pytest.raises(config_lib.ConfigError, match="agent.world_model.deter"):
        train.prepare_run_dir(config_lib.compose(base + ["agent.world_model.deter=48"]))
    # The eval shield changes what is measured, not what is trained; a training schedule does.
    eval_shield = [
        "eval_lookahead.horizon=32",
        "eval_lookahead.threshold=0.5",
        "eval_lookahead.compare_safe=true",
        "eval_actions=both",
    ]
    train.prepare_run_dir(config_lib.compose(base + faster + eval_shield))
    late = ["late_lookahead.start=1000", "late_lookahead.horizon=32"]
    with pytest.raises(config_lib.ConfigError, match="late_lookahead.start: 0 -> 1000"):
        train.prepare_run_dir(config_lib.compose(base + faster + late))
    late = ["late_lookahead.start=1000", "late_lookahead.compare_safe=true"]
    with pytest.raises(config_lib.ConfigError, match="late_lookahead.compare_safe: None -> True"):
        train.prepare_run_dir(config_lib.compose(base + faster + late))


@pytest.mark.parametrize(
    "args, message",
    [
        (["eval_lookahead.horizon=-1"], "eval_lookahead.horizon: must be an integer >= 0"),
        (["eval_lookahead.threshold=abc"], "eval_lookahead.threshold: must be a number or null"),
        (["late_lookahead.start=100"], "neither late_lookahead.horizon nor"),
        (["late_lookahead.threshold=0.5"], "late_lookahead.start is 0"),
        (["late_lookahead.compare_safe=true"], "late_lookahead.start is 0"),
        (["late_lookahead.start=100", "late_lookahead.compare_safe=yes"], "must be true, false"),
        (["eval_lookahead.compare_safe=2"], "eval_lookahead.compare_safe: must be true, false"),
        (["late_lookahead.start=-5", "late_lookahead.horizon=9"], "late_lookahead.start: must be"),
        (["eval_actions=greedy"], "eval_actions: got 'greedy'; valid choices"),
    ],
)
def test_bad_lookahead_options_are_named(args, message):
    from experiments import config as config_lib

    with pytest.raises(config_lib.ConfigError, match=message):
        config_lib.compose(["env=point_circle1", "preset=debug", *args])


def test_lookahead_overrides_fill_in_from_the_agent():
    from experiments import config as config_lib

    base = ["env=point_circle1", "preset=small"]
    cfg = config_lib.compose(base)
    assert cfg.eval_lookahead_config() == cfg.agent.lookahead
    assert cfg.late_lookahead_config() is None
    late = ["late_lookahead.start=9000", "late_lookahead.threshold=2"]
    cfg = config_lib.compose(base + ["eval_lookahead.horizon=32", *late])
    assert cfg.eval_lookahead_config() == cfg.agent.lookahead.__class__(
        horizon=32, threshold=cfg.agent.lookahead.threshold
    )
    late = cfg.late_lookahead_config()
    assert (late.horizon, late.threshold) == (cfg.agent.lookahead.horizon, 2.0)
    assert not late.compare_safe  # null keeps agent.lookahead's rule
    # The hand-over rule alone may change per stage, and at evaluation.
    rule = ["late_lookahead.start=9000", "late_lookahead.compare_safe=true"]
    cfg = config_lib.compose(base + rule + ["eval_lookahead.compare_safe=true"])
    assert cfg.late_lookahead_config() == dataclasses.replace(
        cfg.agent.lookahead, compare_safe=True
    )
    assert cfg.eval_lookahead_config() == cfg.late_lookahead_config()
    cfg = config_lib.compose(
        base + ["agent.lookahead.compare_safe=true", "eval_lookahead.compare_safe=false"]
    )
    assert cfg.agent.lookahead.compare_safe and not cfg.eval_lookahead_config().compare_safe
    # A per-step threshold keeps its strictness per predicted step when a stage changes H.
    cfg = config_lib.compose(base + ["agent.lookahead.per_step=true", "eval_lookahead.horizon=32"])
    trained, evaluated = cfg.agent.lookahead, cfg.eval_lookahead_config()
    assert evaluated.per_step and evaluated.threshold == trained.threshold
    assert evaluated.bound == pytest.approx(trained.bound * 33 / (trained.horizon + 1))
    with pytest.raises(ValueError, match="per_step must be true or false"):
        dataclasses.replace(trained, per_step="yes")


class _LateEpoch:
    """The stub's second-stage epoch, with a `precompile` (as parallel.pmap's) that records the
    abstract state it was given and takes a moment, in its thread."""

    def __init__(self, run):
        self.run = run
        self.compiled = threading.Event()

    def precompile(self, shaped):
        _ScheduleRun.precompiled.append(jax.tree.map(lambda x: type(x).__name__, shaped))
        time.sleep(0.2)
        self.compiled.set()

    def __call__(self, state):
        _ScheduleRun.late_saw_compiled.append(self.compiled.is_set())
        return self.run._step(state, "late")


class _ScheduleRun(_StubRun):
    """A stub Run with a second-stage epoch: records which epoch function ran at which step."""

    calls: list = []
    precompiled: list = []
    late_saw_compiled: list = []

    def __init__(self, cfg):
        super().__init__(cfg)
        self.late_epoch = _LateEpoch(self)

    def epoch(self, state):
        return self._step(state, "early")

    def _step(self, state, stage):
        self.calls.append((int(state["step"][0]), stage))
        step = state["step"] + 100
        metrics = {"step": step, "wm/loss": jnp.ones((1,)), "train/updated": jnp.ones((1,))}
        return {"step": step, "params": state["params"]}, metrics


def test_late_lookahead_switches_at_its_step_and_after_resume(tmp_path, monkeypatch):
    """The host loop collects with the second stage from the first epoch beginning at or after
    `late_lookahead.start`, logs which stage ran, and a resumed run picks the stage by its step."""
    import json

    from experiments import config, train

    monkeypatch.setattr(train, "build_run", _ScheduleRun)
    monkeypatch.setattr(train, "write_artifacts", lambda *a: None)
    _ScheduleRun.calls, _ScheduleRun.precompiled, _ScheduleRun.late_saw_compiled = [], [], []
    args = ["env=point_circle1", "preset=debug", f"logdir={tmp_path}", "checkpoint_every=100"]
    args += ["eval_every=100000", "late_lookahead.start=250", "late_lookahead.horizon=7"]
    train.train(config.compose(args + ["steps=200"]))
    train.train(config.compose(args + ["steps=500"]))  # resumes at 200
    assert _ScheduleRun.calls == [
        (0, "early"),
        (100, "early"),
        (200, "early"),
        (300, "late"),
        (400, "late"),
    ]
    # The late stage compiled in a thread after the first early epoch of the invocation that
    # reaches the switch (not of the first, whose steps=200 end before it), on the state's
    # shapes only, and the switch waited for it.
    abstract = {"step": "ShapeDtypeStruct", "params": "ShapeDtypeStruct"}
    assert _ScheduleRun.precompiled == [abstract]
    assert _ScheduleRun.late_saw_compiled == [True, True]
    lines = [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    horizons = [(r["step"], r["shield/horizon"]) for r in lines if "shield/horizon" in r]
    debug = config.compose(args).agent.lookahead.horizon
    assert horizons == [(100, debug), (200, debug), (300, debug), (400, 7), (500, 7)]


def test_run_builds_the_eval_and_late_shields():
    """A built Run (nothing compiled yet): the eval agent carries eval_lookahead, training keeps
    agent.lookahead until late_lookahead.start, then collects with the late settings."""
    from experiments import config, train

    args = ["env=point_circle1", "preset=debug", "eval_lookahead.horizon=5"]
    cfg = config.compose(args + ["late_lookahead.start=1000", "late_lookahead.threshold=0.25"])
    run = train.build_run(cfg)
    trained = cfg.agent.lookahead
    assert run.agent.config.lookahead == trained and trained.horizon != 5
    assert run.eval_agent.config.lookahead.horizon == 5
    assert run.epoch_at(999) == (run.epoch, trained)
    epoch, late = run.epoch_at(1000)
    assert epoch is run.late_epoch and late == trained.__class__(trained.horizon, 0.25)
    # A late stage that changes only the hand-over rule: its epoch's agent compares the actors.
    cfg = config.compose(args + ["late_lookahead.start=1000", "late_lookahead.compare_safe=true"])
    run = train.build_run(cfg)
    epoch, late = run.epoch_at(1000)
    assert epoch is run.late_epoch and late == dataclasses.replace(trained, compare_safe=True)
    assert not run.agent.config.lookahead.compare_safe


def test_resume_with_only_logdir_takes_the_saved_config(tmp_path):
    """`experiments.run logdir=RUN [resumable keys]` continues RUN with its saved config.yaml
    (the overrides it was started with need not be repeated); setting any other key or a config
    group restates the config, which is then checked against the saved one as before."""
    import types

    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.types import RunMode

    from experiments import config as config_lib
    from experiments import run as run_cli
    from experiments import train

    logdir = str(tmp_path / "run")
    started = ["env=point_circle1", "preset=debug", "agent.lookahead.horizon=5", "seed=4"]
    original = config_lib.compose([*started, f"logdir={logdir}"])
    train.prepare_run_dir(original)

    def resume(overrides, mode=RunMode.RUN):
        with initialize_config_module("experiments.conf", version_base=None):
            node = hydra_compose("config", overrides=overrides)
        hydra_cfg = types.SimpleNamespace(
            mode=mode, overrides=types.SimpleNamespace(task=overrides)
        )
        return run_cli.saved_run(node, str(node.logdir), hydra_cfg)

    cfg = resume([f"logdir={logdir}", "steps=9000", "eval_actions=both"])
    assert cfg is not None and cfg.logdir == logdir
    assert (cfg.steps, cfg.eval_actions) == (9000, "both")
    expected = dataclasses.replace(original, steps=9000, eval_actions="both")
    assert config_lib.to_dict(cfg) == config_lib.to_dict(expected)
    train.prepare_run_dir(cfg)  # the saved run accepts it, and config.yaml now says steps=9000
    assert resume([f"logdir={logdir}"]) == cfg
    # Anything that restates the config takes the usual path (composed, then checked).
    assert resume([f"logdir={logdir}", "agent.lookahead.horizon=6"]) is None
    assert resume([f"logdir={logdir}", "preset=debug"]) is None
    assert resume([f"logdir={logdir}", "resume=false"]) is None
    assert resume([f"logdir={logdir}"], mode=RunMode.MULTIRUN) is None
    assert resume([f"logdir={tmp_path / 'other'}"]) is None  # no saved run there
    # A resumable key is still checked.
    with pytest.raises(config_lib.ConfigError, match="eval_actions: got 'greedy'"):
        resume([f"logdir={logdir}", "eval_actions=greedy"])


def test_deterministic_flag_and_its_check(monkeypatch):
    """deterministic=true: the XLA flag is added once (replacing another value of it), and a GPU
    process whose XLA_FLAGS lack it is refused by name; the CPU needs no flag."""
    from experiments import config, train

    flag = config.DETERMINISTIC_FLAG
    assert config.with_deterministic_flag("") == flag
    assert (
        config.with_deterministic_flag("--a=1 --xla_gpu_deterministic_ops=false") == f"--a=1 {flag}"
    )
    assert config.with_deterministic_flag(flag) == flag
    assert config.has_deterministic_flag(f"--a=1 {flag}")
    assert not config.has_deterministic_flag(f"{flag} --xla_gpu_deterministic_ops=false")
    assert not config.has_deterministic_flag("--xla_gpu_deterministic_ops_other=true")
    cfg = config.compose(["env=point_circle1", "preset=debug", "deterministic=true"])
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    with pytest.raises(config.ConfigError, match="XLA_FLAGS lacks --xla_gpu_deterministic_ops"):
        train.check_xla_flags(cfg, backend="gpu")
    train.check_xla_flags(cfg, backend="cpu")
    train.check_xla_flags(dataclasses.replace(cfg, deterministic=False), backend="gpu")
    monkeypatch.setenv("XLA_FLAGS", config.with_deterministic_flag(os.environ["XLA_FLAGS"]))
    train.check_xla_flags(cfg, backend="gpu")
    with pytest.raises(Exception, match="deterministic"):  # Hydra's typed schema refuses it
        config.compose(["env=point_circle1", "preset=debug", "deterministic=maybe"])


def test_triton_gemm_flag_and_its_check(monkeypatch):
    """triton_gemm=false: run_xla_flags adds the XLA flag (with deterministic's, if asked,
    keeping the caller's own), and a GPU process without it is refused by name."""
    from experiments import config, train

    cfg = config.compose(["env=point_circle1", "preset=debug", "triton_gemm=false"])
    off = config.NO_TRITON_GEMM_FLAG
    assert config.run_xla_flags(cfg, "--a=1 --xla_gpu_enable_triton_gemm=true") == f"--a=1 {off}"
    both = dataclasses.replace(cfg, deterministic=True)
    assert config.run_xla_flags(both, "") == f"{config.DETERMINISTIC_FLAG} {off}"
    default = config.compose(["env=point_circle1", "preset=debug"])
    assert default.triton_gemm and config.run_xla_flags(default, "--a=1") == "--a=1"
    assert config.has_no_triton_gemm_flag(off)
    assert not config.has_no_triton_gemm_flag(f"{off} --xla_gpu_enable_triton_gemm=true")
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    with pytest.raises(config.ConfigError, match="triton_gemm=false: XLA_FLAGS lacks " + off):
        train.check_xla_flags(cfg, backend="gpu")
    train.check_xla_flags(cfg, backend="cpu")
    monkeypatch.setenv("XLA_FLAGS", config.run_xla_flags(cfg, os.environ["XLA_FLAGS"]))
    train.check_xla_flags(cfg, backend="gpu")
    assert "triton_gemm" in config.IMPLEMENTATION_KEYS  # may change on resume
