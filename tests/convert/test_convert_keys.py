"""Key rules against the full-size official state dict (one2any_torch_state_dict.tsv)."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.reference_paths import STATE_DICT_TSV

from o2a_jax.convert import keys
from o2a_jax.convert.torch_layout import LEAF_RULES
from o2a_jax.models.config import sd15
from o2a_jax.models.structure import model_structure

TSV = STATE_DICT_TSV


@pytest.fixture(scope="module")
def tsv_rows():
    rows = []
    for line in open(TSV).read().splitlines()[1:]:
        key, shape, dtype, *_ = line.split("\t")
        dims = () if shape == "scalar" else tuple(int(s) for s in shape.split("x"))
        rows.append((key, dims, dtype))
    return rows


@pytest.fixture(scope="module")
def structure():
    return model_structure(sd15())


def test_every_official_key_maps_to_a_unique_leaf_with_the_transposed_shape(tsv_rows, structure):
    leaves, types = structure
    targets = {}
    for key, shape, dtype in tsv_rows:
        if key in keys.CONSTANT_BUFFERS or keys.ignore_reason(key) is not None:
            continue
        module, leaf = keys.split_key(key)
        fmodule = keys.torch_module_to_flax(module)
        collection, fleaf, (to_flax, _) = LEAF_RULES[types[fmodule]][leaf]
        target = f"{collection}/{fmodule}/{fleaf}"
        assert target not in targets, (key, targets.get(target))
        targets[target] = key
        assert to_flax(np.zeros(shape, np.float32)).shape == tuple(leaves[target].shape), key
        assert dtype == "float32"
    assert set(targets) == set(leaves)  # every sd15 leaf is covered


def test_ignored_and_constant_keys_are_exactly_the_non_parameters(tsv_rows):
    skipped = {k for k, _, _ in tsv_rows if keys.ignore_reason(k) is not None}
    assert {k for k in skipped if "num_batches_tracked" not in k} == {
        "encoder.encoder_vq.post_quant_conv.weight",
        "encoder.encoder_vq.post_quant_conv.bias",
    }
    assert sum("num_batches_tracked" in k for k in skipped) == 9
    assert set(keys.CONSTANT_BUFFERS) <= {k for k, _, _ in tsv_rows}


def test_module_path_rules_invert(tsv_rows):
    for key, _, _ in tsv_rows:
        if keys.ignore_reason(key) is not None:
            continue
        module, _ = keys.split_key(key)
        assert keys.flax_module_to_torch(keys.torch_module_to_flax(module)) == module


@pytest.mark.parametrize(
    ("torch", "flax"),
    [
        (
            "encoder.unet.unet.diffusion_model.input_blocks.1.1.transformer_blocks.0.attn2.to_k",
            "unet/input_blocks_1_1/transformer_blocks_0/attn2/to_k",
        ),
        ("encoder.encoder_vq.encoder.mid.block_1.norm1", "vae/encoder/mid/block_1/norm1"),
        ("encoder.encoder_vq.encoder.down.2.block.1.conv2", "vae/encoder/down_2/block_1/conv2"),
        ("encoder.layer1.3", "fusion/layer1_3"),
        ("last_layer_nocs.0", "roc_head/layers_0"),
        ("text_adapter.cond_encoder.3.bn1", "ref_encoder/cond_encoder_3/bn1"),
    ],
)
def test_hand_written_examples(torch, flax):
    assert keys.torch_module_to_flax(torch) == flax
    assert keys.flax_module_to_torch(flax) == torch


def test_official_order_is_reproduced(tsv_rows):
    names = [k for k, _, _ in tsv_rows]
    assert sorted(reversed(names), key=keys.official_order_key) == names


def test_unknown_module_is_an_error():
    with pytest.raises(KeyError, match="no prefix rule"):
        keys.torch_module_to_flax("cond_stage_model.transformer")
