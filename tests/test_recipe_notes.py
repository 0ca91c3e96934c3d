"""The start-of-run notes on where a run's step differs from its recipe's per-device batch
(the official recipe: 12 pairs per GPU, BatchNorm and loss means per GPU)."""

import dataclasses

import pytest

from o2a_jax.config import ConfigError
from o2a_jax.experiment import load_experiment
from o2a_jax.run_config import TrainConfig


def _sd15_train() -> TrainConfig:
    return load_experiment("configs/sd15")[1].train


def test_the_official_split_gives_no_note():
    tc = _sd15_train()
    assert tc.recipe_device_batch == 12 and tc.global_batch_size == 96
    assert tc.recipe_notes(8) == []


def test_24_per_chip_names_both_batchnorm_and_loss_groups():
    notes = _sd15_train().recipe_notes(4)  # v4:2x2x1: 96 / 4 = 24 per chip
    assert len(notes) == 2
    assert "= 24 per device and micro-batch" in notes[0]
    assert "BatchNorm statistics over 24 pairs, not 12" in notes[0]
    # 4 device means over 24 pairs against the recipe's 96 / 12 = 8 means over 12.
    assert "averages 4 means over 24 pairs each, not 8 over 12" in notes[1]


def test_micro_batches_are_the_batchnorm_batch():
    tc = dataclasses.replace(_sd15_train(), accumulation_steps=2)
    notes = tc.recipe_notes(4)  # 96 / 4 / 2 = 12 per micro-batch: the recipe's BatchNorm batch
    assert notes == []
    notes = tc.recipe_notes(8)  # 6 per micro-batch
    assert "BatchNorm statistics over 6 pairs, not 12" in notes[0]
    assert "averages 16 means over 6 pairs each, not 8 over 12" in notes[1]


def test_pooled_batchnorm_is_named_even_at_the_recipes_batch():
    tc = dataclasses.replace(_sd15_train(), bn_stats="global")
    assert len(tc.recipe_notes(8)) == 1
    assert "pooled over the data axis" in tc.recipe_notes(8)[0]


def test_global_loss_normalisation_leaves_only_the_batchnorm_note():
    tc = dataclasses.replace(_sd15_train(), loss_normalization="global")
    notes = tc.recipe_notes(4)
    assert len(notes) == 1 and "BatchNorm" in notes[0]


def test_no_recipe_no_notes_and_negative_is_refused():
    assert TrainConfig(global_batch_size=8).recipe_notes(2) == []
    with pytest.raises(ConfigError, match="TrainConfig.recipe_device_batch: -1, expected >= 0"):
        TrainConfig(recipe_device_batch=-1)
