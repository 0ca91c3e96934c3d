"""Config overrides: typed, validated, unknown keys rejected (no silent new keys)."""

import dataclasses

import pytest

from o2a_jax.config import ConfigError, apply_overrides, from_dict, to_dict


@dataclasses.dataclass(frozen=True)
class _Inner:
    lr: float = 1e-4
    name: str = "adamw"
    sizes: tuple[int, ...] = (1, 2)


@dataclasses.dataclass(frozen=True)
class _Outer:
    steps: int = 10
    inner: _Inner = _Inner()
    flag: bool = False


def test_override_sets_nested_typed_values():
    cfg = apply_overrides(_Outer(), ["inner.lr=3e-4", "steps=7", "flag=true", "inner.sizes=[4,5]"])
    assert cfg.inner.lr == pytest.approx(3e-4)
    assert cfg.steps == 7 and cfg.flag is True and cfg.inner.sizes == (4, 5)


def test_unknown_key_is_an_error_naming_it():
    with pytest.raises(ConfigError, match="inner.lrr"):
        apply_overrides(_Outer(), ["inner.lrr=1"])


def test_wrong_type_is_an_error_naming_the_key():
    with pytest.raises(ConfigError, match="steps"):
        apply_overrides(_Outer(), ["steps=1.5"])


def test_json_round_trip():
    cfg = apply_overrides(_Outer(), ["inner.name=sgd"])
    assert from_dict(_Outer, to_dict(cfg)) == cfg
