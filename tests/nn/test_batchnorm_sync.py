"""Whole-axis BatchNorm (train.bn_stats=global): pooled statistics equal one full batch."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from o2a_jax.nn.norm import BatchNorm
from o2a_jax.train import sharding


def test_pooled_batchnorm_on_8_devices_equals_full_batch_statistics():
    """Outputs and running statistics of BatchNorm(axis_name='data') under shard_map over 8
    devices equal a float64 numpy BatchNorm over the whole batch (torch update rule)."""
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(16, 3, 5, 4)) * 2.0 + 0.7).astype(np.float32)
    mesh = sharding.make_mesh()
    assert mesh.size == 8
    bn = BatchNorm(axis_name=sharding.DATA_AXIS)
    variables = BatchNorm().init(jax.random.PRNGKey(0), jnp.asarray(x[:2]), train=True)
    variables = jax.tree.map(lambda a: a + 0.25, variables)  # non-trivial scale/bias/stats

    def per_device(v, xb):
        y, upd = bn.apply(v, xb, train=True, mutable=["batch_stats"])
        return y, upd["batch_stats"]

    fn = jax.jit(
        jax.shard_map(
            per_device, mesh=mesh, in_specs=(P(), P(sharding.DATA_AXIS)),
            out_specs=(P(sharding.DATA_AXIS), P()),
        )
    )  # fmt: skip
    y, stats = fn(variables, jnp.asarray(x))

    xd = x.astype(np.float64).reshape(-1, 4)
    mean, var = xd.mean(0), xd.var(0)
    p = jax.tree.map(np.asarray, variables)
    want = (x - mean) / np.sqrt(var + 1e-5) * p["params"]["scale"] + p["params"]["bias"]
    np.testing.assert_allclose(np.asarray(y), want, rtol=1e-5, atol=1e-5)
    n = xd.shape[0]
    np.testing.assert_allclose(
        np.asarray(stats["mean"]), 0.9 * p["batch_stats"]["mean"] + 0.1 * mean, rtol=1e-5
    )
    np.testing.assert_allclose(
        np.asarray(stats["var"]),
        0.9 * p["batch_stats"]["var"] + 0.1 * var * n / (n - 1),
        rtol=1e-5,
    )


def test_per_device_batchnorm_differs_from_pooled():
    """Without axis_name each device normalises with its own batch (the official default)."""
    x = np.concatenate([np.zeros((8, 2, 2, 1)), np.ones((8, 2, 2, 1)) * 4]).astype(np.float32)
    mesh = sharding.make_mesh()
    v = BatchNorm().init(jax.random.PRNGKey(0), jnp.asarray(x[:2]), train=True)

    def run(axis_name):
        bn = BatchNorm(axis_name=axis_name)
        f = jax.shard_map(
            lambda v, xb: bn.apply(v, xb, train=True, mutable=["batch_stats"])[0],
            mesh=mesh, in_specs=(P(), P(sharding.DATA_AXIS)), out_specs=P(sharding.DATA_AXIS),
        )  # fmt: skip
        return np.asarray(jax.jit(f)(v, jnp.asarray(x)))

    np.testing.assert_allclose(run(None), 0.0, atol=1e-6)  # each device sees a constant batch
    pooled = run(sharding.DATA_AXIS)
    np.testing.assert_allclose(pooled[:8], -1.0, atol=1e-3)
    np.testing.assert_allclose(pooled[8:], 1.0, atol=1e-3)
