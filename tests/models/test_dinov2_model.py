"""The DINOv2 query features (`model.query_features="vae+dinov2"`) against numpy float64
references of the official path, on generated hub-layout weights loaded by the converter: the
patch embedding, one attention block, the position-table interpolation (also against torch's
own bicubic), the sampling grid (also against torch's grid_sample), the whole features, and
where they enter the network."""

import jax.numpy as jnp
import numpy as np
import pytest
import torch
from helpers.dinov2_weights import (
    attention_block,
    bicubic,
    grid_sample,
    hub_state_dict,
    patch_embed,
    query_features,
    tiny_dinov2,
)

from o2a_jax.convert.dinov2 import load_dinov2_pretrained
from o2a_jax.convert.formats import save_state_dict
from o2a_jax.models.config import tiny
from o2a_jax.models.dinov2 import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    PatchEmbed,
    ViTBlock,
    dinov2_input,
    position_table,
    sample_features,
)
from o2a_jax.models.one2any import One2Any
from o2a_jax.models.structure import host_init, model_structure

CFG = tiny_dinov2()


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    """(hub state dict, One2Any variables with that DINOv2 loaded through a .safetensors)."""
    sd = hub_state_dict(CFG, seed=1)
    path = tmp_path_factory.mktemp("dinov2") / "hub.safetensors"
    save_state_dict(path, sd)
    return sd, load_dinov2_pretrained(host_init(CFG, 0), CFG, path)


def _close(got, want, rel):
    scale = float(np.max(np.abs(want)))
    assert scale > 0.1
    np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=0, atol=rel * scale)


def test_patch_embedding_matches_the_stride_14_conv(loaded):
    sd, variables = loaded
    image = np.random.default_rng(2).normal(size=(2, 28, 42, 3)).astype(np.float32)
    module = PatchEmbed(CFG.dinov2_embed_dim, CFG.dinov2_patch_size)
    got = module.apply({"params": variables["params"]["dino"]["patch_embed"]}, image)
    assert got.shape == (2, 2, 3, CFG.dinov2_embed_dim)
    _close(got, patch_embed(image, sd, CFG.dinov2_patch_size), 1e-6)


def test_one_attention_block_matches_the_hub_block(loaded):
    sd, variables = loaded
    tokens = np.random.default_rng(3).normal(size=(2, 26, CFG.dinov2_embed_dim)).astype(np.float32)
    module = ViTBlock(CFG.dinov2_num_heads, CFG.dinov2_mlp_ratio)
    got = module.apply({"params": variables["params"]["dino"]["blocks_1"]}, tokens)
    _close(got, attention_block(tokens, sd, "blocks.1", CFG.dinov2_num_heads), 2e-6)


@pytest.mark.parametrize("rows, cols", [(5, 5), (3, 7), (35, 35)])
def test_position_table_interpolation_is_torch_bicubic_with_the_hub_offset(rows, cols):
    g, c = (37, 4) if rows == 35 else (4, 3)
    pos = np.random.default_rng(4).normal(size=(1, 1 + g * g, c))
    got = np.asarray(position_table(jnp.asarray(pos, jnp.float32), rows, cols), np.float64)
    assert got.shape == (1, 1 + rows * cols, c)
    np.testing.assert_array_equal(got[0, 0], pos[0, 0].astype(np.float32))
    grid = pos[0, 1:].reshape(g, g, c)
    scales = ((rows + 0.1) / g, (cols + 0.1) / g)
    want = bicubic(grid, rows, cols, *scales)
    _close(got[0, 1:].reshape(rows, cols, c), want, 1e-6)
    chw = torch.tensor(grid.transpose(2, 0, 1)[None])  # float64, as the hub's call
    ref = torch.nn.functional.interpolate(chw, scale_factor=scales, mode="bicubic")
    _close(got[0, 1:].reshape(rows, cols, c), ref[0].numpy().transpose(1, 2, 0), 1e-6)


def test_a_grid_of_the_tables_size_uses_the_table_as_it_is():
    pos = jnp.asarray(np.random.default_rng(5).normal(size=(1, 17, 3)), jnp.float32)
    np.testing.assert_array_equal(position_table(pos, 4, 4), pos)
    assert not np.allclose(position_table(pos, 4, 5)[0, 1:5], pos[0, 1:5])


@pytest.mark.parametrize("height, width", [(64, 64), (480, 480), (128, 192)])
def test_sampling_is_the_official_grid_sample(height, width):
    p = 14
    gh, gw = -(-height // p), -(-width // p)
    tokens = np.random.default_rng(6).normal(size=(2, gh, gw, 3))
    got = sample_features(jnp.asarray(tokens, jnp.float32), height, width, p)
    assert got.shape == (2, height // 32, width // 32, 3)
    points = [np.arange(n // 32) * 32 / (g * p) * 2 - 1 for n, g in ((height, gh), (width, gw))]
    _close(got, grid_sample(tokens, *points), 1e-6)
    # the official construction in torch (float32 coordinates): within their rounding
    ph, pw = torch.tensor(gh * p), torch.tensor(gw * p)
    ys = (torch.arange(height // 32) * 32) / ph * 2 - 1
    xs = (torch.arange(width // 32) * 32) / pw * 2 - 1
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    grid = torch.stack([grid_x, grid_y], dim=-1)[None].repeat(2, 1, 1, 1).double()
    nchw = torch.tensor(tokens.transpose(0, 3, 1, 2))
    ref = torch.nn.functional.grid_sample(nchw, grid, align_corners=True)
    _close(got, ref.numpy().transpose(0, 2, 3, 1), 1e-5)


def test_input_is_zero_padded_then_imagenet_normalised():
    rgb = np.random.default_rng(7).uniform(size=(1, 64, 128, 3))
    x = np.asarray(dinov2_input(jnp.asarray(rgb, jnp.float32), 14), np.float64)
    assert x.shape == (1, 70, 140, 3)
    mean, std = np.array(IMAGENET_MEAN), np.array(IMAGENET_STD)
    np.testing.assert_allclose(x[:, :64, :128], (rgb - mean) / std, rtol=0, atol=1e-5)
    np.testing.assert_allclose(x[:, 64:], np.broadcast_to(-mean / std, (1, 6, 140, 3)), atol=1e-6)
    np.testing.assert_allclose(
        x[:, :, 128:], np.broadcast_to(-mean / std, (1, 70, 12, 3)), atol=1e-6
    )


@pytest.mark.parametrize("width", [64, 128])
def test_query_features_match_the_official_path(loaded, width):
    sd, variables = loaded
    rgb = np.random.default_rng(8).uniform(size=(2, 64, width, 3))
    model = One2Any(CFG)
    got = model.apply(variables, jnp.asarray(rgb, jnp.float32), method=One2Any.encode_dinov2)
    assert got.shape == (2, 2, width // 32, CFG.dinov2_embed_dim)
    _close(got, query_features(rgb, sd, CFG), 2e-5)


def test_features_enter_after_the_fused_map_and_the_default_is_unchanged(loaded):
    _, variables = loaded
    rng = np.random.default_rng(9)
    rgb = jnp.asarray(rng.uniform(size=(2, 64, 64, 3)), jnp.float32)
    cond = jnp.asarray(rng.uniform(size=(2, 64, 64, 7)), jnp.float32)
    model = One2Any(CFG)
    out = model.apply(variables, rgb, cond, train=False, return_intermediates=True)
    np.testing.assert_array_equal(
        out["dino_features"], model.apply(variables, rgb, method=One2Any.encode_dinov2)
    )

    def decode(m, fused, dino):
        return m.roc_head(m.decoder(jnp.concatenate([fused, dino], -1), train=False))

    want = model.apply(variables, out["fused_features"], out["dino_features"], method=decode)
    np.testing.assert_array_equal(out["pred_nocs_preclip"], want)
    with pytest.raises(ValueError, match="needs the query RGB"):
        model.apply(variables, out["vae_latents"], cond, train=False, query_is_latent=True)
    leaves, _ = model_structure(tiny())
    assert tiny().query_features == "vae" and not any("/dino/" in k for k in leaves)
    deconv = "params/decoder/deconv_layers_0/kernel"
    assert leaves[deconv].shape[-1] == tiny().fusion_out_dim
    assert model_structure(CFG)[0][deconv].shape[-1] == CFG.fusion_out_dim + 32
