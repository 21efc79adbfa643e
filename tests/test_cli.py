"""The tools' shared key=value parser (experiments/cli.py): typed values, named errors.

Nothing here compiles: the parsers are called directly (bench_train, profile_train,
bench_lookahead, probe_actor, compare_modes --lookahead).
"""

import dataclasses

import pytest

from experiments import cli
from nightmare_jax.config import BehaviourConfig, LookaheadConfig


@dataclasses.dataclass
class _Example:
    count: int = 1
    rate: float = 0.5
    name: str = "a"
    flag: bool = False
    limit: float | None = None
    nested: LookaheadConfig = dataclasses.field(default_factory=LookaheadConfig)


def test_field_types_cast_by_annotation():
    casts = cli.field_types(_Example)
    assert sorted(casts) == ["count", "flag", "limit", "name", "rate"]  # nested left out
    parsed = cli.parse_pairs(
        ["count=3", "rate=1e-3", "name=b", "flag=TRUE", "limit=null"], casts, program="t"
    )
    assert parsed == {"count": 3, "rate": 1e-3, "name": "b", "flag": True, "limit": None}
    assert type(parsed["count"]) is int and type(parsed["rate"]) is float
    assert cli.parse_pairs(["limit=2", "flag=0"], casts, program="t") == {
        "limit": 2.0,
        "flag": False,
    }
    behaviour = cli.field_types(BehaviourConfig)  # the real config, postponed annotations
    assert behaviour["horizon"] is int and behaviour["entropy"] is float
    assert behaviour["joint_imagination"] is cli.parse_bool


@pytest.mark.parametrize(
    "items, message",
    [
        (["count"], "t: expected KEY=VALUE, got 'count'"),
        (["=3"], "expected KEY=VALUE"),
        (["size=3"], r"t: unknown key 'size'; valid keys: \['count', 'flag'"),
        (["count=3.5"], "t: count='3.5' is not a valid int"),
        (["flag=maybe"], r"flag='maybe' is not a valid bool \(true/false\)"),
        (["limit=x"], "limit='x' is not a valid float or null"),
    ],
)
def test_bad_pairs_are_named(items, message):
    with pytest.raises(cli.ArgumentError, match=message):
        cli.parse_pairs(items, cli.field_types(_Example), program="t")


def test_unknown_keys_go_to_rest_in_order_and_later_items_win():
    rest = []
    out = cli.parse_pairs(
        ["count=1", "env=car_circle1", "count=2", "agent.batch_size=8"],
        cli.field_types(_Example),
        program="t",
        rest=rest,
    )
    assert out == {"count": 2}
    assert rest == ["env=car_circle1", "agent.batch_size=8"]
    assert cli.int_tuple("1,16, 256,") == (1, 16, 256)


def test_casts_from_defaults_follow_each_default_type():
    casts = cli.casts_from_defaults(
        {"sizes": (1, 2), "flag": False, "count": 3, "rate": 0.5, "out": None, "name": "x"}
    )
    parsed = cli.parse_pairs(
        ["sizes=4,8", "flag=yes", "count=7", "rate=2", "out=/tmp/o", "name=y"], casts, program="t"
    )
    want = {"sizes": (4, 8), "flag": True, "count": 7, "rate": 2.0, "out": "/tmp/o", "name": "y"}
    assert parsed == want
    assert type(parsed["count"]) is int and type(parsed["rate"]) is float
    with pytest.raises(cli.ArgumentError, match="flag='2' is not a valid bool"):
        cli.parse_pairs(["flag=2"], casts, program="t")


def test_bench_train_and_profile_train_split_own_keys():
    from experiments import bench_train, profile_train

    own, overrides = bench_train.parse(["epochs=5", "env=car_circle1", "agent.batch_size=8"])
    assert own == {"epochs": 5, "out": None}
    assert overrides == ["env=car_circle1", "agent.batch_size=8", "preset=default"]
    with pytest.raises(SystemExit, match="bench_train: epochs='many' is not a valid int"):
        bench_train.parse(["epochs=many"])
    own, _ = profile_train.parse(["repeats=2", "trace_dir=/tmp/x"])
    assert own["repeats"] == 2 and own["trace_dir"] == "/tmp/x"
    with pytest.raises(SystemExit, match="profile_train: expected KEY=VALUE"):
        profile_train.parse(["repeats"])


def test_bench_lookahead_args():
    from experiments import bench_lookahead

    args = bench_lookahead.parse_args(["n=1,4", "repeats=2", "out=/tmp/b.json"])
    assert args["n"] == (1, 4) and args["repeats"] == 2 and args["out"] == "/tmp/b.json"
    assert args["h"] == bench_lookahead.PRESETS["quick"]["h"] and args["preset"] == "quick"
    assert bench_lookahead.parse_args(["preset=full"])["model"] == "default"
    for bad, message in (
        (["n=1,x"], "n='1,x' is not a valid comma-separated ints"),
        (["depth=3"], "unknown key 'depth'"),
        (["preset=huge"], "preset must be one of"),
        (["model=tiny"], "model must be 'default' or 'small'"),
    ):
        with pytest.raises(SystemExit, match=message):
            bench_lookahead.parse_args(bad)


def test_probe_actor_rejects_a_bad_override(capsys):
    from experiments import probe_actor

    with pytest.raises(SystemExit):  # before loading anything: the run dir need not exist
        probe_actor.main(["/nonexistent", "horizon=2.5"])
    assert "probe_actor: horizon='2.5' is not a valid int" in capsys.readouterr().err
