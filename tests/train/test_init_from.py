"""train.py --init-from: official One2Any and SD-1.5 (CompVis, diffusers) files, converted dirs.

Inputs are built from the torch parity fixture's state dict (official layout) written by the
test as .safetensors, renamed to the CompVis and diffusers layouts with the converter's reverse
mappings. Each loaded model is checked by converting it back to the official torch layout and
comparing every array bit for bit with the fixture file (independent of the forward mapping),
and, for SD inputs, by checking that the non-SD parts are exactly the fresh initialisation.
"""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from flax import traverse_util
from helpers.reference_paths import FIXTURE_DIR, REPO

from o2a_jax.checkpoint import Checkpointer
from o2a_jax.convert import formats, pipeline, sd_layouts
from o2a_jax.convert.checkpoint import save_converted
from o2a_jax.convert.init_from import DIFFUSERS_UNET, DIFFUSERS_VAE, load_init_weights
from o2a_jax.convert.keys import CONSTANT_BUFFERS
from o2a_jax.convert.torch_layout import flax_to_torch_state_dict
from o2a_jax.data.config import DataConfig
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.models.config import ModelConfig, tiny
from o2a_jax.models.structure import host_init
from o2a_jax.run_config import TrainConfig
from o2a_jax.train.setup import setup
from o2a_jax.train.sharding import make_mesh
from o2a_jax.train.state import initial_state

FIXTURE = FIXTURE_DIR
SD_TOP = ("vae", "unet")
NON_SD = ("ref_encoder", "fusion", "decoder", "roc_head")


@pytest.fixture(scope="module")
def official():
    config = ModelConfig.from_official(json.loads((FIXTURE / "config.json").read_text()))
    state_dict = formats.load_state_dict(FIXTURE / "state_dict.npz", to_float32=True)
    return config, state_dict


def _flat(tree):
    return {k: np.asarray(v) for k, v in traverse_util.flatten_dict(tree, sep="/").items()}


def _assert_same_tree(a, b):
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        assert fa[k].dtype == fb[k].dtype and np.array_equal(fa[k], fb[k]), k


def _assert_back_to_torch_equals(variables, config, state_dict, prefixes=None):
    back = flax_to_torch_state_dict(variables, config)
    keys = [
        k
        for k in back
        if (prefixes is None or k.startswith(prefixes))
        and k not in CONSTANT_BUFFERS  # computed tables, not variables
        and not k.endswith("num_batches_tracked")  # torch counters, not variables
    ]
    assert keys
    for k in keys:
        assert np.array_equal(back[k], state_dict[k]), k


def test_official_safetensors_file_loads_every_variable(tmp_path, official):
    config, state_dict = official
    path = tmp_path / "one2any.safetensors"
    formats.save_state_dict(path, state_dict)
    fresh = host_init(config, seed=3)
    variables, what = load_init_weights(path, config, fresh)
    assert "official One2Any" in what
    got, want = _flat(variables), _flat(fresh)
    assert got.keys() == want.keys()
    assert all(got[k].shape == want[k].shape and got[k].dtype == want[k].dtype for k in got)
    _assert_back_to_torch_equals(variables, config, state_dict)


def test_compvis_sd_file_fills_vae_and_unet_and_keeps_the_rest_fresh(tmp_path, official):
    config, state_dict = official
    compvis = sd_layouts.one2any_to_compvis(sd_layouts.select_sd_keys(state_dict))
    assert any(k.startswith("first_stage_model.") for k in compvis)
    path = tmp_path / "sd15.safetensors"
    formats.save_state_dict(path, compvis)
    fresh = host_init(config, seed=5)
    variables, what = load_init_weights(path, config, fresh)
    assert "CompVis" in what
    _assert_back_to_torch_equals(
        variables, config, state_dict, prefixes=sd_layouts.ONE2ANY_SD_PREFIXES
    )
    for collection in ("params", "batch_stats"):
        for name in NON_SD:
            if name in fresh[collection]:
                _assert_same_tree(variables[collection][name], fresh[collection][name])


def test_diffusers_folder_fills_vae_and_unet(tmp_path, official):
    config, state_dict = official
    compvis = sd_layouts.one2any_to_compvis(sd_layouts.select_sd_keys(state_dict))
    vae, unet = sd_layouts.compvis_to_diffusers(compvis, config)
    for rel, part in ((DIFFUSERS_VAE, vae), (DIFFUSERS_UNET, unet)):
        (tmp_path / rel).parent.mkdir(parents=True)
        formats.save_state_dict(tmp_path / rel, part)
    fresh = host_init(config, seed=5)
    variables, what = load_init_weights(tmp_path, config, fresh)
    assert "diffusers" in what
    _assert_back_to_torch_equals(
        variables, config, state_dict, prefixes=sd_layouts.ONE2ANY_SD_PREFIXES
    )
    _assert_same_tree(variables["params"]["roc_head"], fresh["params"]["roc_head"])


def test_converted_checkpoint_directory_loads_every_variable(tmp_path, official):
    config, state_dict = official
    converted, _ = pipeline.official_to_variables(state_dict, config)
    save_converted(tmp_path / "ckpt", converted, config)
    variables, what = load_init_weights(tmp_path / "ckpt", config, host_init(config, seed=1))
    assert "converted" in what
    _assert_back_to_torch_equals(variables, config, state_dict)


def test_weights_for_another_config_list_the_offending_keys(tmp_path, official):
    _, state_dict = official
    path = tmp_path / "one2any.safetensors"
    formats.save_state_dict(path, state_dict)
    other = tiny()
    with pytest.raises(Exception, match="encoder") as err:
        load_init_weights(path, other, host_init(other, seed=0))
    assert "shape" in str(err.value).lower() or "missing" in str(err.value).lower()


def test_a_folder_of_neither_kind_and_a_missing_path_are_clear_errors(tmp_path, official):
    config, _ = official
    fresh = host_init(config, seed=0)
    with pytest.raises(FileNotFoundError, match="neither a converted checkpoint"):
        load_init_weights(tmp_path, config, fresh)
    with pytest.raises(FileNotFoundError, match="no file or directory"):
        load_init_weights(tmp_path / "nope.safetensors", config, fresh)


def test_initial_state_with_init_from_places_the_weights_and_fresh_moments(tmp_path, official):
    config, state_dict = official
    path = tmp_path / "one2any.safetensors"
    formats.save_state_dict(path, state_dict)
    cfg = ExperimentConfig(model=config, data=DataConfig(crop_size=64), train=TrainConfig())
    mesh = make_mesh()
    ckpt = Checkpointer(tmp_path / "ckpts", max_to_keep=1, async_save=False)
    try:
        state, _, data_state, origin = initial_state(
            cfg=cfg,
            built=setup(cfg, mesh),
            mesh=mesh,
            checkpointer=ckpt,
            resume=False,
            resume_from=None,
            init_from=str(path),
        )
    finally:
        ckpt.close()
    assert origin == f"init from {path}" and data_state is None
    assert all(
        len(leaf.sharding.device_set) == mesh.size and leaf.sharding.is_fully_replicated
        for leaf in jax.tree.leaves(state.params)
    )
    variables = jax.device_get({"params": state.params, "batch_stats": state.batch_stats})
    _assert_back_to_torch_equals(variables, config, state_dict)
    moments = [np.asarray(x) for x in jax.tree.leaves(state.opt_state) if np.ndim(x) > 0]
    assert moments and all(not m.any() for m in moments)
    assert int(state.step) == 0


def test_train_cli_reports_a_bad_init_from_path_before_compiling(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_LOG_COMPILES="1")
    out = subprocess.run(
        [
            sys.executable,
            str(REPO / "train.py"),
            "--workdir",
            str(tmp_path / "w"),
            "--init-from",
            str(tmp_path / "missing.safetensors"),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 2, out.stderr[-2000:]  # bad input: one error line, no traceback
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "missing.safetensors" in errors[0]
    assert "Traceback" not in out.stderr
    assert "Finished XLA compilation of jit(train_step" not in out.stderr
