"""End-to-end training on the real env and agent: the CLI run, exact resume, and the NaN stop.

Every run is pmapped over the suite's two fake CPU devices (conftest) and shares this process
(and so one traced Run): 2048 env steps in one go, and the first 1024 of a second run, which the
CLI's main (`python -m experiments.run`'s) then resumes to 2048. All use `preset=debug` on
point_circle1.
"""

import dataclasses
import json
import os
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

DEBUG = ["env=point_circle1", "preset=debug", "eval_every=1024", "checkpoint_every=1024"]


def _records(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def _skip_artifacts(patch):
    """train() without its PNGs and GIF (train.write_artifacts: matplotlib, seconds a run): the
    CLI run draws them, and test_cli_run_writes_metrics_checkpoints_plots checks them."""
    from experiments import train

    patch.setattr(train, "write_artifacts", lambda *args: None)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, jax_cache_dir):
    """(straight, resumed, CLI output): 2048 env steps in one go, and 1024 that the CLI's main
    (`python -m experiments.run`'s, in-process: Hydra's parsing, the config checks, train and
    the final line) resumes to 2048 with the video on (the CLI's artefacts are checked on it).
    The CLI's failures and exit codes: test_run_errors.py, and the `python -m experiments.run`
    subprocess of test_resume_false_refuses_existing_run."""
    import contextlib
    import io
    import sys

    from experiments import config, train
    from experiments import run as run_cli

    root = tmp_path_factory.mktemp("runs")
    straight, resumed = str(root / "straight"), str(root / "resumed")

    def run(steps, logdir):
        cfg = config.compose([*DEBUG, f"steps={steps}", f"logdir={logdir}", "video=false"])
        with pytest.MonkeyPatch.context() as patch:
            _skip_artifacts(patch)
            train.train(cfg)

    run(2048, straight)
    run(1024, resumed)
    assert max(r["step"] for r in _records(resumed)) == 1024
    stdout, stderr = io.StringIO(), io.StringIO()
    # Only host keys differ from the runs above, so the CLI's train reuses their traced Run
    # (train.build_run). A key outside HOST_ONLY_KEYS (deterministic=true, say) would build and
    # trace a second Run here, ≈ 45 s; the CLI's XLA-flag handling for it is
    # test_cli_sets_the_xla_flags_before_the_backend_starts's (test_run_errors.py).
    argv = ["experiments.run", *DEBUG, "steps=2048", f"logdir={resumed}", "export=true"]
    with (
        pytest.MonkeyPatch.context() as patch,
        contextlib.redirect_stdout(stdout),
        contextlib.redirect_stderr(stderr),
    ):
        patch.setattr(sys, "argv", argv)
        # The CLI points JAX's persistent cache at NIGHTMARE_JAX_CACHE (else ./.jax_cache): the
        # suite's own, so this worker keeps using one cache after the call.
        patch.setenv("NIGHTMARE_JAX_CACHE", jax_cache_dir)
        run_cli.main()
    result = types.SimpleNamespace(stdout=stdout.getvalue(), stderr=stderr.getvalue())
    return straight, resumed, result


@pytest.fixture(scope="module")
def cli_run(runs):
    return runs[1], runs[2]


@pytest.fixture(scope="module")
def resume_runs(runs):
    return runs[:2]


def test_cli_run_writes_metrics_checkpoints_plots(cli_run):
    run_dir, result = cli_run
    assert "done: 2048 env steps" in result.stdout
    assert f"resuming {run_dir} at env step 1024" in result.stderr
    assert "on 2 device(s)" in result.stderr
    assert "shield: looks ahead 3 steps, threshold 1" in result.stderr
    records = _records(run_dir)
    train = [r for r in records if "train/updates" in r]
    assert [r["step"] for r in train] == [512, 1024, 1536, 2048]
    for key in ("shield/safe_frac", "lagrange/lambda", "perf/env_steps_per_s", "wm/loss"):
        assert all(key in r for r in train), key
    assert all(0.0 <= r["shield/forced_frac"] <= 1.0 for r in train)
    trained = [r for r in train if r.get("train/updated")]
    assert trained and all(np.isfinite(r["wm/loss"]) for r in trained)
    assert any("episode/return" in r and "episode/cost" in r for r in train)
    evals = [r for r in records if "eval/return" in r]
    assert [r["step"] for r in evals] == [1024, 2048]
    assert sorted(os.listdir(os.path.join(run_dir, "checkpoints"))) == ["1024", "2048"]
    for name in ("config.yaml", "curves.png", "diagnostics.png", "agent.gif", "summary.json"):
        assert os.path.getsize(os.path.join(run_dir, name)) > 0, name
    assert any(f.startswith("events.out") for f in os.listdir(os.path.join(run_dir, "tensorboard")))
    summary = json.load(open(os.path.join(run_dir, "summary.json")))
    assert summary["env_steps"] == 2048 and summary["eval_return_last10"] is not None
    # The loop's wall clock includes the evals (timed in their own lines) that epochs leave out.
    assert all(r["perf/eval_seconds"] > 0 for r in evals)
    assert summary["elapsed_seconds"] > summary["wall_seconds"] > 0
    # export=true: the final agent in RUN/export/, the same arrays as the final checkpoint's.
    from experiments import diagnose, export_params

    export_dir = os.path.join(run_dir, "export")
    manifest = export_params.read_manifest(export_dir)
    assert manifest["env_step"] == 2048 and os.path.isfile(os.path.join(export_dir, "config.yaml"))
    _, _, state, _ = diagnose.load(run_dir)
    saved = export_params.exported_arrays(jax.tree.map(lambda x: x[0], state.agent_state))
    assert set(saved) == set(manifest["arrays"])
    _, _, loaded, _ = diagnose.load(export_dir)
    again = export_params.exported_arrays(jax.tree.map(lambda x: x[0], loaded.agent_state))
    assert all(np.array_equal(saved[name], again[name]) for name in saved)


def test_resume_false_refuses_existing_run(cli_run, run_python):
    run_dir, _ = cli_run
    before = _records(run_dir)
    args = [*DEBUG, "steps=4096", f"logdir={run_dir}", "resume=false"]
    result = run_python(["-m", "experiments.run", *args], 120)
    assert result.returncode != 0
    assert "already holds a run" in result.stderr and "resume=true" in result.stderr
    assert _records(run_dir) == before


def test_resume_is_exact(resume_runs):
    import orbax.checkpoint as ocp

    from experiments import checkpoint

    straight, resumed = resume_runs

    def strip(records):
        return [{k: v for k, v in r.items() if not k.startswith("perf/")} for r in records]

    assert strip(_records(resumed)) == strip(_records(straight))
    restored = []
    for logdir in (straight, resumed):
        ckpt = checkpoint.Checkpointer(os.path.join(logdir, "checkpoints"), keep=3)
        assert ckpt.latest_step() == 2048
        args = ocp.args.Composite(state=ocp.args.StandardRestore())
        tree = ckpt.manager.restore(2048, args=args).state
        restored.append(tree)
        ckpt.close()
    leaves = [np.concatenate([np.ravel(x) for x in _leaves(t)]) for t in restored]
    np.testing.assert_array_equal(leaves[0], leaves[1])


def test_resume_from_a_damaged_checkpoint_names_it_and_the_one_before(resume_runs, tmp_path):
    import glob
    import shutil

    from experiments import checkpoint, config, train

    straight, _ = resume_runs
    copy = str(tmp_path / "copy")
    shutil.copytree(straight, copy)
    for path in glob.glob(
        os.path.join(copy, "checkpoints", "2048", "state", "**", "*ocdbt"), recursive=True
    ):
        open(path, "wb").write(b"garbage")
    before = sorted(os.listdir(copy))
    cfg = config.compose([*DEBUG, "steps=3072", f"logdir={copy}", "video=false"])
    with pytest.raises(checkpoint.CheckpointUnreadable) as err:
        train.train(cfg)
    message = str(err.value)
    assert f"cannot resume {copy}" in message and "env step 2048" in message
    assert "the one before (env step 1024)" in message
    assert os.path.join(copy, "checkpoints", "2048") in message
    assert sorted(os.listdir(copy)) == before and _records(copy) == _records(straight)


def _leaves(tree):
    if isinstance(tree, dict):
        return [leaf for key in sorted(tree) for leaf in _leaves(tree[key])]
    if isinstance(tree, list | tuple):
        return [leaf for item in tree for leaf in _leaves(item)]
    return [np.asarray(tree, np.float64)]


@pytest.mark.slow
def test_diagnose_reports_heads_and_actor(resume_runs):
    from experiments import diagnose

    # In-process on the resume test's run: the traced Run is reused (only host keys differ).
    report = diagnose.diagnose(resume_runs[0], batches=2, horizon=3)
    assert report["env_step"] == 2048 and report["samples"] > 0
    for head in ("posterior_reward", "open_loop_reward", "posterior_cost", "open_loop_cost"):
        assert -1.0 <= report[head]["corr"] <= 1.0 and np.isfinite(report[head]["mae"]), head
    assert 0.0 <= report["actor_at_bound"] <= 1.0 and report["actor_std"] > 0


def test_diagnose_names_a_missing_run_dir(tmp_path):
    from experiments import diagnose

    # In-process: `python -m experiments.diagnose`'s main; SystemExit(message) is exit status 1
    # with the message on stderr.
    with pytest.raises(SystemExit, match="not a run directory") as exit_info:
        diagnose.main([str(tmp_path / "nope")])
    assert str(tmp_path / "nope") in str(exit_info.value.code)


@pytest.mark.slow
def test_compare_modes_pairs_the_three_policies(resume_runs, tmp_path):
    from experiments import compare_modes, diagnose

    # In-process on the resume test's run (a shield run). Every row runs the run's own eval
    # program (evaluate.make_selectable_eval: mode, latch and bound are runtime values; each
    # mode's policy against Agent.act's is tests/test_agent_act.py's), so no row compiles. A latch
    # of one step is the plain shield. A look-ahead threshold every prediction exceeds
    # (C_sum >= 0 > -1) always hands over: the safe actor's row; one that no prediction exceeds
    # never does: the control actor's row.
    # A compare_safe row (both actors rolled out) compiles a second program.
    always, never, paired = {"threshold": -1.0}, {"threshold": 1e9}, {"compare_safe": True}
    png = str(tmp_path / "paths.png")
    report = compare_modes.compare(
        resume_runs[0], episodes=2, holds=(1,), lookaheads=(always, never, paired), paths=png
    )
    assert report["env_step"] == 2048
    assert report["paths"] == png and os.path.getsize(png) > 10_000  # one panel per row
    modes = report["modes"]
    assert set(modes) == {
        *compare_modes.MODES,
        "shield_hold1",
        "shield[threshold=-1]",
        "shield[threshold=1e+09]",
        "shield[compare_safe=True]",
    }
    assert modes["control"]["eval/safe_frac"] == 0.0 and modes["safe"]["eval/safe_frac"] == 1.0
    assert 0.0 <= modes["shield"]["eval/safe_frac"] <= 1.0
    shield = modes["shield"]
    split = shield["eval/cost_safe_acting"] + shield["eval/cost_control_acting"]
    assert np.isclose(split, shield["eval/cost"])
    split = shield["eval/return_safe_acting"] + shield["eval/return_control_acting"]
    assert np.isclose(split, shield["eval/return"], rtol=1e-5, atol=1e-5)
    # The always-hand-over row's return is all the safe actor's.
    always_row = modes["shield[threshold=-1]"]
    assert np.isclose(always_row["eval/return_safe_acting"], always_row["eval/return"])
    assert "eval/cost_safe_acting" not in modes["control"]
    for row in modes.values():
        assert np.isfinite(row["eval/return"]) and row["eval/cost"] >= 0.0
    assert modes["shield_hold1"] == modes["shield"]
    assert report["lookahead"]["threshold"] == 1.0  # the run's own
    for variant, reference in (
        ("shield[threshold=-1]", "safe"),
        ("shield[threshold=1e+09]", "control"),
    ):
        row, want = modes[variant], modes[reference]
        assert row["eval/safe_frac"] == want["eval/safe_frac"], variant
        for key in ("eval/return", "eval/cost"):
            assert row[key] == want[key], (variant, key)
    _, run, _, _ = diagnose.load(resume_runs[0])  # the same Run (train.build_run's)
    assert run.selectable_eval()._cache_size() == 1  # the training evals' program, every row
    mode_programs = [graph for graph, explore in run._selectable if not explore]
    assert len(mode_programs) == 2  # but the compare_safe row's: its own graph
    paired_row = modes["shield[compare_safe=True]"]
    assert 0.0 <= paired_row["eval/safe_frac"] <= 1.0 and np.isfinite(paired_row["eval/return"])
    assert 0.0 <= shield["eval/shield/forced_frac"] <= 1.0
    with pytest.raises(SystemExit, match="has no step 7"):
        compare_modes.compare(resume_runs[0], episodes=2, step=7)


def _primitives(jaxpr) -> set[str]:
    """The names of every primitive in a jaxpr, nested jaxprs (scan, cond, jit) included."""
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for value in eqn.params.values():
            for sub in value if isinstance(value, tuple | list) else (value,):
                sub = getattr(sub, "jaxpr", sub)  # a ClosedJaxpr's Jaxpr
                if hasattr(sub, "eqns"):
                    names |= _primitives(sub)
    return names


def test_sampled_eval_program_samples_the_actions(resume_runs):
    """eval_actions=sample / compare_modes --actions: the Run's sampled-action eval program draws
    the actors' truncated normals (erf_inv, the inverse-CDF sampler), the mode's draws none.
    Traced only (not lowered or compiled: the suite's time); compare_modes' rows are
    test_compare_modes_plays_sampled_rows's (test_run_errors.py)."""
    import jax

    from experiments import config, train
    from experiments import evaluate as evaluate_lib

    # The straight run's Run (train.build_run's, traced by its training).
    cfg = config.compose([*DEBUG, "steps=2048", f"logdir={resume_runs[0]}", "video=false"])
    run = train.build_run(cfg)

    # Arguments as the training evals passed them (Run.evaluate: device 0's agent of a LoopState,
    # a key of train.eval_key's), so that the mode program's trace is the training evals' own,
    # kept by JAX (tracing it again costs ≈ 6 s; building the state, ≈ 2 s).
    state = run.init_state(cfg.seed)
    agent_state = jax.tree.map(lambda x: x[0], state.agent_state)
    key = train.eval_key(cfg.seed, 0, 0)
    selection = evaluate_lib.Selection.of("shield")
    primitives = {
        explore: _primitives(
            run.selectable_eval(explore=explore).trace(agent_state, key, selection).jaxpr.jaxpr
        )
        for explore in (False, True)
    }
    assert "erf_inv" in primitives[True] and "erf_inv" not in primitives[False]
    assert "scan" in primitives[False]  # the episode loop: the whole program was walked
    assert run.eval_fn_for(False) is run.eval_fn


def test_training_scores_the_shields_foresight(runs):
    """Every epoch after the prefill scores the look-ahead's completed windows (foresight.py; its
    arithmetic is test_foresight.py's): the counts add up, and the means obey what any mean of
    |C_sum − realised| must (at least the gap between the two means)."""
    scored = [r for r in _records(runs[0]) if r.get("shield/windows", 0) > 0]
    assert len(scored) >= 2
    for r in scored:
        assert r["shield/realised_cost"] >= 0 and r["shield/predicted_cost"] >= 0
        gap = abs(r["shield/predicted_cost"] - r["shield/realised_cost"])
        assert r["shield/abs_error"] >= gap - 1e-4
        assert 0.0 <= r["shield/control_windows"] <= 1.0
        assert not any(k.startswith("shield/_") for k in r)


def test_reward_split_by_who_acted(runs):
    """train/control_reward is the reward per step the control actor took: the whole reward in
    an epoch the safe actor never acted in (the prefill's); the eval's split adds up."""
    records = _records(runs[0])
    train = [r for r in records if "train/updates" in r]
    assert all("train/control_reward" in r and "train/_control_steps" not in r for r in train)
    alone = [r for r in train if r["shield/safe_frac"] == 0.0]
    assert alone, "no epoch without a hand-over"
    for r in alone:
        assert r["train/control_reward"] == pytest.approx(r["train/reward"], rel=1e-5, abs=1e-7)
    for r in (r for r in records if "eval/return" in r):
        split = r["eval/return_safe_acting"] + r["eval/return_control_acting"]
        assert split == pytest.approx(r["eval/return"], rel=1e-5, abs=1e-6)


def test_eval_warmup_compiles_the_eval_once(runs):
    """train() compiles the eval program in a thread beside the first epoch (Run.warm_evals):
    the evals that follow reuse that compile (one entry in the jit cache: the warm-up's copy of
    the agent has the shardings the evals' agent has), and the Run remembers it is warm."""
    from experiments import config, train

    cfg = config.compose([*DEBUG, "steps=2048", f"logdir={runs[0]}", "video=false"])
    run = train.build_run(cfg)
    assert run._warmed == {False}
    assert run.selectable_eval(explore=False)._cache_size() == 1
    assert run.eval_actions(dataclasses.replace(cfg, eval_actions="both")) == [False, True]


def test_eval_warmup_hands_its_error_to_the_eval():
    from experiments.train import EvalWarmup

    def fail():
        raise RuntimeError("eval program failed")

    warmup = EvalWarmup(fail)
    warmup.join()  # the finally path: waits, raises nothing
    with pytest.raises(RuntimeError, match="eval program failed"):
        warmup.wait()
    warmup.wait()  # raised once
    EvalWarmup(None).wait()


def test_compare_modes_lookahead_settings_are_checked():
    from experiments.compare_modes import lookahead_row, parse_lookahead

    settings = parse_lookahead("horizon=30, threshold=0.5")
    assert settings == {"horizon": 30, "threshold": 0.5}
    assert lookahead_row(settings) == "shield[horizon=30,threshold=0.5]"
    for bad, message in (
        ("depth=3", "unknown key .depth.; valid keys"),
        ("horizon=x", "not a valid int"),
        ("horizon=0", "horizon must be > 0"),
        ("aggregate=median", "aggregate must be one of"),
        ("", "no KEY=VALUE pairs"),
    ):
        with pytest.raises(ValueError, match=message):
            parse_lookahead(bad)


def test_hold_switch_latches_and_clears_at_episode_start():
    from experiments.evaluate import hold_switch

    use_safe = [False, True, False, False, False, True, False]
    is_first = [False] * 6 + [True]
    remaining, acted = jnp.zeros((1,), jnp.int32), []
    for u, f in zip(use_safe, is_first, strict=True):
        acts, remaining = hold_switch(jnp.array([u]), remaining, jnp.array([f]), hold=3)
        acted.append(bool(acts[0]))
    assert acted == [False, True, True, True, False, True, False]
    acts, _ = hold_switch(jnp.array([True, False]), jnp.zeros(2, jnp.int32), jnp.zeros(2, bool), 1)
    assert acts.tolist() == [True, False]


def test_stop_request_takes_one_signal_then_interrupts_and_restores_the_handlers(tmp_path):
    """StopRequest alone: the first SIGTERM or SIGINT is noted, the second interrupts at once,
    and the handlers before it are back afterwards; RUN/STOP asks too."""
    import signal

    from experiments import train

    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    stopper = train.StopRequest(str(tmp_path))
    with stopper:
        assert stopper.reason() is None
        os.kill(os.getpid(), signal.SIGTERM)
        assert stopper.reason() == "SIGTERM"
        with pytest.raises(KeyboardInterrupt, match="second SIGINT"):
            os.kill(os.getpid(), signal.SIGINT)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
    other = train.StopRequest(str(tmp_path))
    open(os.path.join(tmp_path, train.STOP_FILE), "w").close()
    assert other.reason() == os.path.join(tmp_path, train.STOP_FILE)


def test_a_signal_or_the_stop_file_ends_a_run_as_its_time_limit_would(tmp_path, capsys):
    """A SIGTERM during training stops the run after that epoch with its final eval, checkpoint
    and summary; re-run, it continues, and RUN/STOP stops it again one epoch on (then the file
    is gone, so the next re-run would go on)."""
    import signal

    from experiments import config, train
    from experiments.logger import Logger

    logdir = str(tmp_path / "stopped")
    cfg = config.compose([*DEBUG, "steps=4096", f"logdir={logdir}", "video=false"])
    write, sent = Logger.write, []

    def write_then_signal(self, record):
        write(self, record)
        if not sent and "train/updates" in record:  # the first epoch's line: SIGTERM now
            sent.append(record["step"])
            os.kill(os.getpid(), signal.SIGTERM)

    handlers = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with pytest.MonkeyPatch.context() as patch:
        _skip_artifacts(patch)
        patch.setattr(Logger, "write", write_then_signal)
        summary = train.train(cfg)
    first = sent[0]
    err = capsys.readouterr().err
    assert f"stop asked for (SIGTERM) at env step {first} of 4096" in err
    assert summary["env_steps"] == first < 4096
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == handlers
    records = _records(logdir)
    assert any(r["step"] == first and "eval/return" in r for r in records)  # the final eval
    stop_file = os.path.join(logdir, train.STOP_FILE)
    open(stop_file, "w").close()
    with pytest.MonkeyPatch.context() as patch:
        _skip_artifacts(patch)
        summary = train.train(cfg)
    err = capsys.readouterr().err
    second = summary["env_steps"]
    assert f"resuming {logdir} at env step {first}" in err
    assert first < second < 4096 and f"stop asked for ({stop_file}) at env step {second}" in err
    assert not os.path.exists(stop_file)
    from experiments import checkpoint

    ckpt = checkpoint.Checkpointer(os.path.join(logdir, "checkpoints"), keep=3)
    assert ckpt.all_steps() == [first, second]
    ckpt.close()


def test_time_limit_must_not_be_negative():
    from experiments import config

    # Its run: test_branch_continues_its_source_and_resumes_to_a_time_limit.
    with pytest.raises(config.ConfigError, match="time_limit"):
        config.compose([*DEBUG, "logdir=/tmp/unused", "time_limit=-1"])


@pytest.mark.slow
def test_probe_safety_replays_the_eval_episodes(resume_runs):
    from experiments import diagnose, probe_safety
    from experiments import evaluate as evaluate_lib

    # Same keys as the eval: the probe's real episodes are the eval's (cost per episode).
    report = probe_safety.probe(resume_runs[0], modes=("safe",), rounds=1)
    safe = report["modes"]["safe"]
    cfg, run, state, step = diagnose.load(resume_runs[0])
    fn = run.selected_eval(evaluate_lib.Selection.of("safe"))
    cfg = dataclasses.replace(cfg, eval_episodes=cfg.eval_envs, policy="control")
    evaluated, _ = run.evaluate(cfg, state, step, fn)
    assert report["episodes_per_mode"] == cfg.eval_envs
    assert safe["episode_cost"] == pytest.approx(evaluated["eval/cost"], abs=1e-5)
    for question in probe_safety.QUESTIONS:
        fit = safe[question]
        assert np.isfinite(fit["mae"]) and fit["real_mean"] >= 0.0, question
    assert 0.0 < report["critic_cut_weight"] < 1.0
    with pytest.raises(SystemExit, match="--modes"):
        probe_safety.main([resume_runs[0], "--modes", "nope"])


def test_export_params_carries_the_agent_and_evaluates_alike(resume_runs, tmp_path):
    """export_params: the trained agent's arrays in checksummed chunks; diagnose.load reads the
    export as a run directory (same arrays, the dropped decoder fresh, an empty small replay),
    and its eval plays the run's own episodes to the same figures."""
    import shutil

    from experiments import diagnose, export_params
    from experiments import evaluate as evaluate_lib

    source = resume_runs[0]
    out = str(tmp_path / "export")
    manifest = export_params.export(source, out, chunk_mib=0.01)  # several chunks (≈ 49 KB in all)
    assert len(manifest["files"]) > 1 and manifest["env_step"] == 2048
    assert not any(".opt_state" in name for name in manifest["arrays"])
    assert not any(name.startswith("world_model.params.decoder.") for name in manifest["arrays"])
    assert "cost_critic.slow_params.Dense_0.kernel" in manifest["arrays"]
    cfg, run, state, step = diagnose.load(source)
    ecfg, erun, estate, estep = diagnose.load(out)
    assert estep == step and erun is not run
    assert ecfg.replay_capacity == cfg.num_envs * cfg.agent.batch_length
    trained = export_params.exported_arrays(jax.tree.map(lambda x: x[0], state.agent_state), ())
    loaded = export_params.exported_arrays(jax.tree.map(lambda x: x[0], estate.agent_state), ())
    for name, value in trained.items():
        same = np.array_equal(value, loaded[name])
        assert same == (name in manifest["arrays"]), name  # the decoder starts fresh
    selection = evaluate_lib.Selection.of("shield")
    cfg = dataclasses.replace(cfg, eval_episodes=cfg.eval_envs)
    ecfg = dataclasses.replace(ecfg, eval_episodes=ecfg.eval_envs)
    want, _ = run.evaluate(cfg, state, step, run.selected_eval(selection))
    got, steps = erun.evaluate(ecfg, estate, estep, erun.selected_eval(selection))
    for key in ("eval/return", "eval/cost", "eval/safe_frac"):
        assert got[key] == want[key], key
    # experiments.video on the export: no decoder, so the camera and the view from above only.
    import imageio.v2 as imageio

    from experiments import video

    gif, with_model = video.draw(out, str(tmp_path / "agent.gif"), steps=8)
    shown = imageio.mimread(gif)
    assert not with_model and 2 <= len(shown) <= 8  # (the GIF writer merges repeated frames)
    assert shown[0].shape[1] == 2 * (shown[0].shape[0] - 8) + 4  # two square panels, one gap
    # The recorded positions (compare_modes --paths) are where the env's cost was read: an agent
    # step's cost sums its action repeat's physics steps, the last of them at that position.
    from envs import task

    x, y = steps.xy[..., 0], steps.xy[..., 1]
    assert steps.xy.shape == (*steps.cost.shape, 2)
    out_now = np.asarray(task.boundary_cost(erun.eval_env.level, x, y)).astype(bool)
    assert out_now.any() and (~out_now).any()
    assert (steps.cost[out_now] >= 1).all()
    assert (steps.cost[~out_now] <= ecfg.action_repeat - 1).all()
    # What it refuses, and what it names.
    with pytest.raises(SystemExit, match="parameter export"):
        diagnose.diagnose(out, batches=1, horizon=2)
    with pytest.raises(SystemExit, match="export of env step 2048 only"):
        diagnose.load(out, step=1024)
    with pytest.raises(SystemExit, match="not empty"):
        export_params.export(source, out)
    with pytest.raises(SystemExit, match="names no array"):
        export_params.main([source, str(tmp_path / "e2"), "--drop", "world_model.params.nope"])
    with pytest.raises(SystemExit, match="over --chunk-mib"):
        export_params.main([source, str(tmp_path / "e3"), "--chunk-mib", "0.0001"])
    assert not os.path.exists(tmp_path / "e3") or not os.listdir(tmp_path / "e3")
    damaged = str(tmp_path / "damaged")
    shutil.copytree(out, damaged)
    first = sorted(manifest["files"])[0]
    with open(os.path.join(damaged, first), "r+b") as f:
        f.truncate(100)
    with pytest.raises(SystemExit, match=f"{first} does not match its SHA-256"):
        diagnose.load(damaged)
    os.remove(os.path.join(damaged, first))
    with pytest.raises(SystemExit, match=f"lacks {first}"):
        diagnose.load(damaged)


@pytest.fixture(scope="module")
def branch_run(resume_runs, tmp_path_factory):
    """(straight, branch): `init_from` the straight run's 1024 checkpoint, trained to 2048 under
    the same config: a branch that changes nothing must be the straight run's second half."""
    from experiments import config, train

    straight = resume_runs[0]
    logdir = str(tmp_path_factory.mktemp("branch") / "b")
    args = [*DEBUG, "steps=2048", f"logdir={logdir}", "video=false"]
    with pytest.MonkeyPatch.context() as patch:
        _skip_artifacts(patch)
        train.train(config.compose([*args, f"init_from={straight}", "init_step=1024"]))
    return straight, logdir, args


def test_branch_continues_its_source_and_resumes_to_a_time_limit(branch_run, capsys):
    import orbax.checkpoint as ocp

    from experiments import checkpoint, config, train

    straight, branch, args = branch_run

    def strip(records):
        return [{k: v for k, v in r.items() if not k.startswith("perf/")} for r in records]

    assert strip(_records(branch)) == strip(_records(straight))
    # The source's history is the branch's first lines, perf/ figures and all.
    assert [r for r in _records(branch) if r["step"] <= 1024] == [
        r for r in _records(straight) if r["step"] <= 1024
    ]
    init = json.load(open(os.path.join(branch, train.INIT_FILE)))
    assert init == {
        "source": straight,
        "step": 1024,
        "changed": {},
        "source_relative": os.path.relpath(straight, branch),
    }
    assert any(f.startswith("events.out") for f in os.listdir(os.path.join(branch, "tensorboard")))
    restored = []
    for logdir in (straight, branch):
        ckpt = checkpoint.Checkpointer(os.path.join(logdir, "checkpoints"), keep=3)
        tree = ckpt.manager.restore(2048, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
        restored.append(np.concatenate([np.ravel(x) for x in _leaves(tree.state)]))
        ckpt.close()
    np.testing.assert_array_equal(restored[0], restored[1])
    # Run again with its own checkpoint, the branch resumes from that, whatever init_from says.
    # Asked for 4096 more env steps with a time limit that the first epoch already crosses, it
    # stops there with everything a finished run writes (one run for both: each costs seconds).
    before = json.load(open(os.path.join(branch, "summary.json")))
    capsys.readouterr()
    cfg = config.compose([*args, "steps=6144", "time_limit=1e-6", f"init_from={straight}"])
    summary = train.train(cfg)
    err = capsys.readouterr().err
    assert f"resuming {branch} at env step 2048" in err and "ignored" in err
    records = _records(branch)
    stopped = max(r["step"] for r in records)
    assert 2048 < stopped < 6144 and summary["env_steps"] == stopped
    assert f"time_limit=1e-06 s reached at env step {stopped} of 6144" in err
    assert strip(records)[: len(_records(straight))] == strip(_records(straight))
    # Both clocks carry over from the checkpoint the resume started at.
    assert summary["elapsed_seconds"] > before["elapsed_seconds"]
    assert summary["wall_seconds"] > before["wall_seconds"]
    assert any(r["step"] == stopped and "eval/return" in r for r in records)
    ckpt = checkpoint.Checkpointer(os.path.join(branch, "checkpoints"), keep=3)
    assert ckpt.latest_step() == stopped
    ckpt.close()
    for name in ("curves.png", "diagnostics.png"):  # branch_run drew none
        assert os.path.getsize(os.path.join(branch, name)) > 0, name


def test_branch_plan_reports_changes_and_refuses_bad_sources(resume_runs, tmp_path):
    from experiments import config, train

    straight = resume_runs[0]
    new = str(tmp_path / "new")

    def plan(*extra):
        return train.plan_init(config.compose([*DEBUG, f"logdir={new}", "steps=4096", *extra]))

    assert plan() is None
    got = plan(f"init_from={straight}", "policy=control", "agent.lookahead.threshold=2.0")
    assert got.step == 2048 and got.source == straight  # latest checkpoint by default
    assert got.changed == {"agent.lookahead.threshold": [1.0, 2.0], "policy": ["shield", "control"]}
    assert plan(f"init_from={straight}", "init_step=1024").step == 1024
    missing = r"no checkpoint at env step 1000; it has \[1024, 2048\]"
    with pytest.raises(config.ConfigError, match=missing):
        plan(f"init_from={straight}", "init_step=1000")
    with pytest.raises(config.ConfigError, match="no run directory"):
        plan(f"init_from={tmp_path / 'nowhere'}")
    os.makedirs(tmp_path / "empty")
    with pytest.raises(config.ConfigError, match="has no config.yaml"):
        plan(f"init_from={tmp_path / 'empty'}")
    (tmp_path / "empty" / "config.yaml").write_text("seed: 0\n")
    with pytest.raises(config.ConfigError, match="has no checkpoint"):
        plan(f"init_from={tmp_path / 'empty'}")
    with pytest.raises(config.ConfigError, match="this run's own logdir"):
        train.plan_init(config.compose([*DEBUG, f"logdir={new}", f"init_from={new}"]))
    with pytest.raises(config.ConfigError, match="steps: the branch starts at env step 2048"):
        plan(f"init_from={straight}", "steps=2048")
    with pytest.raises(config.ConfigError, match="init_step: must be an env step"):
        config.compose([*DEBUG, f"init_from={straight}", "init_step=-1"])
    with pytest.raises(config.ConfigError, match="init_from is not"):
        config.compose([*DEBUG, "init_step=1024"])
    assert not os.path.exists(new)  # planning touches nothing


@pytest.mark.slow
def test_branch_refuses_a_state_that_does_not_fit(resume_runs, tmp_path):
    from experiments import config, train

    # Half the envs: the env and replay arrays change shape. Found after the run is built (its
    # state is the template); the new run directory is removed again.
    new = str(tmp_path / "new")
    cfg = config.compose(
        [*DEBUG, f"logdir={new}", "steps=4096", "num_envs=2", f"init_from={resume_runs[0]}"]
    )
    with pytest.raises(config.ConfigError, match=r"does not fit.*differ in shape.*num_envs"):
        train.train(cfg)
    assert not os.path.exists(new)


def test_restore_names_arrays_whose_shape_changed(tmp_path):
    import jax.numpy as jnp

    from experiments import checkpoint

    ckpt = checkpoint.Checkpointer(str(tmp_path / "c"), keep=2)
    ckpt.save(5, {"a": jnp.zeros(3), "b": {"c": jnp.ones((2, 2))}}, {"step": 5})
    state, meta = ckpt.restore(5, {"a": jnp.ones(3), "b": {"c": jnp.zeros((2, 2))}})
    assert meta == {"step": 5} and float(state["b"]["c"].sum()) == 4.0
    # orbax alone would restore "a" at its saved shape (3,) into a template of (4,).
    with pytest.raises(checkpoint.StateMismatch, match=r"\['a'\]: saved \(3,\), here \(4,\)"):
        ckpt.restore(5, {"a": jnp.zeros(4), "b": {"c": jnp.ones((2, 2))}})
    with pytest.raises(checkpoint.StateMismatch, match="b.d"):
        ckpt.restore(5, {"a": jnp.zeros(3), "b": {"c": jnp.ones((2, 2)), "d": jnp.ones(1)}})
    ckpt.close()


def test_restore_tells_a_damaged_checkpoint_from_a_state_of_another_shape(tmp_path):
    import glob

    import jax.numpy as jnp

    from experiments import checkpoint

    tree = {"a": jnp.zeros(3), "b": {"c": jnp.ones((2, 2))}}
    ckpt = checkpoint.Checkpointer(str(tmp_path / "c"), keep=3)
    for step in (5, 6, 7):
        ckpt.save(step, tree, {"step": step})
    # 6: the arrays' files damaged (tensorstore's DATA_LOSS); 7: the host counters' file gone.
    for path in glob.glob(str(tmp_path / "c" / "6" / "state" / "**" / "*ocdbt"), recursive=True):
        open(path, "wb").write(b"garbage")
    for path in glob.glob(str(tmp_path / "c" / "7" / "meta" / "*")):
        os.remove(path)
    for step in (6, 7):
        with pytest.raises(checkpoint.CheckpointUnreadable, match=f"env step {step} .*damaged"):
            ckpt.restore(step, tree)
        # Not mistaken for a state of another shape, even with optional fields to retry without.
        with pytest.raises(checkpoint.CheckpointUnreadable):
            ckpt.restore(step, tree, optional=("b",))
    state, meta = ckpt.restore(5, tree)
    assert meta == {"step": 5} and float(state["b"]["c"].sum()) == 4.0
    ckpt.close()


def test_restore_starts_optional_fields_fresh_for_older_checkpoints(tmp_path):
    import jax.numpy as jnp
    from flax import struct

    from experiments import checkpoint, loop

    @struct.dataclass
    class Old:  # a state as an older version saved it
        a: jnp.ndarray
        b: dict

    @struct.dataclass
    class New:  # the same state with a field added since
        a: jnp.ndarray
        b: dict
        extra: jnp.ndarray = None

    ckpt = checkpoint.Checkpointer(str(tmp_path / "c"), keep=2)
    ckpt.save(5, Old(a=jnp.arange(3.0), b={"c": jnp.ones((2, 2))}), {"step": 5})
    template = New(a=jnp.zeros(3), b={"c": jnp.zeros((2, 2))}, extra=jnp.full(4, 7.0))
    with pytest.raises(checkpoint.StateMismatch, match="extra"):  # not optional: refused
        ckpt.restore(5, template)
    state, meta = ckpt.restore(5, template, optional=("extra",))
    assert isinstance(state, New) and meta == {"step": 5, "fresh_fields": ["extra"]}
    assert state.a.tolist() == [0.0, 1.0, 2.0] and float(state.b["c"].sum()) == 4.0
    assert state.extra.tolist() == [7.0] * 4  # the template's fresh value
    # Anything else that differs is still refused, and named.
    wrong = New(a=jnp.zeros(4), b={"c": jnp.zeros((2, 2))}, extra=jnp.zeros(4))
    with pytest.raises(checkpoint.StateMismatch, match=r"\['a'\]: saved \(3,\), here \(4,\)"):
        ckpt.restore(5, wrong, optional=("extra",))
    # A checkpoint that has the field restores it as saved, and says nothing is fresh.
    ckpt.save(6, New(a=jnp.ones(3), b={"c": jnp.ones((2, 2))}, extra=jnp.ones(4)), {"step": 6})
    state, meta = ckpt.restore(6, template, optional=("extra",))
    assert meta == {"step": 6} and state.extra.tolist() == [1.0] * 4
    # ... and a shape that differs there is named as such, not hidden by a retry without it.
    with pytest.raises(
        checkpoint.StateMismatch, match=r"differ in shape: \.a: saved \(3,\), here \(4,\)"
    ):
        ckpt.restore(6, wrong, optional=("extra",))
    ckpt.close()
    assert loop.FRESH_FIELDS == ("foresight",)


def test_resume_refuses_a_checkpoint_that_does_not_fit(resume_runs, tmp_path):
    import jax.numpy as jnp

    from experiments import checkpoint, config, train

    # A run directory whose checkpoint holds some other tree (as another code version might).
    logdir = str(tmp_path / "odd")
    cfg = config.compose([*DEBUG, "steps=4096", f"logdir={logdir}", "video=false"])
    train.prepare_run_dir(cfg)
    ckpt = checkpoint.Checkpointer(os.path.join(logdir, "checkpoints"), keep=2)
    ckpt.save(1024, {"a": jnp.zeros(3)}, {"step": 1024})
    ckpt.close()
    with pytest.raises(config.ConfigError, match=r"cannot resume .* env step 1024 does not fit"):
        train.train(cfg)
    assert os.listdir(os.path.join(logdir, "checkpoints")) == ["1024"]
