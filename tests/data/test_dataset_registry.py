"""Adding a dataset: one registry entry per role reaches training and evaluation.

Protects: a reader registered once (`data.reader_registry.register_reader`) is a valid
`DataConfig.source`, is what the training source factory (`open_source`) and the shard writer
(`o2a-shards write --source NAME`) read, and its records are its views cut as the generator
cuts them; a protocol (`eval.protocols.register_protocol`) whose `layout` has an opener
(`eval.sources.register_dataset_opener`) is opened by `open_dataset_source` and evaluated end to
end by the eval pipeline (GT-ROC oracle: every pair solved). Taken names and a layout without an
opener are refused with errors naming the registry. The toy dataset is a folder with
`pairs.json`, the embedded generator's held-out pair indices to serve.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from helpers.eval_helpers import evaluate_folder

from o2a_jax.config import ConfigError
from o2a_jax.data import reader_registry
from o2a_jax.data.config import DataConfig
from o2a_jax.data.reader_registry import register_reader
from o2a_jax.data.readers import PairReader
from o2a_jax.data.record import validate_pair_record
from o2a_jax.data.shards import ShardedPairSource
from o2a_jax.data.source_factory import open_source
from o2a_jax.data.synthetic.generator import SyntheticPairSource
from o2a_jax.eval import protocols, sources
from o2a_jax.eval.protocols import EvalProtocol, get_protocol, register_protocol
from o2a_jax.eval.runner import PairMeta
from o2a_jax.eval.scoring import ObjectModel
from o2a_jax.eval.sources import open_dataset_source, register_dataset_opener
from o2a_jax.eval.view_eval_source import ViewEvalSource

PAIR_IDS = [3, 0, 5]
SMALL = {"crop_size": 32, "max_symmetries": 64, "roc_rule": "clip", "min_query_pixels": 10}


class ToyReader(PairReader):
    """The generator's held-out pairs listed in `root/pairs.json` ({"pairs": [index, ...]})."""

    name = "toy"

    def __init__(self, root, *, settings=None, max_pairs=0, synthetic=None) -> None:
        super().__init__(settings=settings, max_pairs=max_pairs)
        listing = Path(root) / "pairs.json"
        if not listing.is_file():
            raise FileNotFoundError(f"{listing}: not found")
        self.generator = SyntheticPairSource(
            DataConfig().synthetic if synthetic is None else synthetic,
            "heldout",
            settings=self.settings,
        )
        self._pairs = list(json.loads(listing.read_text())["pairs"])
        self._finish_index()

    @classmethod
    def from_config(cls, cfg) -> ToyReader:
        return cls(cfg.root, synthetic=cfg.synthetic, **cls._common(cfg))

    def generator_index(self, index: int) -> int:
        return self._pairs[index]

    def _view_pair(self, pair):
        return self.generator.view_pair(pair)

    def model_points(self, obj_id: int) -> np.ndarray:
        return self.generator.model_points(obj_id, 256)

    def models_info(self) -> dict:
        return self.generator.models_info()


class ToyEvalSource(ViewEvalSource):
    """The toy reader's pairs for evaluation: im_id = the generator's pair index."""

    def __init__(self, reader: ToyReader) -> None:
        super().__init__(reader, reader.settings)
        self.reader = reader

    def meta(self, index: int) -> PairMeta:
        i = self.reader.generator_index(self.indices[index])
        obj_id = self.reader.generator.object_id_of(i)
        return PairMeta(scene_id=0, im_id=i, obj_id=obj_id, ref_scene_id=0, ref_im_id=i)

    def object_models(self) -> dict[int, ObjectModel]:
        out = {}
        for obj_id in self.reader.generator.object_ids:
            obj = self.reader.generator.object(obj_id)
            out[obj_id] = ObjectModel(
                obj_id=obj_id,
                points=np.asarray(self.reader.model_points(obj_id), np.float64),
                diameter_m=obj.diameter_m,
                models_info=obj.models_info,
                mesh=obj.mesh,
            )
        return out


def open_toy(protocol, root, settings, options, metrics_mode):
    source = ToyEvalSource(ToyReader(root, settings=settings))
    return source, source.object_models()


TOY_PROTOCOL = EvalProtocol(
    name="toy",
    title="Toy dataset (registry test)",
    reference_rule="pair_list",
    metrics=("add_01d", "auc_adds"),
    include_reference_query=False,
    crop_ratio=1.2,
    crop_mode="train",
    layout="toy",
    bop_targets=False,
)


@pytest.fixture
def toy_registered(monkeypatch):
    """The toy reader, opener and protocol registered, each registry restored afterwards."""
    monkeypatch.setattr(reader_registry, "READERS", dict(reader_registry.READERS))
    monkeypatch.setattr(sources, "DATASET_OPENERS", dict(sources.DATASET_OPENERS))
    monkeypatch.setattr(protocols, "PROTOCOLS", dict(protocols.PROTOCOLS))
    register_reader("toy", ToyReader)
    register_dataset_opener("toy", open_toy)
    register_protocol(TOY_PROTOCOL)


@pytest.fixture
def toy_root(tmp_path):
    root = tmp_path / "toy"
    root.mkdir()
    (root / "pairs.json").write_text(json.dumps({"pairs": PAIR_IDS}))
    return root


def _generator_record(index: int, settings) -> dict:
    return SyntheticPairSource(DataConfig().synthetic, "heldout", settings=settings)[index]


def test_a_registered_reader_is_the_training_source_and_cuts_the_records_as_the_generator(
    toy_registered, toy_root
):
    cfg = DataConfig(source="toy", root=str(toy_root), **SMALL)
    source = open_source(cfg)
    assert isinstance(source, ToyReader) and len(source) == len(PAIR_IDS)
    record = source[1]
    validate_pair_record(record, crop_size=32, max_symmetries=64)
    want = _generator_record(PAIR_IDS[1], cfg)
    assert sorted(record) == sorted(want)
    for key, value in want.items():
        np.testing.assert_array_equal(record[key], value, err_msg=key)
    assert len(open_source(dataclasses.replace(cfg, max_pairs=2))) == 2


def test_the_shard_writer_reads_a_registered_reader(toy_registered, toy_root, tmp_path, capsys):
    from o2a_jax.cli import shards as shards_cli

    out = tmp_path / "shards"
    sets = [x for k, v in SMALL.items() for x in ("--set", f"{k}={v}")]
    argv = ["write", "--source", "toy", "--root", str(toy_root), "--out", str(out),
            "--num-shards", "1", "--progress-seconds", "0", *sets]  # fmt: skip
    assert shards_cli.main(argv) == 0
    assert "3 records" in capsys.readouterr().out
    written = ShardedPairSource(out)
    reader = ToyReader(toy_root, settings=DataConfig(**SMALL))
    assert len(written) == 3
    np.testing.assert_array_equal(written[2]["query_roc"], reader[2]["query_roc"])


def test_a_registered_protocol_and_opener_are_opened_and_evaluated_end_to_end(
    toy_registered, toy_root, tmp_path
):
    protocol = get_protocol("toy")
    settings = protocol.record_settings(crop_size=64)
    source, models = open_dataset_source(protocol, toy_root, settings=settings)
    assert isinstance(source, ToyEvalSource) and len(source) == 3
    assert [source.meta(i).im_id for i in range(3)] == PAIR_IDS
    np.testing.assert_array_equal(
        source[0].record["query_rgb"], _generator_record(PAIR_IDS[0], settings)["query_rgb"]
    )
    assert set(models) == set(source.reader.generator.object_ids)
    summary, saved = evaluate_folder("toy", toy_root, tmp_path / "eval")
    assert summary["num_pairs"] == summary["num_scored"] == 3, summary
    assert [row["im_id"] for row in saved["pairs"]] == PAIR_IDS
    mean = next(r for r in summary["table"]["summary"] if r["label"] == "mean")["values"]
    assert mean["ADD(S)-0.1d"] == 1.0  # the GT-ROC oracle solves every pair


def test_taken_names_and_a_layout_without_an_opener_are_refused(toy_registered, toy_root):
    with pytest.raises(ValueError, match="'bop': the name is taken"):
        register_reader("bop", ToyReader)
    with pytest.raises(ValueError, match="'shards': the name is taken"):
        register_reader("shards", ToyReader)
    with pytest.raises(ValueError, match="'toy': the name is taken"):
        register_dataset_opener("toy", open_toy)
    with pytest.raises(ValueError, match="'linemod': the name is taken"):
        register_protocol(dataclasses.replace(TOY_PROTOCOL, name="linemod"))
    register_protocol(dataclasses.replace(TOY_PROTOCOL, name="lost", layout="lost"))
    with pytest.raises(ValueError, match=r"layout 'lost' has no opener.*DATASET_OPENERS"):
        open_dataset_source(get_protocol("lost"), toy_root, settings=DataConfig(**SMALL))


def test_an_unregistered_source_name_is_a_config_error_listing_the_readers():
    with pytest.raises(ConfigError, match=r"source.*'bop', 'foundationpose', 'real275'"):
        DataConfig(source="toy", root="somewhere")
