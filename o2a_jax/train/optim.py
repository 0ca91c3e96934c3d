"""The optimizer: AdamW with path-based parameter groups and the official learning-rate schedule.

Parameter groups are decided by path predicates on the Flax parameter tree (torch-shaped names):

* frozen: any path whose first key is in `frozen` (default `DEFAULT_FROZEN_GROUPS`, the VAE):
  `optax.set_to_zero` through `optax.multi_transform`, so no optimizer state is allocated for it;
* learning-rate scale: `unet_lr_scale` for paths under `unet`, 1.0 elsewhere (applied to the
  whole AdamW step, weight decay included, like a torch parameter group's lr);
* weight decay: only on parameters with ndim >= 2 whose leaf name is not `bias` / `scale`
  (no decay on biases, norm parameters and 1-D parameters).

Optional global-norm clipping runs over the trainable parameters only. Gradient accumulation is
done by the train step (micro-batches), not here.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from o2a_jax.run_config import DEFAULT_FROZEN_GROUPS, TrainConfig

FROZEN_LABEL = "frozen"
TRAIN_LABEL = "train"
NO_DECAY_NAMES = ("bias", "scale")


def _key_name(entry: Any) -> str:
    return str(getattr(entry, "key", getattr(entry, "name", entry)))


def _path_names(path: tuple) -> tuple[str, ...]:
    return tuple(_key_name(p) for p in path)


def group_labels(params: Any, frozen: tuple[str, ...] = DEFAULT_FROZEN_GROUPS) -> Any:
    """Tree of "frozen" / "train" labels, one per parameter leaf."""

    def label(path, _leaf):
        names = _path_names(path)
        return FROZEN_LABEL if names[:1] and names[0] in frozen else TRAIN_LABEL

    return jax.tree_util.tree_map_with_path(label, params)


def decay_mask(params: Any) -> Any:
    """Tree of bools: True where weight decay applies (ndim >= 2, not a bias or norm scale)."""

    def mask(path, leaf):
        names = _path_names(path)
        return jnp.ndim(leaf) >= 2 and (not names or names[-1] not in NO_DECAY_NAMES)

    return jax.tree_util.tree_map_with_path(mask, params)


def lr_scales(params: Any, unet_lr_scale: float) -> Any:
    """Tree of python floats: `unet_lr_scale` under the top-level `unet` subtree, else 1.0."""

    def scale(path, _leaf):
        names = _path_names(path)
        return unet_lr_scale if names[:1] == ("unet",) else 1.0

    return jax.tree_util.tree_map_with_path(scale, params)


def official_schedule(cfg: TrainConfig) -> optax.Schedule:
    """Learning rate of the update with optax `count` (0 for the first; see TrainConfig).

    The poly decay is the official one: with i = count + 1 - warmup_steps (the official loop
    increments its iteration counter before computing the lr, so the first update already
    decays) and T = (decay_steps, else decay_fraction * steps) - warmup_steps,
    lr = max - (max - min) (i / T)^p for i < T, then min.
    """
    warmup = cfg.warmup_steps
    horizon = cfg.decay_steps or int(cfg.decay_fraction * cfg.steps)
    decay_end = max(horizon, warmup + 1)

    def schedule(count):
        t = jnp.asarray(count, jnp.float32)
        if cfg.schedule == "constant":
            main = jnp.asarray(cfg.max_lr, jnp.float32)
        else:
            frac = jnp.clip((t + 1.0 - warmup) / (decay_end - warmup), 0.0, 1.0)
            main = cfg.max_lr - (cfg.max_lr - cfg.min_lr) * frac**cfg.poly_power
        if warmup == 0:
            return main
        ramp = cfg.warmup_init_lr + (cfg.max_lr - cfg.warmup_init_lr) * t / warmup
        return jnp.where(t < warmup, ramp, main)

    return schedule


def _scale_by_tree(scales: Any) -> optax.GradientTransformation:
    """Multiply each update leaf by a constant from `scales` (stateless)."""

    def init(_params):
        return optax.EmptyState()

    def update(updates, state, params=None):
        del params
        return jax.tree.map(lambda u, s: u * s, updates, scales), state

    return optax.GradientTransformation(init, update)


def make_optimizer(
    cfg: TrainConfig, params: Any, frozen: tuple[str, ...] | None = None
) -> optax.GradientTransformation:
    """AdamW + groups for parameter tree `params` (shapes only are read; arrays or structs).

    `frozen` top-level groups get no update and no state; default `cfg.frozen_groups`.
    """
    labels = group_labels(params, cfg.frozen_groups if frozen is None else frozen)
    train_params = _select(params, labels, TRAIN_LABEL)
    steps: list[optax.GradientTransformation] = []
    if cfg.clip_grad_norm > 0:
        steps.append(optax.clip_by_global_norm(cfg.clip_grad_norm))
    steps += [
        optax.scale_by_adam(b1=cfg.b1, b2=cfg.b2, eps=cfg.eps),
        optax.add_decayed_weights(cfg.weight_decay, mask=decay_mask(train_params)),
        _scale_by_tree(lr_scales(train_params, cfg.unet_lr_scale)),
        optax.scale_by_learning_rate(official_schedule(cfg)),
    ]
    return optax.multi_transform(
        {TRAIN_LABEL: optax.chain(*steps), FROZEN_LABEL: optax.set_to_zero()}, labels
    )


def _select(params: Any, labels: Any, which: str) -> Any:
    """`params` with leaves of other labels replaced by optax.MaskedNode (multi_transform view)."""
    return jax.tree.map(lambda p, lab: p if lab == which else optax.MaskedNode(), params, labels)
