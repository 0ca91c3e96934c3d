"""`train.keep_epochs`: the states at the ends of the listed epochs are saved and outlive
`max_to_keep`, in one run and across a stop and resume; the key is checked against the length."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from helpers.array_source import ArraySource
from helpers.fake_model import FakeOne2Any
from helpers.loop_config import loop_test_config

from configs.sd15 import get_config as sd15_config
from configs.sd15_official import get_config as sd15_official_config
from o2a_jax.checkpoint import Checkpointer, restore_variables
from o2a_jax.config import ConfigError
from o2a_jax.run_config import TrainConfig
from o2a_jax.train import loop as loop_module
from o2a_jax.train.loop import train
from o2a_jax.train.stop_signals import StopSignals

PAIRS = 16  # 2 steps per epoch at the tiny batch of 8
EPOCHS = 4


def _config(cache, *overrides):
    epochs = [f"train.epochs={EPOCHS}", "train.max_to_keep=1", "train.checkpoint_every=100"]
    return loop_test_config(cache, *epochs, *overrides)


def _train(cfg, workdir, **kwargs):
    return train(cfg, workdir, source=ArraySource(cfg, n=PAIRS), model=FakeOne2Any(), **kwargs)


def _steps(workdir) -> list[int]:
    checkpointer = Checkpointer(workdir / "checkpoints", max_to_keep=1, async_save=False)
    try:
        return sorted(checkpointer.all_steps())
    finally:
        checkpointer.close()


class _StopAfterStep3(StopSignals):
    """A preemption after step 3 (mid epoch 2): the loop saves step 3 and stops."""

    def check(self, done: int, *, sync_step: bool) -> str | None:
        return "test stop" if done == 3 else None


def test_kept_epochs_outlive_max_to_keep_and_a_resume(tmp_path, monkeypatch):
    kept = _config(tmp_path / "cache", "train.keep_epochs=[1, 3]")
    _train(_config(tmp_path / "cache"), tmp_path / "plain")
    assert _steps(tmp_path / "plain") == [8]  # max_to_keep=1 deleted the others
    _train(kept, tmp_path / "whole")
    assert _steps(tmp_path / "whole") == [2, 6, 8]  # epochs 1 and 3 end at steps 2 and 6

    with monkeypatch.context() as patch:
        patch.setattr(loop_module, "StopSignals", _StopAfterStep3)
        stopped = _train(kept, tmp_path / "resumed")
    assert stopped["stopped_early"] == "test stop"
    assert _steps(tmp_path / "resumed") == [2, 3]
    resumed = _train(kept, tmp_path / "resumed", resume=True)
    assert resumed["start_step"] == 3 and resumed["final_step"] == 8
    assert _steps(tmp_path / "resumed") == [2, 6, 8]  # step 3 went, the kept epochs stay
    for step in (2, 6, 8):
        whole = restore_variables(tmp_path / "whole", step)
        again = restore_variables(tmp_path / "resumed", step)
        assert whole.step == again.step == step
        for a, b in zip(
            jax.tree.leaves(whole.variables), jax.tree.leaves(again.variables), strict=True
        ):
            np.testing.assert_array_equal(a, b)


def test_keep_epochs_needs_the_epoch_length_and_entries_within_it():
    needs_epochs = r"TrainConfig.keep_epochs: \(1,\), expected .*\(train.epochs > 0\)"
    with pytest.raises(ConfigError, match=needs_epochs):
        TrainConfig(keep_epochs=(1,))
    for bad in ((0,), (3,), (1, 3)):
        with pytest.raises(ConfigError, match="TrainConfig.keep_epochs: "):
            TrainConfig(epochs=2, keep_epochs=bad)
    assert TrainConfig(epochs=2, keep_epochs=(1, 2)).keep_epochs == (1, 2)


def test_epoch_end_steps_follow_the_resolved_length():
    tc = TrainConfig(epochs=3, keep_epochs=(2, 3), global_batch_size=8).for_dataset(20)
    assert tc.steps_per_epoch == 2 and tc.steps == 6
    assert tc.epoch_end_steps(tc.keep_epochs) == (4, 6)
    assert tc.epoch_end_steps() == (2, 4, 6)


def test_the_sd15_presets_keep_the_epochs_the_official_test_evaluates():
    for cfg in (sd15_config(), sd15_official_config()):
        assert cfg.train.epochs == 20 and cfg.train.keep_epochs == (18, 20)
