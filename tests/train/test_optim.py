"""Optimizer groups: frozen VAE without state, lr x0.01 under unet, decay masks, the schedule."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers.fake_model import FakeOne2Any

from o2a_jax.run_config import TrainConfig
from o2a_jax.train.optim import decay_mask, make_optimizer, official_schedule


@pytest.fixture(scope="module")
def params():
    model = FakeOne2Any(features=4)
    v = model.init(
        jax.random.PRNGKey(0), jnp.zeros((1, 8, 8, 3)), jnp.zeros((1, 8, 8, 7)), train=False
    )
    return v["params"]


def _paths(tree):
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {"/".join(str(getattr(k, "key", getattr(k, "name", k))) for k in p): x for p, x in flat}


def _random_like(tree, seed):
    leaves, treedef = jax.tree.flatten(tree)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
    return jax.tree.unflatten(
        treedef, [jax.random.normal(k, x.shape) for k, x in zip(keys, leaves, strict=True)]
    )


def test_frozen_vae_has_no_optimizer_state_and_never_changes(params):
    cfg = TrainConfig(max_lr=1e-2, min_lr=1e-3, steps=10)
    opt = make_optimizer(cfg, params)
    state = opt.init(params)
    arrays = [x for x in jax.tree.leaves(state) if np.ndim(x) > 0]
    n_trainable = sum(x.size for k, x in _paths(params).items() if not k.startswith("vae"))
    assert sum(x.size for x in arrays) == 2 * n_trainable  # Adam mu + nu, nothing for vae
    p = params
    for i in range(3):
        updates, state = opt.update(_random_like(p, i), state, p)
        assert all(np.all(np.asarray(u) == 0) for u in jax.tree.leaves(updates["vae"]))
        p = optax.apply_updates(p, updates)
    for a, b in zip(jax.tree.leaves(params["vae"]), jax.tree.leaves(p["vae"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.allclose(
        np.asarray(p["decoder"]["kernel"]), np.asarray(params["decoder"]["kernel"])
    )


def test_unet_learning_rate_is_one_hundredth(params):
    cfg = TrainConfig(max_lr=1e-3, min_lr=1e-3, weight_decay=0.0, steps=10)
    opt = make_optimizer(cfg, params)
    grads = _random_like(params, 7)
    updates, _ = opt.update(grads, opt.init(params), params)
    # first Adam step: m_hat / sqrt(v_hat) = sign(g), so |update| = lr x group scale
    for name, scale in (("unet", 0.01), ("decoder", 1.0), ("ref_encoder", 1.0), ("fusion_bn", 1.0)):
        for leaf in jax.tree.leaves(updates[name]):
            np.testing.assert_allclose(np.abs(np.asarray(leaf)), 1e-3 * scale, rtol=1e-4)


def test_weight_decay_only_on_matrices_and_kernels(params):
    cfg = TrainConfig(max_lr=1e-2, min_lr=1e-2, weight_decay=0.05, steps=10)
    opt = make_optimizer(cfg, params)
    zero = jax.tree.map(jnp.zeros_like, params)
    updates, _ = opt.update(zero, opt.init(params), params)  # zero grads: only decay moves
    got, ps = _paths(updates), _paths(params)
    for path, u in got.items():
        p = np.asarray(ps[path])
        scale = 0.0 if path.startswith("vae") else (0.01 if path.startswith("unet") else 1.0)
        decays = p.ndim >= 2 and not path.endswith(("bias", "scale"))
        want = -1e-2 * scale * 0.05 * p if decays else np.zeros_like(p)
        np.testing.assert_allclose(np.asarray(u), want, rtol=1e-5, atol=1e-12, err_msg=path)
    mask = _paths(decay_mask(params))
    assert mask["decoder/kernel"] and not mask["decoder/bias"] and not mask["fusion_bn/scale"]


def test_official_schedule_poly_then_constant_with_warmup():
    """The official formula, lr = max - (max - min) (i / T)^0.9 with i counting updates from
    1 (after the warm-up), then min; hand-derived values."""
    cfg = TrainConfig(steps=100, max_lr=1e-3, min_lr=1e-5, warmup_steps=10, warmup_init_lr=1e-4)
    sched = official_schedule(cfg)

    def hand(count):
        if count < 10:
            return 1e-4 + (1e-3 - 1e-4) * count / 10
        i = count + 1 - 10
        return 1e-3 - (1e-3 - 1e-5) * min(i / 40, 1.0) ** 0.9

    for count in (0, 5, 10, 11, 30, 48, 49, 50, 75, 99):
        assert float(sched(count)) == pytest.approx(hand(count), rel=1e-5), count
    plain = official_schedule(TrainConfig(steps=100, max_lr=1e-3, min_lr=0.0))
    assert float(plain(0)) == pytest.approx(1e-3 * (1 - (1 / 50) ** 0.9), rel=1e-5)  # decays
    assert float(plain(24)) == pytest.approx(1e-3 * (1 - 0.5**0.9), rel=1e-5)
    assert float(plain(49)) == pytest.approx(0.0, abs=1e-12)  # i = T: min
    assert float(plain(60)) == 0.0


def test_clipping_uses_the_global_norm_of_trainable_gradients_only(params):
    cfg = TrainConfig(
        max_lr=1.0,
        min_lr=1.0,
        weight_decay=0.0,
        clip_grad_norm=1e-3,
        b1=0.0,
        b2=0.0,
        eps=1.0,
        steps=10,
    )
    opt = make_optimizer(cfg, params)
    grads = _random_like(params, 3)
    grads["vae"] = jax.tree.map(lambda x: 1e6 * x, grads["vae"])  # must not enter the norm
    updates, _ = opt.update(grads, opt.init(params), params)
    g = {k: np.asarray(v, np.float64) for k, v in _paths(grads).items() if not k.startswith("vae")}
    norm = np.sqrt(sum(np.sum(x**2) for x in g.values()))
    for path, x in g.items():
        gc = x * 1e-3 / norm  # clipped; b1 = b2 = 0: Adam gives gc / (|gc| + eps)
        scale = 0.01 if path.startswith("unet") else 1.0
        want = -scale * gc / (np.abs(gc) + 1.0)
        np.testing.assert_allclose(np.asarray(_paths(updates)[path]), want, rtol=1e-4, err_msg=path)
