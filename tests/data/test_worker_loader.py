"""ProcessPairLoader (batches built in grain worker processes): bitwise the PairLoader's batches
over shard files with skips and augmentation, the same state / restore contract in both
directions, worker errors raised in the main process naming the record, no worker left after
close() or after the main process is SIGKILLed; the picklers, the config keys.

Each worker start costs a few seconds here (a spawned interpreter importing grain, which imports
jax), so the tests start as few as they can."""

import json
import multiprocessing
import os
import pickle
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from helpers.records import CROP, NSYM, real_record, tiny_record
from helpers.reference_paths import TESTS
from helpers.sources import ListSource, broken_at

from o2a_jax.config import ConfigError
from o2a_jax.data.augment import Augmenter
from o2a_jax.data.config import AugmentConfig, DataConfig
from o2a_jax.data.loader import PairLoader, loader_from_config
from o2a_jax.data.record import PAIR_FIELDS
from o2a_jax.data.shards import ShardedPairSource, ShardReader, write_shards
from o2a_jax.data.skips import ANNOTATION_INVALID, SkipCounter
from o2a_jax.data.worker_loader import ProcessPairLoader, portable_error


def _grain_children():
    return [p for p in multiprocessing.active_children() if p.name.startswith("grain-")]


def _assert_same(got, want):
    assert got.keys() == want.keys()
    for name in PAIR_FIELDS:
        assert type(got[name]) is np.ndarray, name
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
        assert got[name].dtype == want[name].dtype, name


@pytest.fixture(scope="module")
def shard_source(tmp_path_factory):
    root = tmp_path_factory.mktemp("worker_shards")
    write_shards(ListSource([real_record(s) for s in range(10)]), root, 3, crop_size=CROP,
                 max_symmetries=NSYM)  # fmt: skip
    return ListSource(ShardedPairSource(root), bad={4}, skips=SkipCounter({"indexed_away": 1}))


def _kw(**extra):
    aug = Augmenter(AugmentConfig(enabled=True, brightness=0.3, ref_mask_noise_prob=0.5))
    return dict(global_batch_size=4, seed=3, augment=aug, num_epochs=3, **extra)


def test_workers_yield_the_thread_loaders_batches_bitwise_and_states_cross_over(shard_source):
    """10 pairs (one skipped and replaced), batch 4, 2 batches per epoch, 3 epochs, augmented;
    a state taken from the worker loader restores a thread loader and vice versa; close() ends
    the workers while their buffers are full."""
    with PairLoader(shard_source, prefetch=0, **_kw()) as threads:
        want = list(threads)
        want_skips = threads.skips
    assert len(want) == 6 and want_skips == {ANNOTATION_INVALID: 3}

    loader = ProcessPairLoader(shard_source, worker_processes=2, prefetch=2, **_kw())
    got = [next(loader) for _ in range(3)]
    state = json.loads(json.dumps(loader.state()))
    assert state["epoch"] == 1 and state["batch"] == 1 and len(_grain_children()) == 2
    threading.Event().wait(0.5)  # the workers fill their buffers
    loader.close()
    assert _grain_children() == []
    for g, w in zip(got, want[:3], strict=True):
        _assert_same(g, w)

    with PairLoader(shard_source, prefetch=0, **_kw()) as resumed:
        resumed.restore(state)
        for w in want[3:]:
            _assert_same(next(resumed), w)

    with PairLoader(shard_source, prefetch=0, **_kw()) as first:
        next(first)
        thread_state = first.state()
    with ProcessPairLoader(shard_source, worker_processes=2, prefetch=1, **_kw()) as workers:
        workers.restore(thread_state)
        rest = list(workers)
        assert workers.skips == want_skips
        assert "while indexing the source skipped 1 entries" in workers.skip_summary()
    assert len(rest) == 5
    for g, w in zip(rest, want[1:], strict=True):
        _assert_same(g, w)
    assert _grain_children() == []


def test_a_worker_error_is_raised_here_with_the_record_named_and_the_workers_end():
    loader = ProcessPairLoader(
        broken_at(12, broken=6), global_batch_size=4, shuffle=False, worker_processes=2
    )
    assert next(loader)["obj_id"].tolist() == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="record 6 of broken.o2ashard: payload truncated") as err:
        next(loader)
    assert "PairLoader: source index 6 (epoch 0, position 6)" in "".join(err.value.__notes__)
    loader.close()
    assert _grain_children() == []


_KILLED_CHILD = """
import sys, time
sys.path.insert(0, {tests!r})
from helpers.sources import broken_at
from o2a_jax.data.worker_loader import ProcessPairLoader
if __name__ == "__main__":
    loader = ProcessPairLoader(broken_at(40, broken=-1), global_batch_size=2, worker_processes=1)
    next(loader)
    import multiprocessing
    print(" ".join(str(p.pid) for p in multiprocessing.active_children()), flush=True)
    time.sleep(600)
"""


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] not in "ZX"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc (Linux only)")
def test_workers_exit_when_the_main_process_is_sigkilled(tmp_path):
    script = tmp_path / "child.py"
    script.write_text(_KILLED_CHILD.format(tests=str(TESTS)))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert pids and all(_alive(p) for p in pids)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    deadline = time.monotonic() + 20
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [p for p in pids if _alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"worker processes {left} outlived their SIGKILLed parent"


# ------------------------------------------------------------------ no worker processes started
def test_shard_readers_travel_by_path_and_unknown_reader_state_is_refused(shard_source):
    reader = shard_source.records.shards[0]
    sent = pickle.dumps(reader)
    copy = pickle.loads(sent)
    assert copy.path == reader.path and len(sent) < 512 < reader.path.stat().st_size  # the path
    _assert_same(copy[1], reader[1])
    counter = pickle.loads(pickle.dumps(SkipCounter({"a": 2})))
    assert counter.as_dict() == {"a": 2}
    odd = ShardReader(reader.path)
    odd.sidecar = object()
    with pytest.raises(TypeError, match=r"ShardReader state \['sidecar'\]"):
        pickle.dumps(odd)


class _TwoArgError(Exception):
    def __init__(self, path, line):
        super().__init__(f"{path}:{line}: bad")


def test_an_error_that_cannot_be_pickled_travels_as_its_type_and_message():
    err = _TwoArgError("a.json", 3)
    err.add_note("PairLoader: source index 3 (epoch 0, position 5)")
    sent = portable_error(err)
    assert type(sent) is RuntimeError
    note = "PairLoader: source index 3 (epoch 0, position 5)"
    assert str(sent) == f"_TwoArgError: a.json:3: bad\n{note}"
    plain = ValueError("x")
    assert portable_error(plain) is plain


def test_a_source_that_cannot_be_pickled_is_refused_by_name():
    class Locked(ListSource):
        pass

    source = Locked([tiny_record(i) for i in range(4)])
    source.lock = threading.Lock()
    with pytest.raises(TypeError, match="the source Locked .* cannot be sent to worker processes"):
        ProcessPairLoader(source, global_batch_size=2, worker_processes=1)


def test_config_keys_choose_the_loader():
    source = ListSource([tiny_record(i) for i in range(8)])
    cfg = DataConfig(worker_processes=2, prefetch=1)
    loader = loader_from_config(cfg, source, global_batch_size=4)
    assert type(loader) is ProcessPairLoader and loader.worker_processes == 2
    assert loader.prefetch == 1 and _grain_children() == []  # workers start at the first batch
    loader.close()
    threads = loader_from_config(DataConfig(workers=3), source, global_batch_size=4)
    assert type(threads) is PairLoader and threads.workers == 3
    threads.close()
    with pytest.raises(ConfigError, match="DataConfig.workers: 2, expected 1 when worker_proc"):
        DataConfig(workers=2, worker_processes=1)
    with pytest.raises(ConfigError, match="DataConfig.worker_processes: -1"):
        DataConfig(worker_processes=-1)


def test_batch_slots_are_reused_copied_out_exactly_and_a_full_ring_waits_or_stops():
    """Two slots: the third put waits until the first batch is copied out and then reuses
    its segment; a put waiting when the reader closes raises LoaderClosing."""
    from o2a_jax.data.batch_slots import LoaderClosing, SlotReader, SlotWriter

    batches = [{"a": np.full((2, 3), i, np.float32), "b": np.arange(5) * i} for i in range(4)]
    writer, reader = SlotWriter(2), SlotReader()
    refs = [writer.put(batches[0]), writer.put(batches[1])]
    done = []
    third = threading.Thread(target=lambda: done.append(writer.put(batches[2])))
    third.start()
    third.join(0.3)
    assert third.is_alive() and not done  # both slots hold batches not yet copied out
    got = reader.take(refs[0])
    third.join(5)
    assert done and done[0].segment == refs[0].segment  # the freed slot, reused
    for want, ref in ((batches[0], None), (batches[1], refs[1]), (batches[2], done[0])):
        out = got if ref is None else reader.take(ref)
        for name in want:
            assert out[name].dtype == want[name].dtype
            np.testing.assert_array_equal(out[name], want[name])
    writer.put(batches[3])
    writer.put(batches[3])  # ring full again
    errors = []

    def blocked():
        try:
            writer.put(batches[3])
        except LoaderClosing as err:
            errors.append(err)

    fourth = threading.Thread(target=blocked)
    fourth.start()
    reader.closing()
    fourth.join(5)
    assert not fourth.is_alive() and len(errors) == 1
    reader.close()
