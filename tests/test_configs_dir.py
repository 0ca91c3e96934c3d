"""Every experiment config in configs/ loads, survives its JSON round trip and builds its model."""

import jax
import pytest

from o2a_jax.config import from_dict, to_dict
from o2a_jax.experiment import CONFIGS_DIR, ExperimentConfig, load_experiment
from o2a_jax.models.inputs import dummy_inputs
from o2a_jax.run_config import ALWAYS_FROZEN_GROUPS
from o2a_jax.train.state import build_model

CONFIG_NAMES = sorted(p.stem for p in CONFIGS_DIR.glob("*.py") if p.stem != "__init__")


def test_the_configs_directory_holds_the_documented_configs():
    assert {"tiny", "mid", "learn", "sd15"} <= set(CONFIG_NAMES)


@pytest.mark.parametrize("name", [n for n in CONFIG_NAMES if n != "sd15"])
def test_config_loads_round_trips_and_builds_its_model(name):
    """sd15's own shape test is in test_model_shapes (parameter counts)."""
    _, cfg = load_experiment(name)
    assert from_dict(ExperimentConfig, to_dict(cfg)) == cfg
    model = build_model(cfg)
    crop = cfg.data.crop_size
    out = jax.eval_shape(
        lambda r: model.init_with_output(r, *dummy_inputs(2, crop), train=False)[0],
        jax.random.PRNGKey(0),
    )
    assert out["pred_nocs"].shape == (2, crop, crop, 3)
    cfg.train.check_devices(1)


def test_learn_config_trains_everything_from_scratch_on_roll_only_pairs():
    """The settings benchmarks/learn_synthetic.py's measured numbers were taken with."""
    _, cfg = load_experiment("learn")
    syn, tc = cfg.data.synthetic, cfg.train
    assert tc.frozen_groups == ALWAYS_FROZEN_GROUPS  # no VAE; the DINOv2 group (absent) only
    assert tc.unet_lr_scale == 1.0 and tc.schedule == "constant"
    assert (syn.view_angle_min_deg, syn.view_angle_max_deg, syn.inplane_max_deg) == (0, 0, 45)
    assert syn.symmetric_fraction == 0 and syn.num_distractors == 0 and not syn.occluders


def test_the_default_config_path_loads_from_outside_the_repository(tmp_path, monkeypatch):
    """`python /path/to/train.py` from another folder: "configs/tiny" is the repository's."""
    monkeypatch.chdir(tmp_path)
    name, cfg = load_experiment("configs/tiny")
    assert name == "tiny" and cfg == load_experiment("tiny")[1]
    assert load_experiment("configs/tiny.py")[1] == cfg
