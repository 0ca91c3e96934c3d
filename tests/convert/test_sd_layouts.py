"""Stable-Diffusion key layouts (o2a_jax.convert.sd_layouts): CompVis <-> One2Any prefixes,
diffusers <-> CompVis module names and index arithmetic, and strictness of every conversion.

Independent references: the full-size official state-dict table (one2any_torch_state_dict.tsv),
the parity fixture's arrays, and diffusers names/shapes derived by hand from diffusers'
UNet2DConditionModel / AutoencoderKL structure for SD-1.5 (block_out_channels 320, 640, 1280,
1280; VAE 128, 256, 512, 512).
"""

import numpy as np
import pytest
from helpers.reference_paths import FIXTURE_DIR, STATE_DICT_TSV
from helpers.tree_asserts import assert_flat_identical

from o2a_jax.convert import formats
from o2a_jax.convert import sd_layouts as L
from o2a_jax.models.config import parity_tiny_a, sd15, tiny

CV_UNET = "model.diffusion_model."
CV_VAE = "first_stage_model."


@pytest.fixture(scope="module")
def fixture_sd():
    with np.load(FIXTURE_DIR / "state_dict.npz") as npz:
        return {k: npz[k] for k in npz.files}


@pytest.fixture(scope="module")
def fixture_sd_part(fixture_sd):
    return L.select_sd_keys(fixture_sd)


@pytest.fixture(scope="module")
def full_size_shapes():
    """{One2Any key: shape} of the official full-size model, from the tsv."""
    out = {}
    for line in STATE_DICT_TSV.read_text().splitlines()[1:]:
        key, shape = line.split("\t")[:2]
        out[key] = () if shape == "scalar" else tuple(int(s) for s in shape.split("x"))
    return out


def _views(shapes):
    """Zero-stride arrays of the given shapes: full-size key tables without allocating."""
    return {k: np.broadcast_to(np.float32(0), s) for k, s in shapes.items()}


# --- CompVis <-> One2Any -------------------------------------------------------------------------


def test_full_size_sd_part_has_the_documented_counts(full_size_shapes):
    sd = L.select_sd_keys(full_size_shapes)
    unet = [k for k in sd if k.startswith(L.ONE2ANY_UNET_PREFIX)]
    assert len(sd) == 792 and len(unet) == 682  # one2any_param_counts.md


def test_compvis_file_converts_to_the_fixture_bit_exact(tmp_path, fixture_sd_part):
    compvis = L.one2any_to_compvis(fixture_sd_part)
    assert all(k.startswith((CV_VAE, CV_UNET)) for k in compvis)
    assert (
        compvis[CV_UNET + "input_blocks.0.0.weight"]
        is fixture_sd_part["encoder.unet.unet.diffusion_model.input_blocks.0.0.weight"]
    )
    rng = np.random.default_rng(0)
    ignored = {  # what an SD-1.5 checkpoint has and One2Any drops
        CV_VAE + "decoder.conv_in.weight": rng.normal(size=(512, 4, 3, 3)).astype(np.float32),
        CV_UNET + "out.0.weight": np.ones(32, np.float32),
        CV_UNET + "out.2.weight": np.ones((4, 32, 3, 3), np.float32),
        "cond_stage_model.transformer.text_model.embeddings.token_embedding.weight": np.ones(
            (10, 8), np.float32
        ),
        "model_ema.decay": np.array(0.9999, np.float32),
        "betas": np.linspace(1e-4, 2e-2, 5, dtype=np.float32),
        "alphas_cumprod": np.ones(5, np.float32),
    }
    path = tmp_path / "sd15.safetensors"
    formats.save_state_dict(path, {**ignored, **compvis})
    back = L.compvis_to_one2any(formats.load_state_dict(path))
    assert_flat_identical(back, fixture_sd_part)


def test_compvis_unknown_keys_are_all_listed_unless_ignored(fixture_sd_part):
    compvis = L.one2any_to_compvis(fixture_sd_part)
    compvis["first_stage_model.loss.logvar"] = np.zeros((), np.float32)
    compvis["control_model.zero_convs.0.0.weight"] = np.zeros(1, np.float32)
    with pytest.raises(L.LayoutError) as err:
        L.compvis_to_one2any(compvis)
    assert err.value.unknown == (
        "first_stage_model.loss.logvar",
        "control_model.zero_convs.0.0.weight",
    )
    assert "first_stage_model.loss.logvar" in str(err.value)
    assert "control_model.zero_convs.0.0.weight" in str(err.value)
    out = L.compvis_to_one2any(
        compvis, ignore_prefixes=("first_stage_model.loss.", "control_model.")
    )
    assert sorted(out) == sorted(fixture_sd_part)


def test_one2any_to_compvis_rejects_keys_outside_the_sd_part(fixture_sd):
    with pytest.raises(L.LayoutError, match="text_adapter"):
        L.one2any_to_compvis(fixture_sd)


def test_reference_check_lists_missing_and_mis_shaped_and_allows_post_quant_conv(fixture_sd_part):
    reference = {k: v.shape for k, v in fixture_sd_part.items()}
    sd = {k: v for k, v in fixture_sd_part.items() if "post_quant_conv" not in k}
    L.check_against_reference(sd, reference, what="fixture")  # optional entries may be absent
    del sd["encoder.unet.unet.diffusion_model.time_embed.0.bias"]
    sd["encoder.encoder_vq.quant_conv.bias"] = np.zeros(3, np.float32)
    sd["encoder.unet.unet.diffusion_model.out.0.weight"] = np.zeros(3, np.float32)
    with pytest.raises(L.LayoutError) as err:
        L.check_against_reference(sd, reference, what="fixture")
    assert err.value.missing == ("encoder.unet.unet.diffusion_model.time_embed.0.bias",)
    assert err.value.unknown == ("encoder.unet.unet.diffusion_model.out.0.weight",)
    assert err.value.mis_shaped == ("encoder.encoder_vq.quant_conv.bias (3,) (expected (8,))",)


# --- diffusers <-> CompVis: names and index arithmetic -----------------------------------------

# (diffusers key, ldm key) facts for SD-1.5, written out by hand.
SD15_UNET_PAIRS = [
    ("time_embedding.linear_2.weight", "time_embed.2.weight"),
    ("conv_in.bias", "input_blocks.0.0.bias"),
    ("down_blocks.0.resnets.0.time_emb_proj.weight", "input_blocks.1.0.emb_layers.1.weight"),
    ("down_blocks.0.attentions.1.proj_in.weight", "input_blocks.2.1.proj_in.weight"),
    ("down_blocks.0.downsamplers.0.conv.weight", "input_blocks.3.0.op.weight"),
    ("down_blocks.1.resnets.0.conv_shortcut.weight", "input_blocks.4.0.skip_connection.weight"),
    ("down_blocks.2.downsamplers.0.conv.bias", "input_blocks.9.0.op.bias"),
    ("down_blocks.3.resnets.1.conv2.bias", "input_blocks.11.0.out_layers.3.bias"),
    ("mid_block.resnets.0.norm2.bias", "middle_block.0.out_layers.0.bias"),
    (
        "mid_block.attentions.0.transformer_blocks.0.attn2.to_k.weight",
        "middle_block.1.transformer_blocks.0.attn2.to_k.weight",
    ),
    ("mid_block.resnets.1.norm1.weight", "middle_block.2.in_layers.0.weight"),
    ("up_blocks.0.resnets.2.conv_shortcut.weight", "output_blocks.2.0.skip_connection.weight"),
    ("up_blocks.0.upsamplers.0.conv.weight", "output_blocks.2.1.conv.weight"),
    ("up_blocks.1.attentions.2.proj_out.bias", "output_blocks.5.1.proj_out.bias"),
    ("up_blocks.1.upsamplers.0.conv.weight", "output_blocks.5.2.conv.weight"),
    ("up_blocks.2.upsamplers.0.conv.bias", "output_blocks.8.2.conv.bias"),
    (
        "up_blocks.3.attentions.2.transformer_blocks.0.ff.net.0.proj.weight",
        "output_blocks.11.1.transformer_blocks.0.ff.net.0.proj.weight",
    ),
]
SD15_VAE_PAIRS = [
    ("encoder.conv_in.weight", "encoder.conv_in.weight", "identity"),
    (
        "encoder.down_blocks.1.resnets.0.conv_shortcut.weight",
        "encoder.down.1.block.0.nin_shortcut.weight",
        "identity",
    ),
    (
        "encoder.down_blocks.2.downsamplers.0.conv.bias",
        "encoder.down.2.downsample.conv.bias",
        "identity",
    ),
    ("encoder.mid_block.resnets.1.conv2.weight", "encoder.mid.block_2.conv2.weight", "identity"),
    ("encoder.mid_block.attentions.0.group_norm.bias", "encoder.mid.attn_1.norm.bias", "identity"),
    (
        "encoder.mid_block.attentions.0.to_k.weight",
        "encoder.mid.attn_1.k.weight",
        "linear_to_conv1x1",
    ),
    ("encoder.mid_block.attentions.0.to_k.bias", "encoder.mid.attn_1.k.bias", "identity"),
    (
        "encoder.mid_block.attentions.0.to_out.0.weight",
        "encoder.mid.attn_1.proj_out.weight",
        "linear_to_conv1x1",
    ),
    ("encoder.conv_norm_out.weight", "encoder.norm_out.weight", "identity"),
    ("quant_conv.weight", "quant_conv.weight", "identity"),
]


def test_sd15_table_covers_exactly_the_official_keys(full_size_shapes):
    table = L.diffusers_key_table(sd15())
    one2any = L.compvis_to_one2any({p.compvis: np.zeros(0) for p in table})
    assert sorted(one2any) == sorted(L.select_sd_keys(full_size_shapes))
    unet = [p for p in table if p.component == "unet"]
    vae = [p for p in table if p.component == "vae"]
    # diffusers' SD-1.5 UNet file has 686 tensors = these 682 + conv_norm_out/conv_out (ignored).
    assert len(unet) == 682 and len(vae) == 110
    assert len({p.diffusers for p in unet}) == 682 and len({p.diffusers for p in vae}) == 110
    pairs = {(p.component, p.diffusers): p for p in table}
    for d, c in SD15_UNET_PAIRS:
        assert pairs["unet", d].compvis == CV_UNET + c, d
        assert pairs["unet", d].transform == "identity"
    for d, c, transform in SD15_VAE_PAIRS:
        assert pairs["vae", d].compvis == CV_VAE + c, d
        assert pairs["vae", d].transform == transform, d
    names = {p.diffusers for p in unet}
    assert not any(
        n.startswith(("down_blocks.3.attentions", "down_blocks.3.downsamplers")) for n in names
    )
    assert not any(
        n.startswith(("up_blocks.0.attentions", "up_blocks.3.upsamplers")) for n in names
    )


def test_sd15_diffusers_shapes_match_hand_derived_ones(full_size_shapes):
    compvis = L.one2any_to_compvis(_views(L.select_sd_keys(full_size_shapes)))
    vae, unet = L.compvis_to_diffusers(compvis, sd15())
    expected_unet = {
        "conv_in.weight": (320, 4, 3, 3),
        "time_embedding.linear_1.weight": (1280, 320),
        "down_blocks.1.resnets.0.conv_shortcut.weight": (640, 320, 1, 1),
        "down_blocks.2.attentions.0.transformer_blocks.0.attn2.to_k.weight": (1280, 768),
        "down_blocks.2.attentions.1.proj_in.weight": (1280, 1280, 1, 1),  # SD-1.5: conv proj
        "up_blocks.1.resnets.0.conv1.weight": (1280, 2560, 3, 3),  # 1280 + skip 1280
        "up_blocks.1.resnets.2.conv_shortcut.weight": (1280, 1920, 1, 1),  # 1280 + skip 640
        "up_blocks.3.resnets.0.conv_shortcut.weight": (320, 960, 1, 1),  # 640 + skip 320
        "up_blocks.3.attentions.0.transformer_blocks.0.ff.net.0.proj.weight": (2560, 320),
    }
    expected_vae = {
        "encoder.conv_in.weight": (128, 3, 3, 3),
        "encoder.down_blocks.2.resnets.0.conv_shortcut.weight": (512, 256, 1, 1),
        "encoder.mid_block.attentions.0.to_q.weight": (512, 512),  # Linear in diffusers
        "encoder.mid_block.attentions.0.to_out.0.weight": (512, 512),
        "encoder.conv_out.weight": (8, 512, 3, 3),
        "quant_conv.weight": (8, 8, 1, 1),
        "post_quant_conv.weight": (4, 4, 1, 1),
    }
    for k, shape in expected_unet.items():
        assert unet[k].shape == shape, k
    for k, shape in expected_vae.items():
        assert vae[k].shape == shape, k
    assert len(unet) == 682 and len(vae) == 110


def test_shortcut_presence_follows_the_widths():
    # tiny: every level has width model_channels, so no ResBlock on the way down changes width
    # (no 1x1 shortcut), while every up-path ResBlock takes width + skip = 2x (shortcut).
    table = L.diffusers_key_table(tiny())
    compvis = {p.compvis for p in table}
    assert not any("nin_shortcut" in k for k in compvis)
    assert not any(
        k.startswith(CV_UNET + "input_blocks.") and "skip_connection" in k for k in compvis
    )
    out_shortcuts = {k.split(".")[3] for k in compvis if "skip_connection" in k}
    assert out_shortcuts == {str(n) for n in range(12)}
    assert not any("middle_block" in k and "skip_connection" in k for k in compvis)
    # tiny has one VAE res block per level: down.{i}.block.1 does not exist.
    assert not any(".block.1." in k for k in compvis)


def test_vae_level_attention_is_rejected_for_diffusers():
    with pytest.raises(ValueError, match="vae_attn_resolutions"):
        L.diffusers_key_table(parity_tiny_a(vae_attn_resolutions=(32,)))


# --- diffusers files <-> fixture ---------------------------------------------------------------


def _diffusers_files(fixture_sd_part):
    cfg = parity_tiny_a()
    vae, unet = L.compvis_to_diffusers(L.one2any_to_compvis(fixture_sd_part), cfg)
    vae["decoder.conv_in.weight"] = np.ones((128, 4, 3, 3), np.float32)  # ignored
    unet["conv_norm_out.weight"] = np.ones(32, np.float32)  # ignored (ldm out.0)
    unet["conv_out.weight"] = np.ones((4, 32, 3, 3), np.float32)  # ignored (ldm out.2)
    return cfg, vae, unet


def test_diffusers_files_convert_to_the_fixture_bit_exact(tmp_path, fixture_sd_part):
    cfg, vae, unet = _diffusers_files(fixture_sd_part)
    assert vae["encoder.mid_block.attentions.0.to_v.weight"].shape == (128, 128)
    np.testing.assert_array_equal(
        vae["encoder.mid_block.attentions.0.to_v.weight"],
        fixture_sd_part["encoder.encoder_vq.encoder.mid.attn_1.v.weight"][:, :, 0, 0],
    )
    formats.save_state_dict(tmp_path / "vae.safetensors", vae)
    formats.save_state_dict(tmp_path / "unet.safetensors", unet)
    compvis = L.diffusers_to_compvis(
        formats.load_state_dict(tmp_path / "vae.safetensors"),
        formats.load_state_dict(tmp_path / "unet.safetensors"),
        cfg,
    )
    assert_flat_identical(L.compvis_to_one2any(compvis), fixture_sd_part)


def test_legacy_diffusers_vae_attention_names_are_accepted(fixture_sd_part):
    cfg, vae, unet = _diffusers_files(fixture_sd_part)
    prefix = "encoder.mid_block.attentions.0."
    for new, old in (
        ("to_q", "query"),
        ("to_k", "key"),
        ("to_v", "value"),
        ("to_out.0", "proj_attn"),
    ):
        for p in ("weight", "bias"):
            vae[f"{prefix}{old}.{p}"] = vae.pop(f"{prefix}{new}.{p}")
    assert_flat_identical(
        L.compvis_to_one2any(L.diffusers_to_compvis(vae, unet, cfg)), fixture_sd_part
    )
    vae[prefix + "to_q.weight"] = vae[prefix + "query.weight"]
    with pytest.raises(L.LayoutError, match="also given as"):
        L.diffusers_to_compvis(vae, unet, cfg)


def test_diffusers_errors_list_every_offender_at_once(fixture_sd_part):
    cfg, vae, unet = _diffusers_files(fixture_sd_part)
    del unet["up_blocks.1.upsamplers.0.conv.bias"]
    del vae["encoder.conv_in.weight"]
    unet["down_blocks.0.attentions.0.transformer_blocks.1.norm1.weight"] = np.ones(32, np.float32)
    vae["encoder.mid_block.attentions.0.to_q.weight"] = np.ones((128, 128, 1, 1), np.float32)
    del vae["post_quant_conv.weight"], vae["post_quant_conv.bias"]  # optional: not an error
    with pytest.raises(L.LayoutError) as err:
        L.diffusers_to_compvis(vae, unet, cfg)
    assert err.value.missing == (
        "vae/encoder.conv_in.weight",
        "unet/up_blocks.1.upsamplers.0.conv.bias",
    )
    assert err.value.unknown == (
        "unet/down_blocks.0.attentions.0.transformer_blocks.1.norm1.weight",
    )
    assert len(err.value.mis_shaped) == 1
    assert "encoder.mid_block.attentions.0.to_q.weight (128, 128, 1, 1)" in err.value.mis_shaped[0]
    ok = L.diffusers_to_compvis(
        {
            **vae,
            "encoder.conv_in.weight": np.zeros((32, 3, 3, 3), np.float32),
            "encoder.mid_block.attentions.0.to_q.weight": np.zeros((128, 128), np.float32),
        },
        {**unet, "up_blocks.1.upsamplers.0.conv.bias": np.zeros(128, np.float32)},
        cfg,
        ignore_prefixes=("down_blocks.0.attentions.0.transformer_blocks.1.",),
    )
    assert "first_stage_model.post_quant_conv.weight" not in ok


def test_long_offender_lists_are_cut_in_the_message_but_kept_whole():
    sd = {f"vendor.extra_{i}.weight": np.zeros(1, np.float32) for i in range(L.MAX_LISTED + 5)}
    with pytest.raises(L.LayoutError) as err:
        L.compvis_to_one2any(sd)
    assert len(err.value.unknown) == L.MAX_LISTED + 5
    assert f"{L.MAX_LISTED + 5} unknown keys" in str(err.value)
    assert str(err.value).endswith("... and 5 more")
    assert f"vendor.extra_{L.MAX_LISTED - 1}.weight" in str(err.value)
    assert f"vendor.extra_{L.MAX_LISTED}.weight" not in str(err.value)
