"""The training loop's parts: device prefetch queue, metric window and skip guard, stop rules."""

from __future__ import annotations

import os
import signal

import jax.numpy as jnp
import numpy as np
import pytest

from o2a_jax.train import sharding, stop_signals
from o2a_jax.train.device_prefetch import DevicePrefetch
from o2a_jax.train.metric_window import MetricWindow, TrainingDiverged
from o2a_jax.train.stop_signals import AGREE_SECONDS, StopSignals, agreement_interval


class _CountingLoader:
    """Batches {"x": (8, 2) filled with the batch number}; state = the next batch number."""

    def __init__(self):
        self.next_batch = 0

    def __iter__(self):
        return self

    def __next__(self):
        batch = {"x": np.full((8, 2), self.next_batch, np.float32)}
        self.next_batch += 1
        return batch

    def state(self):
        return {"batch": self.next_batch}


def test_prefetch_keeps_depth_batches_placed_and_each_carries_the_state_after_it():
    loader, mesh = _CountingLoader(), sharding.make_mesh()
    feed = DevicePrefetch(loader, loader.state, mesh, depth=3, limit=5)
    feed.fill()
    assert len(feed) == 3 and loader.next_batch == 3  # three taken ahead
    batch, state = feed.pop()
    assert batch["x"].sharding.is_equivalent_to(sharding.batch_sharding(mesh), 2)
    # the checkpoint of the step that consumed batch 0 must resume at batch 1, not at 3
    assert float(batch["x"][0, 0]) == 0 and state == {"batch": 1}
    feed.fill()
    assert len(feed) == 3 and loader.next_batch == 4
    got = [feed.pop() for _ in range(4)]
    assert [float(b["x"][0, 0]) for b, _ in got] == [1, 2, 3, 4]
    assert [s["batch"] for _, s in got] == [2, 3, 4, 5]
    assert loader.next_batch == 5  # never read past the limit
    with pytest.raises(RuntimeError, match="no batch left"):
        feed.pop()


def test_prefetch_refuses_a_depth_below_one():
    loader = _CountingLoader()
    with pytest.raises(ValueError, match="depth: 0, expected >= 1"):
        DevicePrefetch(loader, loader.state, sharding.make_mesh(), depth=0, limit=1)


def _metrics(loss, skipped, consecutive):
    return {
        "loss": jnp.float32(loss),
        "grad_norm": jnp.float32(2 * loss),
        "skipped": jnp.float32(skipped),
        "consecutive_skips": jnp.float32(consecutive),
    }


def test_window_means_count_applied_steps_and_skips():
    window = MetricWindow(max_consecutive_skips=3)
    for step, (loss, skipped, consecutive) in enumerate(
        [(1.0, 0, 0), (np.nan, 1, 1), (3.0, 0, 0), (5.0, 0, 0)], start=1
    ):
        window.append(step, _metrics(loss, skipped, consecutive))
    with pytest.raises(RuntimeError, match="read"):
        window.means()
    window.read()
    means = window.means()
    assert means["loss"] == pytest.approx(3.0) and means["grad_norm"] == pytest.approx(6.0)
    assert means["skipped"] == 1.0 and means["consecutive_skips"] == 0.0
    assert len(window) == 4
    window.clear()
    assert len(window) == 0 and window.means() == {}


def test_skip_guard_names_the_first_step_that_reached_the_limit():
    window = MetricWindow(max_consecutive_skips=2)
    rows = [(0.5, 0, 0), (np.nan, 1, 1), (np.nan, 1, 2), (np.nan, 1, 3)]
    for step, row in enumerate(rows, start=11):
        window.append(step, _metrics(*row))
    with pytest.raises(TrainingDiverged, match=r"step 13: 2 consecutive updates .*=2\)"):
        window.read()


def test_window_read_is_one_fetch_of_the_unread_steps(monkeypatch):
    from o2a_jax.train import host_reads

    calls = []
    real = host_reads.fetch
    monkeypatch.setattr(host_reads, "fetch", lambda tree: calls.append(len(tree)) or real(tree))
    window = MetricWindow(max_consecutive_skips=5)
    for step in (1, 2, 3):
        window.append(step, _metrics(1.0, 0, 0))
    window.read()
    window.append(4, _metrics(2.0, 0, 0))
    window.read()
    window.read()  # nothing new: no read
    assert calls == [3, 1]
    assert window.means()["loss"] == pytest.approx(1.25)


@pytest.mark.parametrize(
    "seconds_per_step, steps",
    [(0.01, 500), (0.2, 25), (1.0, 5), (4.9, 1), (30.0, 1), (0.0, 1), (float("nan"), 1)],
)
def test_agreement_interval_is_about_five_seconds_of_steps(seconds_per_step, steps):
    assert AGREE_SECONDS == 5.0
    assert agreement_interval(seconds_per_step) == steps


def test_one_process_acts_on_sigterm_at_the_next_step_without_a_collective():
    before = signal.getsignal(signal.SIGTERM)
    stop = StopSignals(max_seconds=0.0, run_ahead=2)
    try:
        assert signal.getsignal(signal.SIGTERM) != before  # installed on construction
        stop.start(0)
        assert stop.check(1, sync_step=False) is None
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.check(2, sync_step=False) == "SIGTERM"
    finally:
        stop.restore()
    assert signal.getsignal(signal.SIGTERM) == before


def test_one_process_stops_when_the_budget_is_spent():
    stop = StopSignals(max_seconds=1e-6, run_ahead=2)
    try:
        stop.start(0)
        while stop.check(1, sync_step=False) is None:
            pass
        assert stop.check(1, sync_step=False) == "time budget 1e-06 s spent"
    finally:
        stop.restore()


def test_processes_agree_at_sync_steps_and_every_five_seconds_of_the_slowest(monkeypatch):
    # two processes, the other one at 1 s per step (host time = steps): agreements at step 1
    # (the first), then gaps that at most double (2, 4) until the 5 s rule, at every sync
    # (log / checkpoint) step (7), and a SIGTERM the other process got after step 8 is acted
    # on at the next agreement (12), by both at once
    import jax
    from jax.experimental import multihost_utils

    other = {"sigterm": 0.0}
    gathered_at = []

    def allgather(local):
        gathered_at.append(current[0])
        gap = current[0] - gathered_at[-2] if len(gathered_at) > 1 else 1.0
        return np.stack([local, np.asarray([other["sigterm"], 0.0, gap], np.float32)])

    monkeypatch.setattr(jax, "process_count", lambda: 2)
    monkeypatch.setattr(multihost_utils, "process_allgather", allgather)
    current = [0]
    stop = StopSignals(max_seconds=0.0, run_ahead=0)
    try:
        stop.start(0)
        reasons = {}
        for step in range(1, 13):
            current[0] = step
            other["sigterm"] = 1.0 if step > 8 else 0.0
            reasons[step] = stop.check(step, sync_step=step == 7)
    finally:
        stop.restore()
    assert gathered_at == [1, 3, 7, 12]
    assert [s for s, r in reasons.items() if r] == [12] and reasons[12] == "SIGTERM"


@pytest.mark.parametrize("step_seconds, run_ahead", [(2.0, 2), (0.3, 2), (1.0, 4), (9.0, 1)])
def test_agreement_gaps_stay_bounded_when_the_first_steps_time_as_zero(
    monkeypatch, step_seconds, run_ahead
):
    # both processes' hosts run `run_ahead` steps ahead of a slow device: the first steps take
    # ~0 s of host time (dispatch only), later ones wait for the device, so the host clock
    # after step k reads max(k - run_ahead, 0) x step time. Every gap between agreements (the
    # longest a SIGTERM waits before the processes agree) stays within the docstring's bound
    # max(AGREE_SECONDS, 2 x run_ahead x step time); a log step every 500 steps does not help
    import jax
    from jax.experimental import multihost_utils

    step = [0]
    gathered_at = []

    def allgather(local):
        gathered_at.append(step[0])
        return np.stack([local, local])

    monkeypatch.setattr(jax, "process_count", lambda: 2)
    monkeypatch.setattr(multihost_utils, "process_allgather", allgather)
    monkeypatch.setattr(
        stop_signals.time, "perf_counter", lambda: clock_at(step[0], run_ahead, step_seconds)
    )
    stop = StopSignals(max_seconds=0.0, run_ahead=run_ahead)
    try:
        stop.start(0)
        for step[0] in range(1, 400):
            stop.check(step[0], sync_step=step[0] % 500 == 0)
    finally:
        stop.restore()
    times = np.asarray([clock_at(k, run_ahead, step_seconds) for k in gathered_at])
    wall = np.diff(times)
    bound = max(AGREE_SECONDS, 2 * run_ahead * step_seconds) + 1e-2
    assert gathered_at[0] == 1 and len(gathered_at) > 10
    assert max(wall) <= bound, (gathered_at[:12], wall[:12])
    assert max(wall) >= min(AGREE_SECONDS, step_seconds) / 2  # agreements are not every step


def clock_at(k: int, run_ahead: int, step_seconds: float) -> float:
    """Host seconds after step k when it waits for step k - run_ahead (plus 0.1 ms a step)."""
    return max(k - run_ahead, 0) * step_seconds + 1e-4 * k
