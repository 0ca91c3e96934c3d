"""Config overrides: typed, validated, unknown keys rejected (no silent new keys)."""

import argparse
import dataclasses

import pytest

from o2a_jax.config import (
    ConfigError,
    add_override_flag,
    apply_overrides,
    check_fields,
    from_dict,
    to_dict,
)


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


@dataclasses.dataclass(frozen=True)
class _Linked:
    """Two fields that must agree (as a model width and a width derived from it)."""

    width: int = 32
    derived: int = 64

    def __post_init__(self):
        if self.derived != 2 * self.width:
            raise ConfigError(f"derived {self.derived} must be 2 * width {self.width}")


@dataclasses.dataclass(frozen=True)
class _Holder:
    linked: _Linked = _Linked()
    steps: int = 1


def test_overrides_that_must_change_together_apply_in_one_call():
    cfg = apply_overrides(_Holder(), ["linked.width=48", "steps=3", "linked.derived=96"])
    assert (cfg.linked.width, cfg.linked.derived, cfg.steps) == (48, 96, 3)
    # one of them alone leaves the section inconsistent: the section's own check says so
    with pytest.raises(ConfigError, match="must be 2 \\* width 48"):
        apply_overrides(_Holder(), ["linked.width=48"])


def test_later_override_of_the_same_key_wins():
    assert apply_overrides(_Outer(), ["steps=3", "steps=5"]).steps == 5


def test_setting_a_section_and_its_field_is_an_error():
    with pytest.raises(ConfigError, match="inner"):
        apply_overrides(_Outer(), ['inner={"lr": 0.1}', "inner.lr=0.2"])
    with pytest.raises(ConfigError, match="steps.x"):
        apply_overrides(_Outer(), ["steps.x=1"])


def test_the_shared_set_flag_collects_repeated_overrides_in_order():
    parser = argparse.ArgumentParser()
    add_override_flag(parser)
    args = parser.parse_args(["--set", "steps=3", "--set", "inner.name=sgd", "--set", "steps=4"])
    assert args.overrides == ["steps=3", "inner.name=sgd", "steps=4"]
    cfg = apply_overrides(_Outer(), args.overrides)
    assert cfg.steps == 4 and cfg.inner.name == "sgd"
    assert parser.parse_args([]).overrides == []


def test_epoch_based_length_resolves_as_the_official_train_py():
    """steps = epochs x (pairs // batch); the poly decay ends after epochs // 2 epochs."""
    from o2a_jax.run_config import TrainConfig
    from o2a_jax.train.optim import official_schedule

    tc = TrainConfig(epochs=20, global_batch_size=96, max_lr=1e-4, min_lr=0.0)
    resolved = tc.for_dataset(1000)  # 10 full batches per epoch
    assert (resolved.steps, resolved.decay_steps) == (200, 100)
    sched = official_schedule(resolved)
    assert float(sched(49)) == pytest.approx(1e-4 * (1 - 0.5**0.9), rel=1e-5)  # i = 50 of 100
    assert float(sched(99)) == pytest.approx(0.0, abs=1e-12) and float(sched(150)) == 0.0
    assert TrainConfig(epochs=3, global_batch_size=8).for_dataset(80).decay_steps == 10
    assert TrainConfig(steps=50).for_dataset(10) == TrainConfig(steps=50)  # epochs = 0
    with pytest.raises(ConfigError, match="train.epochs"):
        TrainConfig(epochs=2, global_batch_size=96).for_dataset(95)
    with pytest.raises(ConfigError, match="TrainConfig.epochs: -1, expected >= 0"):
        TrainConfig(epochs=-1)


def test_field_checks_name_the_first_failing_field_its_value_and_what_was_expected():
    checks = [("steps", True, ">= 1"), ("flag", False, "true"), ("steps", False, "not reached")]
    with pytest.raises(ConfigError, match=r"^_Outer\.flag: False, expected true$"):
        check_fields(_Outer(), checks)
    with pytest.raises(ConfigError, match=r"^members\[2\]\.flag: False, expected true$"):
        check_fields(_Outer(), checks, owner="members[2]")
    check_fields(_Outer(), checks[:1])  # every check passes


def test_configs_solver_and_protocols_report_a_bad_field_in_the_one_format():
    from o2a_jax.data.config import AugmentConfig, DataConfig
    from o2a_jax.data.record_settings import RecordSettings
    from o2a_jax.data.synthetic.config import SyntheticConfig
    from o2a_jax.eval.protocols import get_protocol
    from o2a_jax.inference.solver import SolverSettings
    from o2a_jax.run_config import TrainConfig

    cases = [
        (lambda: TrainConfig(steps=0), r"TrainConfig\.steps: 0, expected >= 1"),
        (lambda: AugmentConfig(brightness=1.0), r"AugmentConfig\.brightness: 1\.0, expected in"),
        (lambda: SyntheticConfig(num_pairs=0), r"SyntheticConfig\.num_pairs: 0, expected >= 1"),
        (lambda: RecordSettings(crop_size=4), r"RecordSettings\.crop_size: 4, expected >= 8"),
        (lambda: DataConfig(prefetch=-1), r"DataConfig\.prefetch: -1, expected >= 0"),
        (lambda: SolverSettings(sample_size=2), r"SolverSettings\.sample_size: 2, expected >= 3"),
        (
            lambda: get_protocol("linemod", roc_rule="keep"),
            r"EvalProtocol\.roc_rule: 'keep', expected 'clip' or 'drop'",
        ),
    ]
    for build, message in cases:
        with pytest.raises(ConfigError, match=f"^{message}"):
            build()
