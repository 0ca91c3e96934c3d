"""A combined training source (`data.sources`): members concatenated in order, shuffled together.

Protects: the concatenation maps every index to its member's record (BOP + FoundationPose +
synthetic members, opened with the parent's record settings), the per-member counts are logged,
the official OO3D filters reach the BOP reader, the loader draws from every member, members are
configured from JSON with specific errors, and one member's skips are counted under its name.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from helpers.dataset_folders import write_bop, write_fp

from o2a_jax.config import ConfigError, apply_overrides
from o2a_jax.data.combined import CombinedSource
from o2a_jax.data.config import DataConfig
from o2a_jax.data.loader import PairLoader
from o2a_jax.data.skips import SampleSkipped, SkipCounter
from o2a_jax.data.source_factory import open_source

RECORD = ["crop_size=16", "max_symmetries=64", "roc_rule=clip", "min_query_pixels=10"]


def _config(tmp_path, members: str) -> DataConfig:
    return apply_overrides(DataConfig(), [*RECORD, f"sources={members}"])


def test_members_concatenate_in_order_with_counts_in_the_log(tmp_path, caplog):
    bop, fp = write_bop(tmp_path / "oo3d"), write_fp(tmp_path / "gso")[0]
    members = (
        f'[{{"source": "bop", "root": "{bop}", "split": "test", "max_pairs": 3}},'
        f' {{"source": "foundationpose", "root": "{fp}", "name": "gso"}}]'
    )
    cfg = _config(tmp_path, members)
    with caplog.at_level(logging.INFO, logger="o2a_jax.data.source_factory"):
        combined = open_source(cfg)
    alone = [open_source(cfg.member(i)) for i in range(2)]
    assert isinstance(combined, CombinedSource)
    assert combined.counts == {"bop:oo3d": 3, "gso": len(alone[1])} and len(alone[1]) > 0
    assert len(combined) == 3 + len(alone[1])
    for index, (member, local) in enumerate(
        [(0, i) for i in range(3)] + [(1, i) for i in range(len(alone[1]))]
    ):
        try:
            want = alone[member][local]
        except SampleSkipped as err:  # a per-sample skip of the member is the combined one's
            with pytest.raises(SampleSkipped, match=err.reason):
                combined[index]
            continue
        got = combined[index]
        assert set(got) == set(want)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=f"{index} {key}")
    assert f"combined source: bop:oo3d 3 pairs, gso {len(alone[1])} pairs" in caplog.text
    with pytest.raises(IndexError, match="out of range"):
        combined[len(combined)]


def test_the_official_oo3d_filters_reach_the_bop_reader(tmp_path):
    bop = write_bop(tmp_path / "oo3d")
    plain = _config(tmp_path, f'[{{"source": "bop", "root": "{bop}", "split": "test"}}]')
    strict = _config(
        tmp_path,
        f'[{{"source": "bop", "root": "{bop}", "split": "test", "min_bbox_visib": 100000}}]',
    )
    assert len(open_source(plain)) > 0
    assert open_source(strict).counts == {"bop:oo3d": 0}


def test_the_loader_shuffles_over_every_member(tmp_path):
    members = (
        '[{"source": "synthetic", "split": "train", "max_pairs": 6, "name": "a"},'
        ' {"source": "synthetic", "split": "heldout", "max_pairs": 6, "name": "b"}]'
    )
    cfg = apply_overrides(DataConfig(), ["crop_size=32", f"sources={members}"])
    source = open_source(cfg)
    assert source.counts == {"a": 6, "b": 6}
    in_order = [(int(source[i]["obj_id"]), float(source[i]["query_rgb"].sum())) for i in range(12)]
    loader = PairLoader(source, global_batch_size=4, seed=3, shuffle=True, prefetch=0)
    batches = [next(loader) for _ in range(3)]  # one epoch: 12 pairs
    assert batches[0]["query_rgb"].shape == (4, 32, 32, 3)
    seen = [
        (int(b["obj_id"][j]), float(b["query_rgb"][j].sum())) for b in batches for j in range(4)
    ]
    assert sorted(seen) == sorted(in_order)  # every pair of both members exactly once
    assert seen != in_order  # shuffled over the whole, not member after member


def test_members_are_validated_with_specific_errors():
    with pytest.raises(ConfigError, match=r"sources\[1\]\.root"):
        apply_overrides(DataConfig(), ['sources=[{"source": "synthetic"}, {"source": "bop"}]'])
    with pytest.raises(ConfigError, match="repeat"):
        apply_overrides(
            DataConfig(), ['sources=[{"source": "synthetic"}, {"source": "synthetic"}]']
        )
    with pytest.raises(ConfigError, match=r"sources\[0\]\.source"):
        apply_overrides(DataConfig(), ['sources=[{"source": "nope", "root": "x"}]'])


def test_member_skips_are_counted_under_the_member_name():
    class Member:
        def __init__(self, n, skipped):
            self.n, self.skips = n, SkipCounter(skipped)

        def __len__(self):
            return self.n

        def __getitem__(self, i):
            return {"i": np.int32(i)}

    combined = CombinedSource(
        [("oo3d", Member(2, {"missing instance": 3})), ("gso", Member(1, {}))]
    )
    assert combined.skips.as_dict() == {"oo3d: missing instance": 3}
    assert [int(combined[i]["i"]) for i in range(3)] == [0, 1, 0]
    assert "oo3d 2 pairs, gso 1 pairs; total 3" in combined.summary()
