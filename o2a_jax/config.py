"""Typed, frozen configuration dataclasses and command-line overrides (stdlib only).

Every experiment config is a tree of frozen dataclasses. `apply_overrides(cfg, ["a.b=3"])`
returns a new tree; an unknown key or a value that does not parse as the field's type raises
`ConfigError` naming the key, before anything is traced or compiled. `to_dict` / `from_dict`
give the JSON form that is saved into every checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from typing import Any


class ConfigError(ValueError):
    """A configuration key, type or value is wrong; the message names the offending key."""


FieldCheck = tuple[str, bool, str]
"""(field name, whether its value passes, what was expected), e.g. ("steps", s >= 1, ">= 1")."""


def check_fields(
    obj: object, checks: typing.Iterable[FieldCheck], owner: str | None = None
) -> None:
    """Raise ConfigError at the first failed check of `obj`'s fields, in the one format
    `<owner>.<field>: <value!r>, expected <expected>`; `owner` defaults to `obj`'s class name
    (a subclass's own)."""
    for name, ok, expected in checks:
        if not ok:
            where = owner or type(obj).__name__
            raise ConfigError(f"{where}.{name}: {getattr(obj, name)!r}, expected {expected}")


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _strip_optional(tp: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Convert `value` (already JSON-decoded, or a raw string) to type `tp`, or raise."""
    inner, optional = _strip_optional(tp)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"config key '{key}': None is not allowed (expected {tp})")
    if dataclasses.is_dataclass(inner):
        if isinstance(value, inner):
            return value
        if isinstance(value, dict):
            return from_dict(inner, value, prefix=key + ".")
        raise ConfigError(f"config key '{key}': expected a mapping for {inner.__name__}")
    origin = typing.get_origin(inner)
    if origin is tuple:
        args = typing.get_args(inner)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"config key '{key}': expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"config key '{key}': expected {len(args)} items, got {len(value)}")
        pairs = enumerate(zip(args, value, strict=True))
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (a, v) in pairs)
    if origin is typing.Literal:
        allowed = typing.get_args(inner)
        if value not in allowed:
            raise ConfigError(f"config key '{key}': {value!r} is not one of {allowed}")
        return value
    if inner is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key '{key}': expected true/false, got {value!r}")
    if inner is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key '{key}': expected an integer, got {value!r}")
        return value
    if inner is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"config key '{key}': expected a number, got {value!r}")
        return float(value)
    if inner is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{key}': expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    """Build dataclass `cls` from a (possibly partial) dict; unknown keys raise ConfigError."""
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"unknown config key(s) {[prefix + u for u in unknown]}; "
            f"known keys of {cls.__name__}: {sorted(names)}"
        )
    kwargs = {k: _coerce(v, hints[k], prefix + k) for k, v in data.items()}
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate()
    return obj


def to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-ready nested dict of a dataclass tree (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _parse_value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw  # bare strings such as bfloat16 or a path


def add_override_flag(parser: argparse.ArgumentParser, example: str = "train.steps=100") -> None:
    """Add the repeatable `--set KEY=VALUE` flag (into `args.overrides`) that `apply_overrides`
    takes, so every command spells and documents config overrides the same way."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override a config field, e.g. {example} (repeatable; values parsed as JSON, "
        "else as strings; all overrides are applied together, then validated)",
    )


def apply_overrides(cfg: Any, overrides: list[str] | tuple[str, ...]) -> Any:
    """Return `cfg` with `key.sub=value` overrides applied (values parsed as JSON, else str).

    All overrides are applied together: each config dataclass is rebuilt once with every
    field of it that an override names, and only then validated, so fields that must change
    together (a model width and the widths derived from it) can be set in one call. A later
    override of the same key wins.
    """
    tree: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        path = key.split(".")
        node = tree
        for i, name in enumerate(path[:-1]):
            child = node.setdefault(name, {})
            if isinstance(child, _Leaf):
                raise ConfigError(
                    f"config key '{key}': '{'.'.join(path[: i + 1])}' is also set as a whole"
                )
            node = child
        if isinstance(node.get(path[-1]), dict):
            raise ConfigError(f"config key '{key}': its fields are also set one by one")
        node[path[-1]] = _Leaf(_parse_value(raw.strip()), key)
    return _apply_tree(cfg, tree, "")


@dataclasses.dataclass(frozen=True)
class _Leaf:
    """One override's parsed value and the key it was given as."""

    value: Any
    key: str


def _apply_tree(obj: Any, tree: dict[str, Any], prefix: str) -> Any:
    """`obj` with the overrides in `tree` ({field: _Leaf | subtree}) applied, validated once."""
    if not dataclasses.is_dataclass(obj):
        first = next(iter(tree))
        raise ConfigError(
            f"config key '{prefix}{first}': '{prefix.rstrip('.')}' is not a config section"
        )
    names = {f.name for f in dataclasses.fields(obj)}
    hints = _field_types(type(obj))
    changes = {}
    for head, sub in tree.items():
        full = sub.key if isinstance(sub, _Leaf) else prefix + head
        if head not in names:
            raise ConfigError(
                f"unknown config key '{full}' ('{head}' not in {type(obj).__name__}: "
                f"{sorted(names)})"
            )
        if isinstance(sub, _Leaf):
            changes[head] = _coerce(sub.value, hints[head], sub.key)
        else:
            changes[head] = _apply_tree(getattr(obj, head), sub, f"{prefix}{head}.")
    out = dataclasses.replace(obj, **changes)
    validate = getattr(out, "validate", None)
    if callable(validate):
        validate()
    return out
