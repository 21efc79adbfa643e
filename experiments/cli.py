"""One typed `key=value` parser for the programs that take arguments of their own.

`experiments.run` and the training options go through Hydra (experiments/config.py). The tools
beside it take a few keys of their own: `bench_train` (epochs, out; the rest are run overrides),
`bench_lookahead` (its sweep), `probe_actor` (BehaviourConfig fields) and `compare_modes
--lookahead` (LookaheadConfig fields). They share this parser, so each key gets its own type
(an int stays an int, `true` is a bool, `1,16,256` a tuple of ints) and every bad argument gets
the same kind of error: it names the program, the argument and what was expected.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable, Iterable, Mapping

Cast = Callable[[str], object]


class ArgumentError(ValueError):
    """A bad `key=value` argument; the message names the program, the key and the value."""


def parse_bool(text: str) -> bool:
    """true/false, yes/no, on/off or 1/0 (any case)."""
    value = text.strip().lower()
    if value in ("true", "yes", "on", "1"):
        return True
    if value in ("false", "no", "off", "0"):
        return False
    raise ValueError(text)


def int_tuple(text: str) -> tuple[int, ...]:
    """`1,16,256` -> (1, 16, 256); empty items are skipped, so `5,` is (5,)."""
    return tuple(int(part) for part in text.split(",") if part.strip())


def optional(cast: Cast) -> Cast:
    """`cast`, or None for `none` / `null` (any case)."""

    def parse(text: str) -> object:
        return None if text.strip().lower() in ("none", "null") else cast(text)

    parse.__name__ = f"{getattr(cast, '__name__', 'value')} or null"
    return parse


_SCALARS: dict[type, Cast] = {int: int, float: float, str: str, bool: parse_bool}


def field_types(cls: type) -> dict[str, Cast]:
    """The casts of a dataclass's scalar fields (int, float, str, bool, or one of them | None),
    by field name; nested dataclasses and other types are left out (not settable as one value)."""
    hints = typing.get_type_hints(cls)  # resolves postponed (string) annotations
    out = {}
    for field in dataclasses.fields(cls):
        hint = hints[field.name]
        args = typing.get_args(hint)
        if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
            rest = [a for a in args if a is not type(None)]
            if len(rest) == 1 and rest[0] in _SCALARS and len(args) == 2:
                out[field.name] = optional(_SCALARS[rest[0]])
        elif hint in _SCALARS:
            out[field.name] = _SCALARS[hint]
    return out


def casts_from_defaults(defaults: Mapping[str, object]) -> dict[str, Cast]:
    """The casts of a program's own keys, by the type of each default: a tuple takes
    comma-separated ints, a bool true/false, an int or float its number; anything else (a
    string, or None for "unset") is taken as a string."""

    def cast(value: object) -> Cast:
        if isinstance(value, tuple):
            return int_tuple
        if isinstance(value, bool):  # before int: bool is an int subclass
            return parse_bool
        if isinstance(value, int | float):
            return type(value)
        return str

    return {key: cast(value) for key, value in defaults.items()}


def type_name(cast: Cast) -> str:
    """How an error names what a key takes: int, float, bool, int_tuple, ..."""
    names = {"parse_bool": "bool (true/false)", "int_tuple": "comma-separated ints"}
    name = getattr(cast, "__name__", str(cast))
    return names.get(name, name)


def parse_pairs(
    items: Iterable[str],
    casts: Mapping[str, Cast],
    *,
    program: str,
    rest: list[str] | None = None,
) -> dict:
    """Parse `key=value` items by `casts` (key -> a function from the text to the value).

    An item whose key is not in `casts` is appended to `rest` when a list is given (e.g. run
    overrides that go on to Hydra), else it is an error that lists the valid keys. A later item
    overrides an earlier one. Raises ArgumentError naming the program, the item and the problem.
    """
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ArgumentError(f"{program}: expected KEY=VALUE, got {item!r}")
        if key not in casts:
            if rest is not None:
                rest.append(item)
                continue
            raise ArgumentError(f"{program}: unknown key {key!r}; valid keys: {sorted(casts)}")
        try:
            out[key] = casts[key](value)
        except (TypeError, ValueError):
            raise ArgumentError(
                f"{program}: {key}={value!r} is not a valid {type_name(casts[key])}"
            ) from None
    return out
