"""A tiny `vae+dinov2` train step through the real `setup`: finite loss, the trainable groups
move, the DINOv2 group (always frozen, as the official requires_grad False) gets no update and
no optimizer state."""

import dataclasses

import jax
import numpy as np
from helpers.dinov2_weights import tiny_dinov2
from helpers.fake_model import random_batch

from configs.tiny import get_config
from o2a_jax.train import sharding
from o2a_jax.train.setup import setup
from o2a_jax.train.state import host_initial_state

BATCH = 2


def test_train_step_keeps_dinov2_fixed_and_trains_the_rest():
    base = get_config()
    model = tiny_dinov2(unet_attention_resolutions=(4,))
    train = dataclasses.replace(base.train, global_batch_size=BATCH, warmup_steps=0)
    cfg = dataclasses.replace(base, model=model, train=train)
    assert "dino" in cfg.train.frozen_groups
    assert "dino" in dataclasses.replace(train, freeze_vae=False).frozen_groups
    mesh = sharding.make_mesh(jax.devices()[:1])
    built = setup(cfg, mesh)
    state = host_initial_state(built.model.config, 3, built.optimizer, mesh, False)
    opt_paths = [
        jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(state.opt_state)
    ]
    assert opt_paths and not any("'dino'" in p for p in opt_paths)
    assert not any("'vae'" in p for p in opt_paths)
    batch = random_batch(0, batch=BATCH, size=cfg.data.crop_size, max_symmetries=4)
    before = jax.device_get(state.params)
    new_state, metrics = built.step(state, sharding.host_to_global(batch, mesh), jax.random.key(0))
    after, metrics = jax.device_get((new_state.params, metrics))
    assert np.isfinite(metrics["loss"]) and metrics["loss"] > 0 and metrics["skipped"] == 0
    for (path, got), want in zip(
        jax.tree_util.tree_leaves_with_path(after["dino"]),
        jax.tree.leaves(before["dino"]),
        strict=True,
    ):
        np.testing.assert_array_equal(got, want, err_msg=jax.tree_util.keystr(path))
    for group in ("decoder", "fusion", "ref_encoder", "roc_head", "unet"):
        moved = [
            not np.array_equal(a, b)
            for a, b in zip(
                jax.tree.leaves(after[group]), jax.tree.leaves(before[group]), strict=True
            )
        ]
        assert any(moved), group
    # the decoder's first deconv reads the DINOv2 channels: their slice of its kernel moves
    kernel = "deconv_layers_0"
    dino_in = slice(model.fusion_out_dim, None)
    got = after["decoder"][kernel]["kernel"][..., dino_in]
    assert not np.array_equal(got, before["decoder"][kernel]["kernel"][..., dino_in])
