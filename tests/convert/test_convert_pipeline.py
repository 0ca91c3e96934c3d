"""End-to-end conversions (o2a_jax.convert.pipeline, .checkpoint, the CLI) on the parity fixture:
official file -> Flax -> orbax -> Flax -> official file is bit-exact; Stable-Diffusion weights
(CompVis or diffusers layout) replace exactly the `vae` and `unet` subtrees of a fresh model."""

import numpy as np
import pytest
from flax import traverse_util
from helpers.reference_paths import FIXTURE_DIR
from helpers.tree_asserts import assert_flat_identical

from o2a_jax.convert import __main__ as cli
from o2a_jax.convert import checkpoint, formats, pipeline
from o2a_jax.convert import sd_layouts as L
from o2a_jax.convert.torch_layout import model_structure
from o2a_jax.models.config import parity_tiny_a

NON_SD = ("fusion", "ref_encoder", "decoder", "roc_head")


@pytest.fixture(scope="module")
def cfg():
    return parity_tiny_a()


@pytest.fixture(scope="module")
def fixture_sd():
    with np.load(FIXTURE_DIR / "state_dict.npz") as npz:
        return {k: npz[k] for k in npz.files}


@pytest.fixture(scope="module")
def fixture_variables(fixture_sd, cfg):
    return pipeline.official_to_variables(fixture_sd, cfg)[0]


def _nest(flat):
    return traverse_util.unflatten_dict(dict(flat), sep="/")


def _flat(tree):
    return {k: np.asarray(v) for k, v in traverse_util.flatten_dict(tree, sep="/").items()}


@pytest.fixture(scope="module")
def fresh(cfg):
    """Stand-in for a fresh init: the model's exact variable tree filled with other numbers."""
    leaves, _ = model_structure(cfg)
    rng = np.random.default_rng(7)
    flat = {p: rng.standard_normal(s.shape).astype(s.dtype) for p, s in leaves.items()}
    variables = _nest(flat)
    return {"params": variables["params"], "batch_stats": variables["batch_stats"]}


def test_fixture_config_json_resolves_to_the_preset(cfg):
    assert cli.resolve_config(str(FIXTURE_DIR / "config.json"), []) == cfg
    assert cli.resolve_config("parity_tiny_a", ["timestep=3"]).timestep == 3


def test_official_file_round_trips_through_orbax_bit_exact(tmp_path, fixture_sd, cfg):
    src = tmp_path / "one2any.safetensors"
    formats.save_state_dict(src, {"module." + k: v for k, v in fixture_sd.items()})  # DDP
    ckpt = tmp_path / "orbax"
    cli.main(["--from", "one2any", "--input", str(src), "--config", "parity_tiny_a",
              "--out", str(ckpt)])  # fmt: skip
    out = tmp_path / "back.safetensors"
    cli.main(["--to", "torch", "--input", str(ckpt), "--out", str(out)])
    assert_flat_identical(
        formats.load_state_dict(out), fixture_sd
    )  # all 869 entries, int64 counters too

    # The orbax variables are the fixture in Flax layout (Conv2d OIHW -> HWIO).
    loaded = checkpoint.load_converted(ckpt)
    kernel = loaded.variables["params"]["unet"]["input_blocks_0_0"]["kernel"]
    weight = fixture_sd["encoder.unet.unet.diffusion_model.input_blocks.0.0.weight"]
    np.testing.assert_array_equal(kernel, weight.transpose(2, 3, 1, 0))
    assert loaded.config["unet_context_dim"] == 64
    assert sorted(loaded.torch_extras) == sorted(
        [k for k in fixture_sd if "num_batches_tracked" in k or "post_quant_conv" in k]
        + ["text_adapter.pos_embed.pe"]
    )


def test_load_converted_is_strict_about_the_variable_tree(tmp_path, fixture_variables, cfg):
    ckpt = tmp_path / "orbax"
    checkpoint.save_converted(ckpt, fixture_variables, cfg)
    leaves, _ = model_structure(cfg)
    abstract = _nest(dict(leaves))
    restored = checkpoint.load_converted(ckpt, abstract)
    assert_flat_identical(_flat(restored.variables), _flat(fixture_variables))
    assert restored.torch_extras == {}

    other, _ = model_structure(parity_tiny_a(unet_context_dim=32, roe_text_dim=32))
    with pytest.raises(ValueError) as err:
        checkpoint.load_converted(ckpt, _nest(dict(other)))
    message = str(err.value)
    first = message.split("first mismatch: ")[1].splitlines()[0]
    # Paths in sorted order: batch_stats/ comes first; both shapes are named.
    path = "batch_stats/ref_encoder/cond_encoder_2/net_1/mean"
    assert first == f"{path}: checkpoint (64,) float32 vs model (32,) float32"
    assert "attn2/to_k/kernel: checkpoint (64, 128) float32 vs model (32, 128) float32" in message
    with pytest.raises(ValueError, match="already exists"):
        checkpoint.save_converted(ckpt, fixture_variables, cfg)
    one = np.zeros(1, np.float32)
    for extras in ({"a.b": one, "a.b.c": one}, {"a.b.c": one, "a.b": one}):
        with pytest.raises(ValueError, match="torch_extras"):
            checkpoint.save_converted(tmp_path / "x", fixture_variables, cfg, torch_extras=extras)


def _compvis_file(tmp_path, fixture_sd):
    compvis = L.one2any_to_compvis(L.select_sd_keys(fixture_sd))
    compvis["first_stage_model.decoder.conv_out.weight"] = np.ones((3, 32, 3, 3), np.float32)
    compvis["model.diffusion_model.out.2.bias"] = np.ones(4, np.float32)
    compvis["cond_stage_model.transformer.final_layer_norm.weight"] = np.ones(8, np.float32)
    compvis["alphas_cumprod"] = np.ones(10, np.float32)
    path = tmp_path / "sd15.safetensors"
    formats.save_state_dict(path, compvis)
    return path


def test_compvis_merge_replaces_exactly_vae_and_unet(
    tmp_path, fixture_sd, fixture_variables, fresh, cfg
):
    path = _compvis_file(tmp_path, fixture_sd)
    merged, extras = pipeline.load_sd_pretrained(fresh, cfg, "compvis", path)
    for name in NON_SD:
        assert merged["params"][name] is fresh["params"][name]
    assert merged["batch_stats"] == fresh["batch_stats"]
    for name in pipeline.SD_TOP_LEVEL:
        assert_flat_identical(
            _flat(merged["params"][name]), _flat(fixture_variables["params"][name])
        )
        fresh_leaf = next(iter(_flat(fresh["params"][name]).values()))
        assert not np.array_equal(fresh_leaf, next(iter(_flat(merged["params"][name]).values())))
    assert sorted(extras) == ["encoder.encoder_vq.post_quant_conv.bias",
                              "encoder.encoder_vq.post_quant_conv.weight"]  # fmt: skip


def test_diffusers_cli_fills_sd_parts_and_reverses_to_torch(
    tmp_path, fixture_sd, fresh, cfg, monkeypatch
):
    vae, unet = L.compvis_to_diffusers(L.one2any_to_compvis(L.select_sd_keys(fixture_sd)), cfg)
    vae["decoder.mid_block.attentions.0.to_q.weight"] = np.ones((128, 128), np.float32)
    unet["conv_out.weight"] = np.ones((4, 32, 3, 3), np.float32)
    formats.save_state_dict(tmp_path / "vae.safetensors", vae)
    formats.save_state_dict(tmp_path / "unet.safetensors", unet)
    seeds = []
    monkeypatch.setattr(pipeline, "init_variables", lambda c, seed: seeds.append(seed) or fresh)
    ckpt = tmp_path / "orbax"
    config_json = str(FIXTURE_DIR / "config.json")
    cli.main(["--from", "diffusers", "--input", str(tmp_path / "vae.safetensors"),
              "--input-unet", str(tmp_path / "unet.safetensors"),
              "--config", config_json, "--out", str(ckpt), "--seed", "3"])  # fmt: skip
    assert seeds == [3]
    out = tmp_path / "back.safetensors"
    cli.main(["--to", "torch", "--input", str(ckpt), "--out", str(out)])
    back = formats.load_state_dict(out)
    sd_keys = L.select_sd_keys(fixture_sd)
    assert_flat_identical(
        {k: back[k] for k in sd_keys}, sd_keys
    )  # post_quant_conv carried as an extra
    fresh_torch = pipeline.variables_to_official(fresh, cfg)
    non_sd = {k: v for k, v in fresh_torch.items() if not k.startswith(L.ONE2ANY_SD_PREFIXES)}
    assert_flat_identical({k: v for k, v in back.items() if k not in sd_keys}, non_sd)


def test_merge_pretrained_lists_every_offender(fresh, fixture_variables):
    unet = fixture_variables["params"]["unet"]
    bad_unet = {**unet, "extra_block": {"kernel": np.zeros(1, np.float32)}}
    bad_unet["input_blocks_0_0"] = {"kernel": np.zeros((3, 3, 4, 7), np.float32)}  # no bias
    partial = {"params": {"unet": bad_unet, "fusion": fresh["params"]["fusion"]}}
    with pytest.raises(ValueError) as err:
        pipeline.merge_pretrained(fresh, partial)
    message = str(err.value)
    for needle in (
        "params: subtrees not expected: ['fusion']",
        "params: expected subtrees missing: ['vae']",
        "params/unet/extra_block/kernel: not in the model",
        "params/unet/input_blocks_0_0/bias: missing",
        "params/unet/input_blocks_0_0/kernel: given (3, 3, 4, 7) float32, model (3, 3, 4, 32)",
    ):
        assert needle in message
    ok = pipeline.merge_pretrained(fresh, {"params": {"unet": unet}}, expected_top_level=("unet",))
    assert ok["params"]["unet"] is unet and ok["params"]["vae"] is fresh["params"]["vae"]


def test_sd_part_must_match_the_model_keys(fixture_sd, fresh, cfg):
    sd = L.select_sd_keys(fixture_sd)
    del sd["encoder.unet.unet.diffusion_model.middle_block.1.proj_in.bias"]
    sd["encoder.unet.unet.diffusion_model.label_emb.0.0.weight"] = np.zeros((4, 4), np.float32)
    sd["encoder.encoder_vq.quant_conv.weight"] = np.zeros((8, 8, 3, 3), np.float32)
    with pytest.raises(L.LayoutError) as err:
        pipeline.sd_partial_variables(sd, cfg, fresh)
    assert err.value.missing == ("encoder.unet.unet.diffusion_model.middle_block.1.proj_in.bias",)
    assert err.value.unknown == ("encoder.unet.unet.diffusion_model.label_emb.0.0.weight",)
    assert err.value.mis_shaped == (
        "encoder.encoder_vq.quant_conv.weight (8, 8, 3, 3) (expected (8, 8, 1, 1))",
    )
