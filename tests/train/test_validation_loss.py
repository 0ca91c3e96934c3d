"""The validation loss (`data.validation`, train/validation.py) on the tiny config.

It must be the training loss of the saved state on the validation pairs, in evaluation mode
(BatchNorm running statistics), computed independently here on host batches on one device;
it must leave training unchanged; an unreadable or too small validation source is refused
before the first step; and its one host read per validation comes at the validation steps.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.array_source import ArraySource
from helpers.fake_model import FakeOne2Any
from helpers.loop_config import loop_test_config
from helpers.loop_spies import DispatchSpy, spy_reads

from configs.sd15_official import get_config as sd15_official_config
from o2a_jax.checkpoint import restore_variables
from o2a_jax.config import ConfigError
from o2a_jax.data.record import stack_records
from o2a_jax.data.source_factory import open_source
from o2a_jax.models.inputs import model_inputs, query_options
from o2a_jax.train import loop as loop_module
from o2a_jax.train.loop import train
from o2a_jax.train.losses import roc_loss

BATCH = 8
HELDOUT = '[{"source": "synthetic", "split": "heldout", "max_pairs": 20}]'  # 2 batches + 4


def _train(cfg, workdir):
    return train(cfg, workdir, source=ArraySource(cfg), model=FakeOne2Any())


def _rows(workdir, key):
    lines = (workdir / "metrics.jsonl").read_text().splitlines()
    return {row["step"]: row[key] for row in map(json.loads, lines) if key in row}


def _independent_loss(cfg, variables, normalization: str) -> float:
    """The mean over the whole validation batches (in source order) of each batch's loss,
    from the model's evaluation-mode output on one device: "global" every masked pixel of the
    batch, "official" the mean of the 8 devices' (one pair each) own means."""
    source = open_source(cfg.data.validation_data())
    losses = []
    for start in range(0, len(source) // BATCH * BATCH, BATCH):
        batch = stack_records([source[i] for i in range(start, start + BATCH)])
        batch = jax.tree.map(jnp.asarray, batch)
        pred = FakeOne2Any().apply(
            variables, *model_inputs(batch), **query_options(batch), train=False
        )["pred_nocs"]
        if normalization == "global":
            losses.append(float(roc_loss(pred, batch)))
        else:
            rows = [jax.tree.map(lambda x, i=i: x[i : i + 1], batch) for i in range(BATCH)]
            losses.append(
                float(np.mean([roc_loss(pred[i : i + 1], rows[i]) for i in range(BATCH)]))
            )
    return float(np.mean(losses))


@pytest.mark.parametrize(
    ("normalization", "mesh"),
    [
        ("global", '{"data": -1, "fsdp": 1}'),
        ("official", '{"data": -1, "fsdp": 1}'),
        ("global", '{"data": 4, "fsdp": 2}'),
    ],  # fmt: skip
)
def test_validation_loss_is_the_saved_states_loss_on_the_pairs(tmp_path, normalization, mesh):
    cfg = loop_test_config(
        tmp_path / "cache",
        "train.epochs=2",
        "train.keep_epochs=[1, 2]",
        f"train.loss_normalization={normalization}",
        f"parallel.mesh={mesh}",
        f"data.validation={HELDOUT}",
    )
    summary = _train(cfg, tmp_path / "run")
    logged = _rows(tmp_path / "run", "val_loss")
    assert sorted(logged) == [2, 4]  # the two epoch ends (16 pairs, batch 8)
    for step, value in logged.items():
        saved = restore_variables(tmp_path / "run", step)
        expected = _independent_loss(cfg, saved.variables, normalization)
        assert value == pytest.approx(expected, rel=2e-6, abs=1e-9), step
    assert summary["val_loss"] == logged[4]


def test_validation_changes_no_state(tmp_path):
    plain = loop_test_config(tmp_path / "cache", "train.steps=4")
    validated = loop_test_config(tmp_path / "cache", "train.steps=4", "train.validation_every=1",
                        f"data.validation={HELDOUT}")  # fmt: skip
    a = _train(plain, tmp_path / "plain")["state"]
    b = _train(validated, tmp_path / "validated")["state"]
    assert sorted(_rows(tmp_path / "validated", "val_loss")) == [1, 2, 3, 4]
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _no_step(monkeypatch):
    def compile_step(*args):
        raise AssertionError("the train step was compiled")

    monkeypatch.setattr(loop_module, "compile_step", compile_step)


def test_an_unreadable_validation_source_is_refused_before_the_first_step(tmp_path, monkeypatch):
    _no_step(monkeypatch)
    missing = tmp_path / "no_such_dataset"
    validation = f'data.validation=[{{"source": "bop", "root": "{missing}"}}]'
    cfg = loop_test_config(tmp_path / "cache", validation)
    with pytest.raises(Exception, match="no_such_dataset") as info:
        _train(cfg, tmp_path / "run")
    assert "config key 'data.validation'" in "".join(getattr(info.value, "__notes__", []))
    small = loop_test_config(
        tmp_path / "cache",
        """data.validation=[{"source": "synthetic", "split": "heldout", "max_pairs": 7}]""",
    )
    with pytest.raises(ConfigError, match="'data.validation': 7 pairs, fewer than one"):
        _train(small, tmp_path / "small")
    with pytest.raises(ConfigError, match="'train.validation_every'"):
        _train(loop_test_config(tmp_path / "cache", "train.validation_every=2"), tmp_path / "every")


def test_validation_reads_the_host_once_per_validation_step(tmp_path, monkeypatch):
    # as tests/train/test_train_loop_host_sync.py (10 steps, log every 4, checkpoint every 6), with
    # a validation every 5 steps: its one fetch after steps 5 and 10, nothing else added
    cfg = loop_test_config(
        tmp_path / "cache",
        "train.steps=10",
        "train.log_every=4",
        "train.checkpoint_every=6",
        "train.validation_every=5",
        f"data.validation={HELDOUT}",
    )
    spy = DispatchSpy(monkeypatch)
    reads = spy_reads(monkeypatch, spy)
    summary = _train(cfg, tmp_path / "run")
    spy.finish()
    assert summary["final_step"] == 10 and spy.count == 10
    assert [step for step, label in reads if label == "fetch"] == [0, 4, 5, 6, 8, 10, 10, 10]
    assert [step for step, label in reads if label == "host"] == [4, 8, 10]
    assert [step for step, label in reads if label == "save"] == [6, 10]
    assert [(step, label) for step, label in reads if label == "other"] == []
    assert sorted(_rows(tmp_path / "run", "val_loss")) == [5, 10]


def test_sd15_official_validates_on_the_oo3d_test_split():
    data = sd15_official_config().data
    (member,) = data.validation
    train_member = data.sources[0]
    assert (member.source, member.root, member.split) == ("bop", "ov9d", "test")
    for key in ("pairing", "single_object_only", "min_bbox_visib", "reference_pool",
                "models_info"):  # fmt: skip
        assert getattr(member, key) == getattr(train_member, key), key
    validation = data.validation_data()
    assert not validation.shuffle and not validation.augment.enabled
    assert validation.sources == data.validation
