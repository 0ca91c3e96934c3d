"""One type for the pair-record settings (o2a_jax.data.record_settings).

Protects: the data config's record settings are exactly its `RecordSettings` fields (one key
each, for every source, the synthetic generator included); a protocol's settings keep its
crop / ROC rule / depth filter and build every query with one pixel; `make_pair_record` gives
the same record from a settings value and from keyword overrides, refuses unknown names; bad
values name the field; a run's config.json written before the synthetic copies were removed
still loads (the copies were never used by the loader).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from o2a_jax.config import ConfigError, to_dict
from o2a_jax.data.config import DataConfig
from o2a_jax.data.pairs import ObjectInfo, View, make_pair_record
from o2a_jax.data.record_settings import RECORD_SETTING_NAMES, RecordSettings
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.eval.protocols import get_protocol
from o2a_jax.experiment import experiment_from_dict, load_experiment


def _views() -> tuple[View, View]:
    """A 24 x 24 px square plate 0.5 m away, seen twice (the query shifted 1 cm along x)."""
    K = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
    depth = np.full((64, 64), 0.5)
    mask = np.zeros((64, 64), bool)
    mask[20:44, 20:44] = True
    rgb = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    query_pose = np.eye(4)
    query_pose[0, 3] = 0.01
    return View(rgb, depth, mask, K, np.eye(4)), View(rgb, depth, mask, K, query_pose)


def test_data_config_record_settings_are_its_record_fields():
    data = DataConfig(crop_size=64, roc_rule="clip", min_query_pixels=7, depth_outlier_filter=0.1)
    settings = data.record_settings()
    assert type(settings) is RecordSettings
    assert {n: getattr(settings, n) for n in RECORD_SETTING_NAMES} == {
        n: getattr(data, n) for n in RECORD_SETTING_NAMES
    }
    source = SyntheticPairSource(data.synthetic, settings=data)  # the generator cuts with them
    assert source.settings == settings


def test_protocol_settings_keep_its_preprocessing_and_build_one_pixel_queries():
    linemod = get_protocol("linemod").record_settings(crop_size=32)
    assert (linemod.crop_ratio, linemod.crop_mode, linemod.roc_rule) == (1.5, "test", "clip")
    assert linemod.min_query_pixels == linemod.min_ref_pixels == 1 and linemod.crop_size == 32
    assert get_protocol("ycbv").record_settings(crop_size=32).depth_outlier_filter == 0.1


def test_settings_value_and_keyword_overrides_give_the_same_record():
    ref, query = _views()
    settings = RecordSettings(crop_size=16, max_symmetries=4, roc_rule="clip")
    a = make_pair_record(ref, query, ObjectInfo(1), settings)
    b = make_pair_record(ref, query, ObjectInfo(1), crop_size=16, max_symmetries=4, roc_rule="clip")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert a["query_rgb"].shape == (16, 16, 3) and a["sym_transforms"].shape == (4, 4, 4)
    with pytest.raises(ValueError, match="unknown settings \\['crop'\\]"):
        make_pair_record(ref, query, ObjectInfo(1), crop=16)


def test_bad_values_name_the_field():
    with pytest.raises(ConfigError, match="RecordSettings.crop_mode"):
        RecordSettings(crop_mode="middle")
    with pytest.raises(ConfigError, match="DataConfig.min_query_pixels"):
        DataConfig(min_query_pixels=0)
    with pytest.raises(ConfigError, match="RecordSettings.roc_rule"):
        make_pair_record(*_views(), ObjectInfo(1), roc_rule="keep")


def test_a_config_json_with_the_old_synthetic_copies_still_loads():
    cfg = load_experiment("tiny")[1]
    old = to_dict(cfg)
    old["data"]["synthetic"].update(
        crop_size=64, crop_ratio=1.2, crop_mode="train", roc_rule="drop", max_symmetries=64,
        max_sym_disc_step=0.05,
    )  # fmt: skip
    assert experiment_from_dict(old) == cfg
    typo = to_dict(cfg)
    typo["data"]["synthetic"]["crop_sise"] = 64  # anything else is still an error
    with pytest.raises(ConfigError, match="crop_sise"):
        experiment_from_dict(typo)
    assert dataclasses.replace(cfg.data, crop_size=32).record_settings().crop_size == 32
