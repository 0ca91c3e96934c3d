"""Starting a `vae+dinov2` run: `python -m o2a_jax.convert --from compvis ... --input-dinov2`
writes one checkpoint holding SD-1.5 and DINOv2, which `--init-from` takes; sources that would
leave the frozen ViT (or the rest) at its initialisation are refused."""

import numpy as np
import pytest
from helpers.dinov2_weights import TINY_DINOV2, hub_state_dict, tiny_dinov2

from o2a_jax.convert import __main__ as convert_cli
from o2a_jax.convert import formats, sd_layouts
from o2a_jax.convert.dinov2 import load_dinov2_pretrained
from o2a_jax.convert.init_from import DIFFUSERS_UNET, DIFFUSERS_VAE, load_init_weights
from o2a_jax.convert.torch_layout import flax_to_torch_state_dict
from o2a_jax.models.structure import host_init

CFG = tiny_dinov2()
SETS = [f"--set={k}={v}" for k, v in TINY_DINOV2.items()]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """An SD-1.5 CompVis file and a DINOv2 hub file that fit CFG."""
    tmp = tmp_path_factory.mktemp("dinov2_init")
    hub = hub_state_dict(CFG, seed=4)
    formats.save_state_dict(tmp / "dinov2.safetensors", hub)
    trained = load_dinov2_pretrained(host_init(CFG, 7), CFG, tmp / "dinov2.safetensors")
    official = flax_to_torch_state_dict(trained, CFG)  # as a checkpoint trained with --dino
    compvis = sd_layouts.one2any_to_compvis(sd_layouts.select_sd_keys(official))
    formats.save_state_dict(tmp / "sd15.safetensors", compvis)
    return tmp, official, hub


def _convert(tmp, out, *extra):
    argv = ["--from", "compvis", "--input", str(tmp / "sd15.safetensors"), "--config", "tiny"]
    return convert_cli.main([*argv, *SETS, "--out", str(tmp / out), *extra])


def test_convert_then_init_from_gives_sd_and_dinov2(files):
    tmp, official, hub = files
    assert _convert(tmp, "init", "--input-dinov2", str(tmp / "dinov2.safetensors")) == 0
    fresh = host_init(CFG, 0)
    variables, what = load_init_weights(tmp / "init", CFG, fresh)
    assert "converted checkpoint" in what
    back = flax_to_torch_state_dict(variables, CFG)
    for key, value in hub.items():
        if key != "mask_token":
            np.testing.assert_array_equal(back["dino." + key], value, err_msg=key)
    for key in sd_layouts.select_sd_keys(official):
        np.testing.assert_array_equal(back[key], official[key], err_msg=key)


def test_convert_refuses_a_dinov2_model_without_its_weights_and_the_reverse(files, capsys):
    tmp, _, _ = files
    assert _convert(tmp, "no_dino") == 2
    assert "--input-dinov2: model.query_features 'vae+dinov2' needs" in capsys.readouterr().err
    argv = ["--from", "compvis", "--input", str(tmp / "sd15.safetensors"), "--config", "tiny"]
    argv += ["--out", str(tmp / "vae_only"), "--input-dinov2", str(tmp / "dinov2.safetensors")]
    assert convert_cli.main(argv) == 2
    assert "model.query_features is 'vae' (no DINOv2)" in capsys.readouterr().err
    assert not (tmp / "no_dino").exists() and not (tmp / "vae_only").exists()


def test_init_from_refuses_sources_that_leave_part_of_the_model_random(files):
    tmp, official, _ = files
    fresh = host_init(CFG, 0)
    with pytest.raises(ValueError, match="an SD-1.5 file.*needs the DINOv2 weights"):
        load_init_weights(tmp / "sd15.safetensors", CFG, fresh)
    with pytest.raises(ValueError, match="holds DINOv2 hub weights alone"):
        load_init_weights(tmp / "dinov2.safetensors", CFG, fresh)
    compvis = sd_layouts.one2any_to_compvis(sd_layouts.select_sd_keys(official))
    for rel, part in zip(
        (DIFFUSERS_VAE, DIFFUSERS_UNET), sd_layouts.compvis_to_diffusers(compvis, CFG), strict=True
    ):
        formats.save_state_dict(tmp / "diffusers" / rel, part)
    with pytest.raises(ValueError, match="an SD-1.5 folder.*needs the DINOv2 weights"):
        load_init_weights(tmp / "diffusers", CFG, fresh)
    formats.save_state_dict(tmp / "one2any_dino.safetensors", official)
    variables, what = load_init_weights(tmp / "one2any_dino.safetensors", CFG, fresh)
    assert "official One2Any" in what
    assert not np.array_equal(official["dino.pos_embed"], fresh["params"]["dino"]["pos_embed"])
    back = flax_to_torch_state_dict(variables, CFG)
    for key, value in official.items():
        np.testing.assert_array_equal(back[key], value, err_msg=key)


def test_query_latents_with_dinov2_features_are_refused_at_config_time():
    """DINOv2 reads the query RGB, which data.query_input='latents' never loads: refused when
    the experiment config is built, before any source is opened or step traced."""
    from o2a_jax.config import ConfigError, apply_overrides
    from o2a_jax.experiment import load_experiment

    cfg = load_experiment("tiny")[1]
    overrides = ["data.source=shards", "data.root=unused", "data.query_input=latents"]
    assert apply_overrides(cfg, overrides).data.query_input == "latents"
    with pytest.raises(ConfigError, match="data.query_input.*vae\\+dinov2"):
        apply_overrides(cfg, [*overrides, "model.query_features=vae+dinov2"])
