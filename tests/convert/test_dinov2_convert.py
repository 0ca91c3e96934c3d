"""DINOv2 hub weights -> the `dino` subtree: the round trip, the official checkpoint layout
(`dino.` keys, in the hub's order), and refusals that name the offending entry."""

import numpy as np
import pytest
from helpers.dinov2_weights import hub_state_dict, tiny_dinov2

from o2a_jax.convert import keys, pipeline
from o2a_jax.convert.dinov2 import (
    PREFIX,
    dinov2_partial_variables,
    is_hub_state_dict,
    load_dinov2_pretrained,
)
from o2a_jax.convert.formats import save_state_dict
from o2a_jax.convert.sd_layouts import LayoutError
from o2a_jax.convert.torch_layout import ConversionError, flax_to_torch_state_dict
from o2a_jax.models.structure import host_init

CFG = tiny_dinov2()


@pytest.fixture(scope="module")
def fresh():
    return host_init(CFG, 0)


@pytest.fixture(scope="module")
def hub():
    return hub_state_dict(CFG, seed=3)


@pytest.fixture(scope="module")
def hub_file(hub, tmp_path_factory):
    path = tmp_path_factory.mktemp("hub") / "dinov2_vitl14_pretrain.safetensors"
    save_state_dict(path, hub)
    return path


@pytest.mark.parametrize("suffix", [".safetensors", ".npz"])
def test_hub_file_round_trips_bit_exactly_and_only_fills_dino(tmp_path, fresh, hub, suffix):
    path = tmp_path / f"dinov2_vitl14_pretrain{suffix}"
    save_state_dict(path, hub)
    variables = load_dinov2_pretrained(fresh, CFG, path)
    for name, tree in fresh["params"].items():
        if name != "dino":
            assert variables["params"][name] is tree
    assert variables["batch_stats"] is not fresh["batch_stats"]  # a new dict, same subtrees
    assert variables["batch_stats"] == fresh["batch_stats"]
    back = flax_to_torch_state_dict(variables, CFG)
    dino = {k[len(PREFIX) :]: v for k, v in back.items() if k.startswith(PREFIX)}
    assert list(dino) == [k for k in hub if k != "mask_token"]  # the hub's order
    for key, value in dino.items():
        np.testing.assert_array_equal(value, hub[key], err_msg=key)
    block = variables["params"]["dino"]["blocks_0"]
    np.testing.assert_array_equal(block["attn"]["qkv"]["kernel"], hub["blocks.0.attn.qkv.weight"].T)
    np.testing.assert_array_equal(block["ls1"]["scale"], hub["blocks.0.ls1.gamma"])
    kernel = variables["params"]["dino"]["patch_embed"]["proj"]["kernel"]
    np.testing.assert_array_equal(kernel, hub["patch_embed.proj.weight"].transpose(2, 3, 1, 0))


def test_an_official_dino_checkpoint_converts_whole_and_keeps_mask_token(fresh, hub, hub_file):
    """A One2Any checkpoint trained with --dino: every key, DINOv2 under `dino.`."""
    variables = load_dinov2_pretrained(fresh, CFG, hub_file)
    official = flax_to_torch_state_dict(variables, CFG)
    official["dino.mask_token"] = hub["mask_token"]
    order = sorted(official, key=keys.official_order_key)
    assert order.index("decoder.conv_layers.0.weight") < order.index("dino.cls_token")
    assert order.index("dino.norm.bias") < order.index("last_layer_nocs.0.weight")
    assert order.index("dino.pos_embed") + 1 == order.index("dino.mask_token")
    converted, extras = pipeline.official_to_variables(official, CFG)
    assert {k for k in extras if k.startswith(PREFIX)} == {"dino.mask_token"}
    again = pipeline.variables_to_official(converted, CFG, extras)
    assert set(again) == set(official)
    for key, value in official.items():
        np.testing.assert_array_equal(again[key], value, err_msg=key)
    without = {k: v for k, v in official.items() if not k.startswith(PREFIX)}
    with pytest.raises(ConversionError, match="missing Flax leaves .*params/dino/cls_token"):
        pipeline.official_to_variables(without, CFG)
    with pytest.raises(ConversionError, match="dino.cls_token .*no Flax module at dino"):
        pipeline.official_to_variables(official, CFG.replace(query_features="vae"))


def test_a_missing_entry_is_named(fresh, hub):
    broken = {k: v for k, v in hub.items() if k != "blocks.1.mlp.fc2.bias"}
    with pytest.raises(LayoutError, match=r"1 missing keys: dino\.blocks\.1\.mlp\.fc2\.bias"):
        dinov2_partial_variables(broken, CFG, fresh)


def test_a_mis_shaped_entry_is_named_with_both_shapes(fresh, hub):
    """A table for another grid (the ViT-L/14 hub table is (1, 1370, 1024)), and a wider qkv."""
    broken = dict(hub, pos_embed=np.zeros((1, 1 + 5 * 5, 32), np.float32))
    broken["blocks.0.attn.qkv.weight"] = np.zeros((3 * 48, 32), np.float32)
    with pytest.raises(LayoutError) as err:
        dinov2_partial_variables(broken, CFG, fresh)
    assert err.value.mis_shaped == (
        "dino.pos_embed (1, 26, 32) (expected (1, 17, 32))",
        "dino.blocks.0.attn.qkv.weight (144, 32) (expected (96, 32))",
    )


def test_an_unknown_entry_is_named(fresh, hub):
    """Register tokens (the `_reg` hub models) or a third block do not fit this model."""
    broken = dict(hub, register_tokens=np.zeros((1, 4, 32), np.float32))
    broken["blocks.2.ls1.gamma"] = np.ones(32, np.float32)
    with pytest.raises(LayoutError) as err:
        dinov2_partial_variables(broken, CFG, fresh)
    assert err.value.unknown == ("dino.register_tokens", "dino.blocks.2.ls1.gamma")
    assert not err.value.missing and not err.value.mis_shaped


def test_hub_files_are_recognised_by_their_names(hub):
    assert is_hub_state_dict(hub)
    assert not is_hub_state_dict({PREFIX + k: v for k, v in hub.items()})
