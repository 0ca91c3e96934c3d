"""The training loop never waits on the devices per step.

Two behaviours of `train` on the tiny config with stand-in models: (1) its device->host reads
go through `host_reads.fetch` and happen at log and checkpoint steps only (plus one read of
the start step and one of the final step); (2) with a slow step the host dispatches step
n + 1 before step n has finished. (`jax.transfer_guard_device_to_host` does not fire for CPU
arrays, so reads are counted by spies on fetch, jax.device_get and the jax.Array conversions
to host values; and XLA:CPU runs a program holding a host callback synchronously, so the slow
step is real compute, a widened FakeOne2Any, not a sleeping callback.)
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from helpers.array_source import ArraySource
from helpers.fake_model import FakeOne2Any
from helpers.loop_spies import DispatchSpy, spy_reads

from configs.tiny import get_config
from o2a_jax.config import apply_overrides
from o2a_jax.train.loop import train


def _config(*overrides):
    base = ["data.prefetch=0", "train.warmup_steps=0", "train.async_checkpoint=false"]
    return apply_overrides(get_config(), base + list(overrides))


def test_host_reads_happen_at_log_and_checkpoint_steps_only(tmp_path, monkeypatch):
    # 10 steps, a log line every 4 and a checkpoint every 6: reads after steps 4, 6, 8, 10 only.
    # Covered: host_reads.fetch, jax.device_get and the jax.Array conversions in
    # loop_spies.CONVERSIONS from Python (transfer guards do not fire for CPU arrays); not
    # covered: reads made in C++ (orbax's copies of the state, inside Checkpointer.save)
    cfg = _config("train.steps=10", "train.log_every=4", "train.checkpoint_every=6")
    spy = DispatchSpy(monkeypatch)
    reads = spy_reads(monkeypatch, spy)
    summary = train(cfg, tmp_path / "run", source=ArraySource(cfg), model=FakeOne2Any())
    spy.finish()
    assert summary["final_step"] == 10 and spy.count == 10
    fetches = [step for step, label in reads if label == "fetch"]
    # the start step before any dispatch, then the windows at log / checkpoint steps, the end
    assert fetches == [0, 4, 6, 8, 10, 10]
    assert [step for step, label in reads if label == "host"] == [4, 8, 10]  # each line's lr
    # the saves (whose state copies orbax makes in C++, unseen by these spies), at checkpoint
    # steps only
    assert [step for step, label in reads if label == "save"] == [6, 10]
    assert [(step, label) for step, label in reads if label == "other"] == []
    logged = [line for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(logged) == 3


def _slow_stand_in(cfg, at_least: float = 0.1) -> FakeOne2Any:
    """A FakeOne2Any whose gradient on one batch of `cfg` takes >= `at_least` s on this host
    (the train step does more): its width doubles until it does, whatever the CPU's speed."""
    batch = ArraySource(cfg)[0]
    b = cfg.train.global_batch_size
    query = jnp.zeros((b, *np.shape(batch["query_rgb"])), jnp.float32)
    ref = jnp.zeros((b, *np.shape(batch["query_rgb"])[:-1], 7), jnp.float32)
    features = 16
    while True:
        model = FakeOne2Any(features=features)
        variables = model.init(jax.random.key(0), query, ref, train=False)

        def loss(params, variables=variables, model=model):
            out, _ = model.apply(
                {**variables, "params": params}, query, ref, train=True, mutable=["batch_stats"]
            )
            return out["pred_nocs"].sum()

        grad = jax.jit(jax.grad(loss))
        jax.block_until_ready(grad(variables["params"]))  # compile
        start = time.perf_counter()
        jax.block_until_ready(grad(variables["params"]))
        if time.perf_counter() - start >= at_least:
            return model
        features *= 2


def test_host_dispatches_the_next_step_before_the_current_one_ends(tmp_path, monkeypatch):
    # a stand-in widened until a step takes >= 0.1 s of device (CPU) work; no read happens
    # before the end (log and checkpoint at step 8), so only the run-ahead bound waits
    cfg = _config("train.steps=8", "train.log_every=8", "train.checkpoint_every=8")
    model = _slow_stand_in(cfg)
    spy = DispatchSpy(monkeypatch)
    train(cfg, tmp_path / "run", source=ArraySource(cfg), model=model)
    spy.finish()
    dispatched, ready = np.array(spy.dispatched), np.array(spy.ready)
    assert len(dispatched) == len(ready) == 8
    assert np.all(np.diff(ready) > 0)
    # steady state (steps 2..6): step n + 1 was dispatched while step n still ran (with a
    # per-step read it would be dispatched only after step n ended)
    for n in range(1, 6):
        assert dispatched[n + 1] < ready[n], (n, dispatched, ready)
