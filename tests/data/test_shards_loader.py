"""Shard files (write -> read round trip, versioning, CLI) and the PairLoader (multi-process
slicing, exact resume, counted deterministic skip replacement)."""

import json
import struct

import numpy as np
import pytest
from helpers.dataset_folders import write_bop
from helpers.records import CROP, NSYM, real_record, tiny_record
from helpers.sources import ListSource

from o2a_jax.cli import shards as shards_cli
from o2a_jax.data import shards
from o2a_jax.data.augment import Augmenter
from o2a_jax.data.config import AugmentConfig
from o2a_jax.data.loader import PairLoader
from o2a_jax.data.record import PAIR_FIELDS, validate_pair_record
from o2a_jax.data.shards import ShardedPairSource, ShardFormatError, ShardReader, ShardWriter
from o2a_jax.data.skips import ANNOTATION_INVALID


def test_shard_round_trip_is_exact_for_png(tmp_path):
    records = [real_record(s) for s in range(3)]
    path = tmp_path / "a.o2ashard"
    with ShardWriter(path, crop_size=CROP, max_symmetries=NSYM) as writer:
        for r in records:
            writer.add(r)
    reader = ShardReader(path)
    assert len(reader) == 3
    for want, got in zip(records, (reader[i] for i in range(3)), strict=True):
        validate_pair_record(got, crop_size=CROP, max_symmetries=NSYM)
        for name in PAIR_FIELDS:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def test_shard_jpeg_rgb_is_close_and_other_fields_exact(tmp_path):
    record = real_record(5)
    path = tmp_path / "j.o2ashard"
    with ShardWriter(path, crop_size=CROP, max_symmetries=NSYM, rgb_codec="jpeg") as writer:
        writer.add(record)
    got = ShardReader(path)[0]
    assert np.abs(got["query_rgb"] - record["query_rgb"]).mean() < 0.08
    np.testing.assert_array_equal(got["query_roc"], record["query_roc"])


def test_shard_of_another_version_raises_naming_path_and_versions(tmp_path):
    path = tmp_path / "old.o2ashard"
    with ShardWriter(path, crop_size=CROP, max_symmetries=NSYM) as writer:
        writer.add(real_record(1))
    data = bytearray(path.read_bytes())
    data[8:12] = struct.pack("<I", shards.FORMAT_VERSION + 1)
    path.write_bytes(bytes(data))
    with pytest.raises(ShardFormatError) as err:
        ShardReader(path)
    msg = str(err.value)
    assert str(path) in msg and f"version {shards.FORMAT_VERSION + 1}" in msg
    assert f"version {shards.FORMAT_VERSION}" in msg
    (tmp_path / "junk.o2ashard").write_bytes(b"hello world" * 10)
    with pytest.raises(ShardFormatError, match="junk.o2ashard.*bad magic"):
        ShardReader(tmp_path / "junk.o2ashard")


def test_masked_map_decode_is_bitwise_for_every_float32_and_checks_its_length():
    """The byte planes joined by shifts give back every bit pattern: NaN payloads, +-inf, -0,
    subnormals, random words; a payload of the wrong length is refused."""
    import zlib

    from o2a_jax.data.shards.format import decode_masked_f32z

    rng = np.random.default_rng(0)
    words = rng.integers(0, 2**32, 999, dtype=np.uint64).astype("<u4")
    words[:6] = [0x7FC00001, 0xFF800000, 0x7F800000, 0x80000000, 0x00000001, 0x807FFFFF]
    planes = words.view(np.uint8).reshape(-1, 4).T  # byte j of every value, as the writer does
    payload = zlib.compress(np.ascontiguousarray(planes).tobytes(), 1)
    got = decode_masked_f32z(payload, len(words))
    assert got.dtype == np.dtype("<f4")
    np.testing.assert_array_equal(got.view("<u4"), words)
    with pytest.raises(ShardFormatError, match="3996 bytes for 1000 values"):
        decode_masked_f32z(payload, 1000)


def test_shard_rejects_nonzero_points_outside_mask(tmp_path):
    record = dict(real_record(2))
    points = record["query_points"].copy()
    points[~record["query_mask"]] = 1.0
    record["query_points"] = points
    with ShardWriter(tmp_path / "x.o2ashard", crop_size=CROP, max_symmetries=NSYM) as writer:
        with pytest.raises(ValueError, match="query_points"):
            writer.add(record)


def test_write_shards_counts_skips_and_keeps_order(tmp_path):
    records = [real_record(s) for s in range(5)]
    manifest = shards.write_shards(
        ListSource(records, bad={2}), tmp_path, 2, crop_size=CROP, max_symmetries=NSYM
    )
    assert manifest["records"] == 4 and manifest["skips"] == {ANNOTATION_INVALID: 1}
    assert [s["records"] for s in manifest["shards"]] == [2, 2]
    source = ShardedPairSource(tmp_path)
    assert [int(source[i]["obj_id"]) for i in range(len(source))] == [0, 1, 3, 4]
    assert json.loads((tmp_path / "pairs.manifest.json").read_text())["records"] == 4


def test_shards_of_two_sources_share_a_folder_and_never_overwrite(tmp_path):
    first = [real_record(s) for s in range(3)]
    second = [real_record(s) for s in range(10, 12)]
    kw = dict(crop_size=CROP, max_symmetries=NSYM)
    shards.write_shards(ListSource(first), tmp_path, 2, prefix="oo3d", **kw)
    shards.write_shards(ListSource(second), tmp_path, 1, prefix="gso", **kw)
    with pytest.raises(shards.ShardFormatError, match="prefix 'gso' exist already"):
        shards.write_shards(ListSource(second), tmp_path, 1, prefix="gso", **kw)
    source = ShardedPairSource(tmp_path)
    assert source.counts == {"gso": 2, "oo3d": 3}  # file-name order
    assert sorted(int(source[i]["obj_id"]) for i in range(len(source))) == [0, 1, 2, 10, 11]
    assert shards.shard_prefix(tmp_path / shards.shard_name(1, 2, "obj-a-b")) == "obj-a-b"


def test_shards_cli_writes_a_bop_reader(tmp_path):
    root = write_bop(tmp_path / "lm")
    out = tmp_path / "shards"
    sets = ["crop_size=16", "max_symmetries=64", "roc_rule=clip", "min_query_pixels=10"]
    argv = ["write", "--source", "bop", "--root", str(root), "--split", "test"]
    argv += ["--out", str(out), "--num-shards", "2", "--max-pairs", "5"]
    argv += [a for s in sets for a in ("--set", s)]
    assert shards_cli.main(argv) == 0
    source = ShardedPairSource(out)
    assert len(source) == 5 and source.crop_size == 16
    manifest = json.loads((out / "bop-lm.manifest.json").read_text())
    assert manifest["metadata"]["data_config"]["source"] == "bop"
    assert source.counts == {"bop-lm": 5}
    assert shards_cli.main(argv) == 2  # the same prefix again: refused, nothing overwritten


# ------------------------------------------------------------------------------ loader
def _ids(batch):
    return batch["obj_id"].tolist()


def test_two_processes_four_devices_cover_every_pair_once_per_epoch():
    source = ListSource([tiny_record(i) for i in range(42)])
    seen = {0: [], 1: []}
    for p in (0, 1):
        with PairLoader(source, global_batch_size=8, process_index=p, process_count=2, seed=7,
                        num_epochs=1, prefetch=2) as loader:  # fmt: skip
            for batch in loader:
                assert batch["obj_id"].shape == (4,)
                devices = np.split(batch["obj_id"], 4)  # the step's local-device split
                seen[p].extend(int(d[0]) for d in devices)
    assert not set(seen[0]) & set(seen[1])
    everything = seen[0] + seen[1]
    assert len(everything) == len(set(everything)) == 40  # 42 pairs, 5 global batches of 8
    perm = np.random.default_rng([7, 0]).permutation(42)
    assert set(everything) == set(perm[:40].tolist())


def _loader(source, **kw):
    aug = Augmenter(AugmentConfig(enabled=True, brightness=0.3, ref_mask_noise_prob=0.5))
    defaults = dict(global_batch_size=4, seed=3, prefetch=2, augment=aug, workers=2)
    return PairLoader(source, **{**defaults, **kw})


def test_resume_after_k_batches_yields_the_same_next_batch_bitwise():
    records = [real_record(s) for s in range(10)]
    source = ListSource(records, bad={4})
    with _loader(source) as full:
        reference = [next(full) for _ in range(7)]  # crosses the epoch boundary (2 per epoch)
    for k in (1, 3, 5):
        with _loader(source) as first:
            for _ in range(k):
                next(first)
            state = json.loads(json.dumps(first.state()))
        with _loader(source, prefetch=0, workers=1) as resumed:
            resumed.restore(state)
            for want in reference[k:]:
                got = next(resumed)
                for name in PAIR_FIELDS:
                    np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def test_skipped_samples_are_replaced_and_counted():
    source = ListSource([tiny_record(i) for i in range(12)], bad={3, 7})
    with PairLoader(source, global_batch_size=4, shuffle=False, prefetch=0, num_epochs=1) as ld:
        batches = [_ids(b) for b in ld]
        assert batches == [[0, 1, 2, 4], [4, 5, 6, 8], [8, 9, 10, 11]]
        assert ld.skips == {ANNOTATION_INVALID: 2}
        assert "skipped 2 samples" in ld.skip_summary()


def test_restore_rejects_a_different_order():
    source = ListSource([tiny_record(i) for i in range(8)])
    with PairLoader(source, global_batch_size=4, seed=1, prefetch=0) as a:
        state = a.state()
    with PairLoader(source, global_batch_size=4, seed=2, prefetch=0) as b:
        with pytest.raises(ValueError, match="seed"):
            b.restore(state)


def test_epochs_reshuffle_and_settings_are_validated():
    source = ListSource([tiny_record(i) for i in range(8)])
    with PairLoader(source, global_batch_size=8, seed=0, prefetch=1, num_epochs=2) as ld:
        epochs = [_ids(b) for b in ld]
    assert sorted(epochs[0]) == sorted(epochs[1]) == list(range(8)) and epochs[0] != epochs[1]
    with PairLoader(source, global_batch_size=3, shuffle=False, drop_remainder=False,
                    prefetch=0, num_epochs=1) as ld:  # fmt: skip
        assert [_ids(b) for b in ld] == [[0, 1, 2], [3, 4, 5], [6, 7]]
    with pytest.raises(ValueError, match="divisible"):
        PairLoader(source, global_batch_size=6, process_count=4)
    with pytest.raises(ValueError, match="fewer than"):
        PairLoader(source, global_batch_size=16)


def test_close_does_not_hang_when_the_prefetch_queue_is_full_at_the_end():
    """Regression: the producer's end-of-epoch marker used a blocking put, so close() hung when
    the consumer stopped reading with the queue full (train.py hung after its last step)."""
    import threading

    loader = PairLoader(
        ListSource([tiny_record(i) for i in range(6)]),
        global_batch_size=1, seed=0, prefetch=1, num_epochs=1,
    )  # fmt: skip
    next(loader)
    threading.Event().wait(0.5)  # the producer fills the queue and reaches the epoch's end
    closer = threading.Thread(target=loader.close, daemon=True)
    closer.start()
    closer.join(10.0)
    assert not closer.is_alive(), "PairLoader.close() hung with a full prefetch queue"
