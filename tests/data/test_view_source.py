"""Training and evaluation cut their records from one `ViewSource` (issue 18).

Protects: an evaluation source over a BOP reader yields, per evaluated pair, the record cut from
that pair's reference and query instances (read here with `reader.view`, not through
`view_pair`), which is also the training record; the full query view and the pair's ids; other
eval settings re-cut the same views. The synthetic generator's `view_pair(i)` are the views its
record `source[i]` was cut from, and its eval source re-cuts those with the protocol's settings.
The BOP folder is test_readers'.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers.dataset_folders import PAIR_KW, write_bop

from o2a_jax.data.config import DataConfig
from o2a_jax.data.pairs import make_pair_record
from o2a_jax.data.readers import BopReader
from o2a_jax.data.synthetic.config import SyntheticConfig
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.data.view_source import ViewSource
from o2a_jax.eval.protocols import get_protocol
from o2a_jax.eval.sources import BopEvalSource
from o2a_jax.eval.synthetic_source import SyntheticEvalSource


def _assert_same_record(got, want):
    assert sorted(got) == sorted(want)
    for key in want:
        np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(want[key]), err_msg=key)


@pytest.fixture
def bop_reader(tmp_path):
    return BopReader(write_bop(tmp_path / "lm", broken_frame=False), "test", settings=PAIR_KW)


def test_bop_eval_source_wraps_the_training_views(bop_reader):
    assert isinstance(bop_reader, ViewSource)
    source = BopEvalSource(bop_reader, reference_query=False, tracking=False)
    assert len(source) == 3  # the three pairs whose query is not the reference image
    for i, index in enumerate(source.indices):
        ref, query = bop_reader.pair_instances(index)
        want = make_pair_record(
            bop_reader.view(ref),
            bop_reader.view(query),
            bop_reader.object_info(query.obj_id),
            PAIR_KW,
        )
        pair = source[i]
        _assert_same_record(pair.record, want)
        _assert_same_record(bop_reader[index], want)
        np.testing.assert_array_equal(pair.query_view.depth, bop_reader.view(query).depth)
        np.testing.assert_array_equal(pair.query_view.mask, bop_reader.view(query).mask)
        assert (pair.meta.obj_id, pair.meta.im_id, pair.meta.ref_im_id) == (
            int(pair.record["obj_id"]), query.im_id, ref.im_id
        )  # fmt: skip


def test_eval_settings_recut_the_same_views(bop_reader):
    other = dataclasses.replace(PAIR_KW, crop_size=24)
    source = BopEvalSource(bop_reader, reference_query=True, tracking=False)
    source.settings = other
    ref, query = bop_reader.pair_instances(1)
    want = make_pair_record(
        bop_reader.view(ref), bop_reader.view(query), bop_reader.object_info(query.obj_id), other
    )
    got = source[1].record
    assert got["query_rgb"].shape[:2] == (24, 24)
    _assert_same_record(got, want)


def test_synthetic_view_pair_is_the_views_its_record_was_cut_from():
    synthetic = SyntheticConfig(
        seed=3, num_objects=8, image_size=96, max_triangles=600, num_pairs=3, num_heldout_pairs=3
    )
    data = DataConfig(crop_size=32, synthetic=synthetic)
    generator = SyntheticPairSource(data.synthetic, "heldout", settings=data)
    protocol = get_protocol("synthetic")
    evaluation = SyntheticEvalSource(generator, protocol)
    for index in range(len(generator)):
        views = generator.view_pair(index)
        _assert_same_record(
            make_pair_record(views.ref, views.query, views.obj, generator.settings),
            generator[index],
        )
        pair = evaluation[index]
        np.testing.assert_array_equal(pair.query_view.rgb, views.query.rgb)
        _assert_same_record(
            pair.record,
            make_pair_record(views.ref, views.query, views.obj, evaluation.settings),
        )
        assert pair.meta.obj_id == int(generator[index]["obj_id"])
