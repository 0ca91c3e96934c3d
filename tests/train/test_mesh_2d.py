"""The 2-D `data` x `fsdp` mesh on 8 simulated devices.

A 4 x 2 mesh (parameters split over `fsdp`, batch over all 8 devices) gives the loss, gradients
and updates of the 8 x 1 mesh and of a single-device reference in which each device's row has
its own BatchNorm batch statistics (the tolerances of test_parallel_step); FSDP halves the
parameter bytes per device; checkpoints move between meshes; `parallel.mesh` is validated.
"""

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers.fake_model import FakeOne2Any, random_batch
from helpers.tree_asserts import assert_trees_close
from jax.sharding import PartitionSpec as P

from configs.tiny import get_config
from o2a_jax.checkpoint import Checkpointer
from o2a_jax.config import ConfigError, apply_overrides, from_dict, to_dict
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.models.inputs import model_inputs
from o2a_jax.run_config import MESH_AXES, ParallelConfig, TrainConfig
from o2a_jax.train import sharding
from o2a_jax.train.loop import train
from o2a_jax.train.losses import roc_loss_terms
from o2a_jax.train.optim import make_optimizer
from o2a_jax.train.state import TrainState, make_init_fn, state_shardings
from o2a_jax.train.step import REPLICATED, GradientLayout, device_gradients, make_train_step

SIZE, BATCH = 8, 8
MODEL = FakeOne2Any()


@pytest.fixture(scope="module")
def mesh42():
    return sharding.make_mesh(shape={"data": 4, "fsdp": 2})


@pytest.fixture(scope="module")
def mesh81():
    return sharding.make_mesh()


def _batch(seed, batch=BATCH):
    return random_batch(seed, batch=batch, size=SIZE, max_symmetries=4)


def _adam():
    params = jax.eval_shape(
        lambda r: MODEL.init(r, *model_inputs(_batch(0)), train=False), jax.random.PRNGKey(0)
    )["params"]
    return make_optimizer(TrainConfig(max_lr=1e-2, min_lr=1e-3, steps=20), params)


def _init(optimizer, mesh, zero):
    """A fresh TrainState (seed 0) in the step's layout on `mesh` (state_shardings)."""
    init = make_init_fn(MODEL, optimizer, SIZE)
    shapes = jax.eval_shape(init, jax.random.PRNGKey(0))
    return jax.jit(init, out_shardings=state_shardings(shapes, mesh, zero))(jax.random.PRNGKey(0))


@jax.jit
def _reference(params, batch_stats, batch):
    """Single-device loss, gradients and mean running statistics, one BatchNorm group per row
    (a vmap over rows, each a batch of 1)."""

    def row_terms(p, row):
        out, upd = MODEL.apply(
            {"params": p, "batch_stats": batch_stats},
            *model_inputs(row),
            train=True,
            mutable=["batch_stats"],
        )
        loss_sum, count, _ = roc_loss_terms(out["pred_nocs"], row)
        return loss_sum, count, upd["batch_stats"]

    def loss(p):
        rows = jax.tree.map(lambda x: x[:, None], batch)
        sums, counts, stats = jax.vmap(row_terms, in_axes=(None, 0))(p, rows)
        return jnp.sum(sums) / jnp.sum(counts), jax.tree.map(lambda x: jnp.mean(x, 0), stats)

    (value, stats), grads = jax.value_and_grad(loss, has_aux=True)(params)
    return value, grads, stats


def _trainable(tree):
    return {k: v for k, v in tree.items() if k != "vae"}


def _gradients(mesh, state, batch):
    """(loss, grads) from device_gradients under data_parallel, the parameters split as stored
    and the gradients reduce-scattered back to that layout when `fsdp` > 1."""
    fsdp = mesh.shape[sharding.FSDP_AXIS] > 1
    specs = sharding.param_specs(state.params, mesh)
    layout = GradientLayout(specs, specs) if fsdp else REPLICATED
    fn = functools.partial(device_gradients, model=MODEL, train_cfg=TrainConfig(), layout=layout)
    state_specs = TrainState(P(), specs, P(), P(), P(), P())
    wrapped = sharding.data_parallel(
        lambda s, b, r: fn(s, b, r)[:2], mesh, out_specs=(P(), specs), state_specs=state_specs
    )
    gbatch = sharding.host_to_global(batch, mesh)
    return jax.jit(wrapped)(state.replace(opt_state=None), gbatch, jax.random.PRNGKey(0))


def test_fsdp_gradients_equal_the_single_device_reference(mesh42):
    """(The 8 x 1 mesh against the same reference: test_parallel_step; the two meshes against
    each other: `adam_runs`.)"""
    batch = _batch(11)
    state = _init(optax.sgd(0.1), mesh42, zero=False)
    loss, grads = _gradients(mesh42, state, batch)
    kernel = grads["decoder"]["kernel"]  # (3, 3, 8, 3): split over fsdp on its axis 2
    assert kernel.addressable_shards[0].data.shape == (3, 3, 4, 3)
    ref_loss, ref_grads, _ = _reference(state.params, state.batch_stats, batch)
    assert float(loss) == pytest.approx(float(ref_loss), rel=1e-5)
    assert_trees_close(_trainable(grads), _trainable(ref_grads))
    assert all(np.all(np.asarray(x) == 0) for x in jax.tree.leaves(grads["vae"]))


@pytest.mark.parametrize("accumulation_steps", [1, 2])
def test_one_sgd_step_on_4x2_matches_the_reference_and_keeps_the_layout(mesh42, accumulation_steps):
    """FSDP + ZeRO-2; with accumulation each device runs 2 micro-batches of one row."""
    batch = _batch(12, batch=BATCH * accumulation_steps)
    sgd = optax.sgd(0.5)
    state = _init(sgd, mesh42, zero=True)
    ref_loss, ref_grads, ref_stats = _reference(state.params, state.batch_stats, batch)
    want = jax.tree.map(lambda p, g: p - 0.5 * g, state.params, ref_grads)
    want["vae"] = state.params["vae"]
    cfg = TrainConfig(accumulation_steps=accumulation_steps)
    step = make_train_step(model=MODEL, optimizer=sgd, train_cfg=cfg, mesh=mesh42, donate=False)
    new, metrics = step(state, sharding.host_to_global(batch, mesh42), jax.random.PRNGKey(0))
    assert float(metrics["loss"]) == pytest.approx(float(ref_loss), rel=1e-5)
    assert_trees_close(new.params, want, rtol=1e-5, atol=1e-6)
    if accumulation_steps == 1:  # (micro-batches update the running statistics in turn)
        assert_trees_close(new.batch_stats, ref_stats)
    for leaf in jax.tree.leaves(new.batch_stats):  # running statistics identical everywhere
        shards = [np.asarray(s.data) for s in leaf.addressable_shards]
        assert len(shards) == 8 and all(np.array_equal(s, shards[0]) for s in shards)
    assert jax.tree.map(lambda x: x.sharding, new) == state_shardings(new, mesh42, True)
    assert float(metrics["valid_pixels"]) == float(batch["query_mask"].sum())


@pytest.fixture(scope="module")
def adam_runs(mesh42, mesh81):
    """Two AdamW steps with ZeRO-2 on the 4 x 2 and on the 8 x 1 mesh, same data."""
    opt = _adam()
    out = {}
    for name, mesh in (("4x2", mesh42), ("8x1", mesh81)):
        step = make_train_step(model=MODEL, optimizer=opt, train_cfg=TrainConfig(), mesh=mesh)
        state = _init(opt, mesh, zero=True)
        for i in range(2):
            state, metrics = step(
                state, sharding.host_to_global(_batch(20 + i), mesh), jax.random.PRNGKey(i)
            )
        out[name] = (state, metrics)
    return opt, out


def test_zero2_adam_steps_on_4x2_equal_those_on_8x1(adam_runs):
    _, runs = adam_runs
    (fsdp, m42), (dp, m81) = runs["4x2"], runs["8x1"]
    assert float(m42["loss"]) == pytest.approx(float(m81["loss"]), rel=1e-5)
    assert float(m42["grad_norm"]) == pytest.approx(float(m81["grad_norm"]), rel=1e-5)
    assert_trees_close(
        (fsdp.params, fsdp.opt_state, fsdp.batch_stats),
        (dp.params, dp.opt_state, dp.batch_stats),
        rtol=2e-5,
        atol=1e-8,
    )
    split_over_8 = 0
    for leaf in jax.tree.leaves(fsdp.opt_state):  # moments over all 8 devices where possible
        spec = sharding.sharded_spec(leaf.shape, 8)
        if spec != P():
            axis = len(spec) - 1
            assert leaf.addressable_shards[0].data.shape[axis] * 8 == leaf.shape[axis]
            split_over_8 += 1
    assert split_over_8 >= 4


def _bytes_on_device_0(tree):
    return sum(x.addressable_shards[0].data.nbytes for x in jax.tree.leaves(tree))


def test_fsdp_2_halves_the_parameter_bytes_per_device(adam_runs):
    _, runs = adam_runs
    fsdp, dp = runs["4x2"][0].params, runs["8x1"][0].params
    for leaf in jax.tree.leaves(fsdp):
        spec = sharding.sharded_spec(leaf.shape, 2)
        shape = leaf.addressable_shards[0].data.shape
        if spec == P():
            assert shape == leaf.shape  # e.g. the decoder's (3,) bias
        else:
            assert shape[len(spec) - 1] * 2 == leaf.shape[len(spec) - 1]
    assert all(x.sharding.is_fully_replicated for x in jax.tree.leaves(dp))
    ratio = _bytes_on_device_0(fsdp) / _bytes_on_device_0(dp)
    assert 0.5 <= ratio < 0.51, ratio


def test_checkpoint_from_4x2_restores_on_8x1_and_on_one_device(adam_runs, mesh81, tmp_path):
    opt, runs = adam_runs
    state = runs["4x2"][0]
    ck = Checkpointer(tmp_path / "ck", max_to_keep=2, async_save=False)
    ck.save(2, {"train": state, "rng": jax.random.PRNGKey(1)}, {"position": 3}, {"name": "x"})
    ck.close()
    want = jax.tree.map(np.asarray, state)
    shapes = jax.eval_shape(make_init_fn(MODEL, opt, SIZE), jax.random.PRNGKey(0))
    for mesh in (mesh81, sharding.make_mesh(jax.devices()[:1])):
        shardings = state_shardings(shapes, mesh, True)
        abstract = jax.tree.map(
            lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh), shapes, shardings
        )
        rng = jax.ShapeDtypeStruct((2,), np.uint32, sharding=sharding.replicated(mesh))
        ck = Checkpointer(tmp_path / "ck", max_to_keep=2, async_save=False)
        tree, data_state, _ = ck.restore({"train": abstract, "rng": rng})
        ck.close()
        restored = tree["train"]
        assert data_state == {"position": 3}
        assert jax.tree.map(lambda x: x.sharding, restored) == shardings
        for (path, got), w in zip(
            jax.tree_util.tree_leaves_with_path(restored), jax.tree.leaves(want), strict=True
        ):
            np.testing.assert_array_equal(np.asarray(got), w, err_msg=jax.tree_util.keystr(path))


def test_train_runs_on_the_configured_4x2_mesh(tmp_path):
    cfg = apply_overrides(
        get_config(),
        [
            "train.steps=2",
            "train.log_every=1",
            "train.checkpoint_every=2",
            "train.warmup_steps=0",
            "train.async_checkpoint=false",
            "data.prefetch=0",
            'parallel.mesh={"data": 4, "fsdp": 2}',
        ],
    )
    summary = train(cfg, tmp_path / "run", model=FakeOne2Any())
    assert summary["final_step"] == 2 and np.isfinite(summary["last_metrics"]["loss"])
    kernel = summary["state"].params["decoder"]["kernel"]
    assert kernel.sharding.spec == sharding.param_spec(kernel.shape, kernel.sharding.mesh)
    assert dict(kernel.sharding.mesh.shape) == {"data": 4, "fsdp": 2}
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["parallel"] == {"mesh": {"data": 4, "fsdp": 2}}
    assert from_dict(ExperimentConfig, saved) == cfg


def test_fsdp_1_keeps_the_one_dimensional_data_parallel_layout(mesh81):
    assert dict(mesh81.shape) == {"data": 8, "fsdp": 1}
    assert sharding.batch_axes(mesh81) == ("data",)
    assert sharding.batch_sharding(mesh81).spec == P("data")
    assert sharding.zero_spec((3, 3, 8, 16), mesh81) == P(None, None, None, "data")
    assert sharding.param_spec((3, 3, 8, 16), mesh81) == P()
    mesh42 = sharding.make_mesh(shape={"fsdp": 2, "data": 4})
    assert sharding.batch_sharding(mesh42).spec == P(("data", "fsdp"))
    assert sharding.zero_spec((3, 3, 8, 16), mesh42) == P(None, None, None, ("data", "fsdp"))
    assert sharding.zero_spec((4,), mesh42) == P("fsdp")  # not divisible by 8: fsdp rule
    assert sharding.param_spec((3, 3, 8, 3), mesh42) == P(None, None, "fsdp")
    with pytest.raises(ValueError, match="product 8"):
        sharding.make_mesh(shape={"data": 2, "fsdp": 2})


def test_parallel_config_defaults_resolves_and_round_trips():
    assert MESH_AXES == sharding.MESH_AXES
    default = ParallelConfig()
    assert default.mesh == {"data": -1, "fsdp": 1}
    assert default.resolve(8) == {"data": 8, "fsdp": 1}
    assert ParallelConfig({"fsdp": -1, "data": 2}).resolve(8) == {"data": 2, "fsdp": 4}
    same = ParallelConfig({"fsdp": 2, "data": 4})
    assert hash(ParallelConfig({"data": 4, "fsdp": 2})) == hash(same)
    cfg = apply_overrides(get_config(), ['parallel.mesh={"data": -1, "fsdp": 2}'])
    assert cfg.parallel.resolve(8) == {"data": 4, "fsdp": 2}
    assert from_dict(ExperimentConfig, to_dict(cfg)) == cfg
    old = to_dict(get_config())
    del old["parallel"]  # a config.json written before the section existed
    assert from_dict(ExperimentConfig, old).parallel == default


@pytest.mark.parametrize(
    "mesh, message",
    [
        ({"data": 8}, r"axes \['data'\], expected exactly \['data', 'fsdp'\]"),
        ({"data": 4, "model": 2}, "expected exactly"),
        ({"data": 0, "fsdp": 1}, "size 0 of axis 'data'"),
        ({"data": 4, "fsdp": 2.0}, "size 2.0 of axis 'fsdp'"),
        ({"data": True, "fsdp": 1}, "size True of axis 'data'"),
        ({"data": -1, "fsdp": -1}, "at most one axis may be -1"),
        ("4x2", "expected a mapping"),
    ],
)
def test_parallel_mesh_validation_names_the_field(mesh, message):
    with pytest.raises(ConfigError, match=r"config key 'parallel\.mesh'.*" + message):
        apply_overrides(get_config(), [f"parallel.mesh={json.dumps(mesh)}"])


def test_mesh_that_does_not_fit_the_devices_and_global_bn_with_fsdp_are_errors():
    for mesh, devices in (({"data": 3, "fsdp": -1}, 8), ({"data": 4, "fsdp": 2}, 4)):
        with pytest.raises(ConfigError, match=r"'parallel\.mesh'.*does not fit the"):
            ParallelConfig(mesh).resolve(devices)
    with pytest.raises(ConfigError, match=r"unknown config key 'parallel\.fsdp'"):
        apply_overrides(get_config(), ["parallel.fsdp=2"])
    cfg = get_config()
    with pytest.raises(ConfigError, match=r"'train\.bn_stats'.*fsdp = 1"):
        dataclasses.replace(
            cfg,
            train=dataclasses.replace(cfg.train, bn_stats="global"),
            parallel=ParallelConfig({"data": 4, "fsdp": 2}),
        )
