"""The loop checks a run's query latents against its own VAE before the first step
(`o2a_jax.inference.query_latents.check_query_latents`, called by `train` once the state is
known): a refusal stops the run before any step is compiled or any checkpoint written."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from helpers.array_source import ArraySource
from helpers.fake_model import FakeOne2Any

from configs.tiny import get_config
from o2a_jax.config import apply_overrides
from o2a_jax.data.shards.latents import LatentSidecarError
from o2a_jax.train import loop as loop_module
from o2a_jax.train.loop import train


def test_the_loop_checks_query_latents_with_the_runs_state_before_any_step(tmp_path, monkeypatch):
    cfg = apply_overrides(
        get_config(), ["data.prefetch=0", "train.steps=3", "train.async_checkpoint=false"]
    )
    calls = []

    def refuse(data_cfg, model_cfg, source, params):
        calls.append((data_cfg, model_cfg, source, jax.tree.map(np.asarray, params)))
        raise LatentSidecarError("shards/x.latents: written with other VAE weights")

    compiled = []
    monkeypatch.setattr(loop_module, "check_query_latents", refuse)
    monkeypatch.setattr(loop_module, "compile_step", lambda *a, **k: compiled.append(a))
    source = ArraySource(cfg)
    with pytest.raises(LatentSidecarError, match="other VAE weights"):
        train(cfg, tmp_path / "run", source=source, model=FakeOne2Any())
    assert compiled == [] and not any((tmp_path / "run" / "checkpoints").glob("*"))
    ((data_cfg, model_cfg, seen_source, params),) = calls
    assert data_cfg == cfg.data and model_cfg == cfg.model and seen_source is source
    init = FakeOne2Any().init(jax.random.key(0), *_dummy(cfg), train=False)["params"]
    assert jax.tree.structure(params) == jax.tree.structure(jax.tree.map(np.asarray, init))


def _dummy(cfg):
    from o2a_jax.models.inputs import dummy_inputs

    return dummy_inputs(1, cfg.data.crop_size)
