"""Query-latent sidecars without a model (o2a_jax.data.shards.latents): an independent float64
pooling "encoder" stands in for the VAE, so the format, the resume and the refusals are checked
in milliseconds. The VAE itself: tests/data/test_latents_model.py."""

import numpy as np
import pytest
from helpers.records import CROP, NSYM, real_record

from o2a_jax.config import ConfigError
from o2a_jax.data.config import AugmentConfig, DataConfig
from o2a_jax.data.loader import PairLoader
from o2a_jax.data.record import PAIR_FIELDS, QUERY_LATENT, stack_records
from o2a_jax.data.shards import ShardedPairSource, ShardReader, ShardWriter
from o2a_jax.data.shards import format as shard_format
from o2a_jax.data.shards.latents import (
    LATENTS_COMMAND,
    EncoderInfo,
    LatentSidecarError,
    check_latent_weights,
    partial_path,
    sidecar_path,
    write_query_latents,
)
from o2a_jax.data.source_factory import open_source

COUNTS = (5, 3)  # records per shard


def _pool_latent(crops: np.ndarray) -> np.ndarray:
    """(k, 24, 24, 3) -> (k, 3, 3, 4): 8x8 means of the channels and their sum, float64."""
    x = np.asarray(crops, np.float64).reshape(len(crops), 3, 8, 3, 8, 3).mean(axis=(2, 4))
    return np.concatenate([x, x.sum(-1, keepdims=True)], axis=-1)


class _Encoder:
    """The pooling encoder; raises after `fail_after` calls (a run killed part-way)."""

    def __init__(self, fail_after: int | None = None):
        self.calls, self.fail_after = 0, fail_after

    def __call__(self, crops):
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise KeyboardInterrupt("killed")
        self.calls += 1
        return _pool_latent(crops).astype(np.float32)


def _info(fingerprint="sha256:aaa", batch_size=2):
    return EncoderInfo(
        fingerprint=fingerprint,
        dtypes={"dtype": "float32", "activation_dtype": "float32"},
        latent_shape=lambda crop: (crop // 8, crop // 8, 4),
        batch_size=batch_size,
    )


def _write_shards(folder, seed=0):
    folder.mkdir()
    records = []
    for s, count in enumerate(COUNTS):
        path = folder / f"pairs-{s:05d}-of-00002.o2ashard"
        with ShardWriter(path, crop_size=CROP, max_symmetries=NSYM) as writer:
            for i in range(count):
                record = real_record(seed + 10 * s + i)
                writer.add(record)
                records.append(record)
    return records


def _readers(folder):
    return ShardedPairSource(folder).shards


@pytest.fixture
def shard_dir(tmp_path):
    folder = tmp_path / "shards"
    return folder, _write_shards(folder)


def test_latent_records_carry_the_stored_latent_and_no_query_rgb(shard_dir):
    folder, records = shard_dir
    summary = write_query_latents(_readers(folder), _Encoder(), _info())
    assert summary["written"] == 2 and summary["records_encoded"] == sum(COUNTS)
    source = ShardedPairSource(folder, query_input="latents")
    rgb = ShardedPairSource(folder)
    for i, record in enumerate(records):
        got = source[i]
        assert "query_rgb" not in got and set(got) == (set(PAIR_FIELDS) - {"query_rgb"}) | {
            QUERY_LATENT
        }
        np.testing.assert_allclose(
            got[QUERY_LATENT], _pool_latent(record["query_rgb"][None])[0], rtol=0, atol=1e-6
        )
        assert got[QUERY_LATENT].dtype == np.float32
        for name in PAIR_FIELDS:
            if name != "query_rgb":
                np.testing.assert_array_equal(got[name], rgb[i][name])
    batch = next(iter(PairLoader(source, global_batch_size=4, shuffle=False, prefetch=0)))
    assert batch[QUERY_LATENT].shape == (4, 3, 3, 4) and "query_rgb" not in batch


def test_the_latent_reader_never_decodes_the_query_png(shard_dir, monkeypatch):
    folder, _ = shard_dir
    write_query_latents(_readers(folder), _Encoder(), _info())
    decoded = []
    real = shard_format.cv2.imdecode
    monkeypatch.setattr(
        shard_format.cv2, "imdecode", lambda *a: decoded.append(1) or real(*a), raising=True
    )
    ShardReader(folder / "pairs-00000-of-00002.o2ashard")[0]
    assert len(decoded) == 2  # ref_rgb and query_rgb
    ShardReader(folder / "pairs-00000-of-00002.o2ashard", "latents")[0]
    assert len(decoded) == 3  # ref_rgb only


def test_an_interrupted_run_resumes_to_the_uninterrupted_result(shard_dir, tmp_path):
    folder, _ = shard_dir
    other = tmp_path / "again"
    _write_shards(other)  # the same records in a second folder: the uninterrupted run
    write_query_latents(_readers(other), _Encoder(), _info())

    with pytest.raises(KeyboardInterrupt):  # killed after 2 batches (4 records) of shard 0
        write_query_latents(_readers(folder), _Encoder(fail_after=2), _info())
    first = folder / "pairs-00000-of-00002.o2ashard"
    assert partial_path(first).exists() and not sidecar_path(first).exists()
    with pytest.raises(LatentSidecarError, match="partly written") as err:
        ShardedPairSource(folder, query_input="latents")
    assert LATENTS_COMMAND in str(err.value)
    with open(partial_path(first), "r+b") as f:  # a torn last row, as a kill mid-write leaves
        f.truncate(f.seek(0, 2) - 10)

    encoder = _Encoder()
    summary = write_query_latents(_readers(folder), encoder, _info())
    assert summary["records_encoded"] == sum(COUNTS) - 3  # rows 0-2 kept, the torn row 3 redone
    for s in range(2):
        name = f"pairs-{s:05d}-of-00002.o2ashard"
        assert sidecar_path(folder / name).read_bytes() == sidecar_path(other / name).read_bytes()
        assert not partial_path(folder / name).exists()
    assert write_query_latents(_readers(folder), _Encoder(fail_after=0), _info())["kept"] == 2


def test_other_weights_are_refused_for_partial_and_complete_sidecars(shard_dir):
    folder, _ = shard_dir
    with pytest.raises(KeyboardInterrupt):
        write_query_latents(_readers(folder), _Encoder(fail_after=1), _info("sha256:aaa"))
    with pytest.raises(LatentSidecarError, match=r"partial sidecar .*vae_fingerprint"):
        write_query_latents(_readers(folder), _Encoder(), _info("sha256:bbb"))
    write_query_latents(_readers(folder), _Encoder(), _info("sha256:aaa"))
    with pytest.raises(LatentSidecarError, match="refusing to overwrite"):
        write_query_latents(_readers(folder), _Encoder(), _info("sha256:bbb"))

    source = ShardedPairSource(folder, query_input="latents")
    dtypes = {"dtype": "float32", "activation_dtype": "float32"}
    check_latent_weights(source.sidecars, "sha256:aaa", dtypes)  # the run's own weights pass
    with pytest.raises(LatentSidecarError) as err:
        check_latent_weights(source.sidecars, "sha256:bbb", dtypes)
    assert "pairs-00000-of-00002.o2ashard.latents" in str(err.value)
    assert LATENTS_COMMAND in str(err.value)
    with pytest.raises(LatentSidecarError, match="activation_dtype"):
        check_latent_weights(source.sidecars, "sha256:aaa", {**dtypes, "activation_dtype": "bf16"})


def test_sidecars_of_one_source_written_with_other_weights_are_refused(shard_dir):
    folder, _ = shard_dir
    first, second = _readers(folder)
    write_query_latents([first], _Encoder(), _info("sha256:aaa"))
    write_query_latents([second], _Encoder(), _info("sha256:bbb"))
    with pytest.raises(LatentSidecarError) as err:
        ShardedPairSource(folder, query_input="latents")
    assert str(err.value).startswith(f"{sidecar_path(second.path)}: query latents written with")
    assert f"the VAE of {sidecar_path(first.path)} is sha256:aaa" in str(err.value)
    assert LATENTS_COMMAND in str(err.value)


def test_shards_without_sidecars_are_refused_with_the_command(shard_dir):
    folder, _ = shard_dir
    cfg = DataConfig(
        source="shards", root=str(folder), crop_size=CROP, max_symmetries=NSYM,
        query_input="latents",
    )  # fmt: skip
    with pytest.raises(LatentSidecarError) as err:
        open_source(cfg)
    message = str(err.value)
    assert "2 of 2 shards" in message and LATENTS_COMMAND in message
    assert "pairs-00001-of-00002.o2ashard" in message


def test_a_rewritten_shard_makes_its_sidecar_stale(shard_dir):
    folder, _ = shard_dir
    write_query_latents(_readers(folder), _Encoder(), _info())
    path = folder / "pairs-00001-of-00002.o2ashard"
    path.unlink()
    with ShardWriter(path, crop_size=CROP, max_symmetries=NSYM) as writer:
        for i in range(COUNTS[1]):
            writer.add(real_record(100 + i))
    with pytest.raises(LatentSidecarError, match="another version of pairs-00001"):
        ShardedPairSource(folder, query_input="latents")


def test_query_input_latents_needs_shards_and_no_augmentation(tmp_path):
    with pytest.raises(ConfigError, match="query_input"):
        DataConfig(source="synthetic", query_input="latents")
    with pytest.raises(ConfigError, match="augment.enabled"):
        DataConfig(
            source="shards", root=str(tmp_path), query_input="latents",
            augment=AugmentConfig(enabled=True),
        )  # fmt: skip
    with pytest.raises(ConfigError, match="query_input"):
        DataConfig(source="shards", root=str(tmp_path), query_input="latent")
    assert DataConfig(source="shards", root=str(tmp_path), query_input="latents").query_input


def test_rgb_and_latent_records_cannot_share_a_batch(shard_dir):
    folder, _ = shard_dir
    write_query_latents(_readers(folder), _Encoder(), _info())
    latent = ShardedPairSource(folder, query_input="latents")[0]
    rgb = ShardedPairSource(folder)[0]
    with pytest.raises(ValueError, match="query_latent"):
        stack_records([latent, rgb])
    assert list(stack_records([latent, latent])) == [
        QUERY_LATENT if n == "query_rgb" else n for n in PAIR_FIELDS
    ]


def test_worker_processes_read_the_latent_sidecars_as_the_thread_loader(shard_dir):
    """data.worker_processes with data.query_input='latents': a shard reader re-opened in a
    worker process re-opens its sidecar, so the workers' batches equal the thread loader's."""
    import pickle

    from o2a_jax.data.worker_loader import ProcessPairLoader

    folder, _ = shard_dir
    write_query_latents(_readers(folder), _Encoder(), _info())
    source = ShardedPairSource(folder, query_input="latents")
    copy = pickle.loads(pickle.dumps(source.shards[1]))
    assert copy.latents is not None and copy.latents.path == source.shards[1].latents.path
    np.testing.assert_array_equal(copy[2][QUERY_LATENT], source.shards[1][2][QUERY_LATENT])
    kw = dict(global_batch_size=4, seed=1, num_epochs=2)
    with PairLoader(source, prefetch=0, **kw) as threads:
        want = list(threads)
    with ProcessPairLoader(source, worker_processes=1, prefetch=1, **kw) as workers:
        got = list(workers)
    assert len(got) == len(want) == 4
    for g, w in zip(got, want, strict=True):
        assert set(g) == set(w) and QUERY_LATENT in g and "query_rgb" not in g
        for name in w:
            np.testing.assert_array_equal(g[name], w[name])
