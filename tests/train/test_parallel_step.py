"""The data-parallel step on 8 simulated devices vs a single-device full-batch reference.

The reference is written here with a Python loop over device groups (each group its own
BatchNorm batch statistics, as on one device of the data-parallel run), summing loss sums and
dividing by the total count. A gradient `pmean`-ed on top of shard_map's implicit sum would be
8x too large and fails these comparisons.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers.fake_model import FakeOne2Any, random_batch
from helpers.tree_asserts import assert_trees_close
from jax.sharding import PartitionSpec as P

from configs.tiny import get_config
from o2a_jax.config import apply_overrides
from o2a_jax.data.source_factory import open_source
from o2a_jax.models.inputs import model_inputs
from o2a_jax.run_config import TrainConfig
from o2a_jax.train import sharding
from o2a_jax.train.loop import TrainingDiverged, train
from o2a_jax.train.losses import roc_loss_terms
from o2a_jax.train.optim import make_optimizer
from o2a_jax.train.state import make_init_fn, state_shardings
from o2a_jax.train.step import device_gradients, make_train_step

SIZE, BATCH = 16, 8


@pytest.fixture(scope="module")
def mesh8():
    assert jax.device_count() == 8
    return sharding.make_mesh()


@pytest.fixture(scope="module")
def batch():
    return random_batch(11, batch=BATCH, size=SIZE, max_symmetries=4)


def _init(model, optimizer, seed=0, mesh=None, shard_optimizer_state=True):
    """Fresh TrainState on `mesh` (default all devices) in the step's layout (state_shardings)."""
    init = make_init_fn(model, optimizer, SIZE)
    mesh = sharding.make_mesh() if mesh is None else mesh
    shapes = jax.eval_shape(init, jax.random.PRNGKey(seed))
    out = jax.jit(init, out_shardings=state_shardings(shapes, mesh, shard_optimizer_state))
    return out(jax.random.PRNGKey(seed))


def _reference(model, params, batch_stats, batch, groups, normalization="global"):
    """Single-device loss, grads and mean running stats of `groups` equal row groups
    ("global": total sum / total count; "official": the mean of the groups' own means)."""

    def loss(p):
        sums, counts, stats = [], [], []
        n = BATCH // groups
        for g in range(groups):
            micro = {k: jnp.asarray(v[g * n : (g + 1) * n]) for k, v in batch.items()}
            out, upd = model.apply(
                {"params": p, "batch_stats": batch_stats},
                *model_inputs(micro),
                train=True,
                mutable=["batch_stats"],
            )
            s, c, _ = roc_loss_terms(out["pred_nocs"], micro)
            sums.append(s)
            counts.append(c)
            stats.append(upd["batch_stats"])
        mean_stats = jax.tree.map(lambda *xs: sum(xs) / len(xs), *stats)
        if normalization == "official":
            return sum(s / c for s, c in zip(sums, counts, strict=True)) / groups, mean_stats
        return sum(sums) / sum(counts), mean_stats

    (value, stats), grads = jax.value_and_grad(loss, has_aux=True)(params)
    return value, grads, stats


def _dp_gradients(model, mesh, state, batch, accumulation_steps=1, normalization="global"):
    cfg = TrainConfig(accumulation_steps=accumulation_steps, loss_normalization=normalization)
    fn = functools.partial(device_gradients, model=model, train_cfg=cfg)

    def per_device(s, b, r):
        loss, grads, stats, _ = fn(s, b, r)
        return (loss, grads), stats

    wrapped = jax.shard_map(
        per_device, mesh=mesh, in_specs=(P(), P("data"), P()), out_specs=(P(), P())
    )
    gbatch = sharding.host_to_global(batch, mesh)
    return jax.jit(wrapped)(state, gbatch, jax.random.PRNGKey(0))


def _without_vae(tree):
    return {k: v for k, v in tree.items() if k != "vae"}


def test_dp_gradient_equals_single_device_gradient_per_device_bn(mesh8, batch):
    model = FakeOne2Any()
    state = _init(model, optax.sgd(0.1))
    (loss, grads), stats = _dp_gradients(model, mesh8, state, batch)
    ref_loss, ref_grads, ref_stats = _reference(model, state.params, state.batch_stats, batch, 8)
    assert float(loss) == pytest.approx(float(ref_loss), rel=1e-5)
    assert_trees_close(_without_vae(grads), _without_vae(ref_grads))
    assert all(np.all(np.asarray(x) == 0) for x in jax.tree.leaves(grads["vae"]))
    assert_trees_close(stats, ref_stats)


def test_official_loss_normalization_is_the_mean_of_per_device_means(mesh8, batch):
    """train.loss_normalization="official": DDP's per-GPU mean losses, averaged; its gradient
    is that objective's (and differs from the global mean where pixel counts differ)."""
    model = FakeOne2Any()
    state = _init(model, optax.sgd(0.1))
    (loss, grads), _ = _dp_gradients(model, mesh8, state, batch, normalization="official")
    ref = _reference(model, state.params, state.batch_stats, batch, 8, "official")
    glob = _reference(model, state.params, state.batch_stats, batch, 8)
    assert float(loss) == pytest.approx(float(ref[0]), rel=1e-5)
    assert abs(float(ref[0]) - float(glob[0])) > 1e-4 * abs(float(glob[0]))
    assert_trees_close(_without_vae(grads), _without_vae(ref[1]))


def test_dp_gradient_with_global_bn_equals_plain_full_batch_gradient(mesh8, batch):
    model = FakeOne2Any(bn_axis_name=sharding.DATA_AXIS)
    state = _init(FakeOne2Any(), optax.sgd(0.1))
    (loss, grads), stats = _dp_gradients(model, mesh8, state, batch)
    ref_loss, ref_grads, ref_stats = _reference(
        FakeOne2Any(), state.params, state.batch_stats, batch, 1
    )
    assert float(loss) == pytest.approx(float(ref_loss), rel=1e-5)
    assert_trees_close(_without_vae(grads), _without_vae(ref_grads))
    assert_trees_close(stats, ref_stats)


def test_accumulated_micro_batches_give_the_full_batch_gradient(batch):
    mesh4 = sharding.make_mesh(jax.devices()[:4])  # 2 rows per device, 2 micro-batches of 1
    model = FakeOne2Any()
    state = _init(model, optax.sgd(0.1), mesh=mesh4)
    (loss, grads), _ = _dp_gradients(model, mesh4, state, batch, accumulation_steps=2)
    ref_loss, ref_grads, _ = _reference(model, state.params, state.batch_stats, batch, 8)
    assert float(loss) == pytest.approx(float(ref_loss), rel=1e-5)
    assert_trees_close(_without_vae(grads), _without_vae(ref_grads))


def test_one_sgd_step_matches_and_running_stats_are_identical_on_every_replica(mesh8, batch):
    model = FakeOne2Any()
    sgd = optax.sgd(0.5)
    state = _init(model, sgd)
    _, ref_grads, ref_stats = _reference(model, state.params, state.batch_stats, batch, 8)
    want = jax.tree.map(lambda p, g: p - 0.5 * g, state.params, ref_grads)
    want["vae"] = state.params["vae"]
    step = make_train_step(
        model=model, optimizer=sgd, train_cfg=TrainConfig(), mesh=mesh8, donate=False
    )
    new, metrics = step(state, sharding.host_to_global(batch, mesh8), jax.random.PRNGKey(0))
    assert_trees_close(new.params, want, rtol=1e-5, atol=1e-6)
    for leaf in jax.tree.leaves(new.batch_stats):
        shards = [np.asarray(s.data) for s in leaf.addressable_shards]
        assert len(shards) == 8
        for s in shards[1:]:
            np.testing.assert_array_equal(s, shards[0])
    assert_trees_close(new.batch_stats, ref_stats)
    assert float(metrics["valid_pixels"]) == float(batch["query_mask"].sum())
    assert int(new.step) == 1


def _host(tree):
    return jax.tree.map(lambda x: np.array(x), tree)


@pytest.fixture(scope="module")
def adam_step(mesh8):
    model = FakeOne2Any()
    params = jax.eval_shape(
        lambda r: model.init(r, *model_inputs(_variant(0)), train=False), jax.random.PRNGKey(0)
    )["params"]
    opt = make_optimizer(TrainConfig(max_lr=1e-2, min_lr=1e-3, steps=20), params)
    step = make_train_step(model=model, optimizer=opt, train_cfg=TrainConfig(), mesh=mesh8)
    return model, opt, step


def _variant(seed, *, nan=False):
    b = random_batch(seed, batch=BATCH, size=SIZE, max_symmetries=4)
    rng = np.random.default_rng(seed)
    b["sym_count"] = rng.integers(1, 5, size=BATCH).astype(np.int32)
    b["query_mask"] &= rng.uniform(size=b["query_mask"].shape) < rng.uniform(0.1, 1.0)
    if nan:
        b["query_rgb"][3, 2, 2, 0] = np.nan
    return b


def test_non_finite_update_is_skipped_counted_and_compiles_once(mesh8, adam_step):
    model, opt, step = adam_step
    state = _init(model, opt)
    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, secs, **kw: (
            compiles.append(name) if name == "/jax/core/compile/backend_compile_duration" else None
        )
    )
    key = jax.random.PRNGKey(1)
    state, m = step(state, sharding.host_to_global(_variant(0), mesh8), key)
    assert float(m["skipped"]) == 0 and np.isfinite(float(m["loss"]))
    n_after_first = len(compiles)

    before = _host((state.params, state.opt_state, state.batch_stats))
    for i in range(2):
        state, m = step(state, sharding.host_to_global(_variant(1 + i, nan=True), mesh8), key)
        assert not np.isfinite(float(m["loss"]))
        assert float(m["skipped"]) == 1 and float(m["consecutive_skips"]) == i + 1
    after = _host((state.params, state.opt_state, state.batch_stats))
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after), strict=True):
        np.testing.assert_array_equal(a, b)
    assert int(state.skipped) == 2 and int(state.step) == 3

    state, m = step(state, sharding.host_to_global(_variant(4), mesh8), key)
    assert float(m["skipped"]) == 0 and float(m["consecutive_skips"]) == 0
    assert int(state.skipped) == 2
    moved = _host(state.params)
    assert not np.array_equal(moved["decoder"]["kernel"], after[0]["decoder"]["kernel"])
    # varying symmetry counts, valid pixels and skipped updates: no new compilation
    assert len(compiles) == n_after_first
    assert step._cache_size() == 1


def test_sharded_optimizer_state_gives_the_replicated_step_and_one_nth_per_device(mesh8):
    """ZeRO-1: the AdamW moments live split over 8 devices, and 3 Adam steps give the parameters
    and moments of the same steps with a replicated optimizer state (up to float rounding: the
    reduce-scatter sums the devices' gradient contributions in another order)."""
    model = FakeOne2Any()
    params = jax.eval_shape(
        lambda r: model.init(r, *model_inputs(_variant(0)), train=False), jax.random.PRNGKey(0)
    )["params"]
    opt = make_optimizer(TrainConfig(max_lr=1e-2, min_lr=1e-3, steps=20), params)
    results = {}
    for zero in (True, False):
        cfg = TrainConfig(shard_optimizer_state=zero)
        step = make_train_step(model=model, optimizer=opt, train_cfg=cfg, mesh=mesh8)
        state = _init(model, opt, shard_optimizer_state=zero)
        for i in range(3):
            b = sharding.host_to_global(_variant(10 + i), mesh8)
            state, _ = step(state, b, jax.random.PRNGKey(i))
        results[zero] = state
    sharded, replicated = results[True], results[False]
    moments = jax.tree.leaves(sharded.opt_state)
    split = 0
    for leaf in moments:
        spec = sharding.sharded_spec(leaf.shape, 8)
        shard_shape = leaf.addressable_shards[0].data.shape
        if spec == P():
            assert shard_shape == leaf.shape
        else:
            axis = len(spec) - 1
            assert shard_shape[axis] * 8 == leaf.shape[axis]
            split += 1
    assert split >= 4, "the fake model's kernels and biases must be split"
    for got, want in zip(
        jax.tree.leaves((sharded.params, sharded.opt_state, sharded.batch_stats)),
        jax.tree.leaves((replicated.params, replicated.opt_state, replicated.batch_stats)),
        strict=True,
    ):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-5, atol=1e-8)
    for leaf in jax.tree.leaves(sharded.params):
        assert leaf.sharding.is_fully_replicated


def test_sharded_update_with_accumulation_matches_the_replicated_one():
    """Reduce-scattered gradients summed over 2 micro-batches per device (4 devices) give the
    replicated optimizer state's update (SGD with momentum: linear in the gradient, so float
    rounding stays small; Adam's sign-like steps amplify it where a gradient is ~0)."""
    mesh4 = sharding.make_mesh(jax.devices()[:4])
    model = FakeOne2Any()
    opt = optax.sgd(0.1, momentum=0.9)
    results = {}
    for zero in (True, False):
        cfg = TrainConfig(shard_optimizer_state=zero, accumulation_steps=2)
        step = make_train_step(model=model, optimizer=opt, train_cfg=cfg, mesh=mesh4)
        state = _init(model, opt, mesh=mesh4, shard_optimizer_state=zero)
        for i in range(2):
            state, _ = step(
                state, sharding.host_to_global(_variant(20 + i), mesh4), jax.random.PRNGKey(i)
            )
        results[zero] = jax.tree.map(np.asarray, (state.params, state.opt_state))
    # Float32 sums in another order (reduce-scatter vs all-reduce, and XLA:CPU's collectives add
    # in arrival order) differ by ~eps x the sum of |terms|, so an element that is a small
    # difference of large terms needs an absolute bound on the scale of its leaf.
    for got, want in zip(
        jax.tree.leaves(results[True]), jax.tree.leaves(results[False]), strict=True
    ):
        scale = float(np.max(np.abs(want))) if want.size else 0.0
        np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5 * scale + 1e-12)


def test_sharded_spec_splits_the_largest_divisible_axis():
    assert sharding.sharded_spec((3, 3, 320, 640), 8) == P(None, None, None, "data")
    assert sharding.sharded_spec((3, 3, 320, 4), 8) == P(None, None, "data")
    assert sharding.sharded_spec((4,), 8) == P()
    assert sharding.sharded_spec((), 8) == P()
    assert sharding.sharded_spec((64, 64), 8) == P("data")
    assert sharding.sharded_spec((640,), 1) == P()


class _NaNSource:
    """Synthetic pairs whose query image holds a NaN: every update is non-finite."""

    def __init__(self, source):
        self.source = source

    def __len__(self):
        return len(self.source)

    def __getitem__(self, index):
        record = dict(self.source[index])
        record["query_rgb"] = record["query_rgb"].copy()
        record["query_rgb"][0, 0, 0] = np.nan
        return record


def test_consecutive_non_finite_updates_stop_the_run_with_a_clear_message(tmp_path):
    cfg = apply_overrides(
        get_config(),
        [
            "train.steps=10",
            "train.max_consecutive_skips=3",
            "train.log_every=1",
            "data.prefetch=0",
            "train.warmup_steps=0",
        ],
    )
    source = _NaNSource(open_source(cfg.data))
    with pytest.raises(TrainingDiverged, match=r"step 3: 3 consecutive updates .*non-finite"):
        train(cfg, tmp_path / "run", source=source, model=FakeOne2Any())
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 2  # steps 1 and 2 logged (skipped = 1), the run stopped at step 3
    assert not list((tmp_path / "run" / "checkpoints").glob("[0-9]*"))
