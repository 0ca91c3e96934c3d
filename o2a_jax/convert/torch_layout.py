"""Torch-layout state dicts (dict[str, np.ndarray]) <-> One2Any Flax variables, strictly.

`torch_state_dict_to_flax(state_dict, config)` returns {"params": ..., "batch_stats": ...}
(nested dicts of numpy arrays in the config's param dtype). The layout transform of each array
is chosen by the Flax module type at the target path:

| Flax module | torch leaf -> Flax leaf | transform |
|---|---|---|
| Conv2d | weight -> kernel, bias -> bias | (O, I, kh, kw) -> (kh, kw, I, O) |
| Linear | weight -> kernel, bias -> bias | (O, I) -> (I, O) |
| ConvTranspose2d | weight -> kernel | (I, O, kh, kw) -> (kh, kw, O, I) (transpose_kernel) |
| GroupNorm, LayerNorm | weight -> scale, bias -> bias | identity |
| BatchNorm | weight -> scale, bias -> bias, running_mean/var -> batch_stats mean/var | identity |
| LayerScale | gamma -> scale | identity |
| DINOv2 | cls_token, pos_embed (its own parameters) -> same names | identity |

Strict: every Flax leaf is filled exactly once and every torch key is used, ignored by a rule of
`keys.py`, or a verified constant buffer; shapes and dtypes are checked; all offenders are
reported in one `ConversionError`. `flax_to_torch_state_dict` is the exact inverse (a float32 round
trip is bit-exact for every parameter and statistic); it also emits `num_batches_tracked` (= 0,
the counter is not kept in Flax) and the constant buffers (regenerated: torch's float32 `exp`,
`sin` and `cos` round differently from numpy's, so torch's `pos_embed.pe` differs from ours
within `nn.embedding.position_table_tolerance`, up to 6.1e-5 at the sd15 size; pass the
original through `extras` to reproduce it bit for bit), and passes `extras` (e.g. the unused
post_quant_conv) through. Keys come out in the official state-dict order.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from flax import traverse_util

from o2a_jax.convert import keys
from o2a_jax.models.config import ModelConfig
from o2a_jax.models.dinov2 import DINOv2, LayerScale
from o2a_jax.models.structure import model_structure
from o2a_jax.nn.conv import Conv2d, ConvTranspose2d, Linear
from o2a_jax.nn.embedding import position_table_tolerance, sinusoidal_position_table
from o2a_jax.nn.norm import BatchNorm, GroupNorm, LayerNorm

Transform = Callable[[np.ndarray], np.ndarray]


class ConversionError(ValueError):
    """A state dict does not match the model; the message lists every offending key/leaf."""


def _perm(axes: tuple[int, ...]) -> tuple[Transform, Transform]:
    inverse = tuple(int(i) for i in np.argsort(axes))
    return (lambda a: np.transpose(a, axes)), (lambda a: np.transpose(a, inverse))


_IDENTITY: tuple[Transform, Transform] = (lambda a: a, lambda a: a)
_CONV = _perm((2, 3, 1, 0))
_DENSE = _perm((1, 0))
_NORM = {"weight": ("params", "scale", _IDENTITY), "bias": ("params", "bias", _IDENTITY)}

# Flax module type -> {torch leaf: (collection, flax leaf, (to_flax, to_torch))}.
LEAF_RULES: dict[type, dict[str, tuple[str, str, tuple[Transform, Transform]]]] = {
    Conv2d: {"weight": ("params", "kernel", _CONV), "bias": ("params", "bias", _IDENTITY)},
    Linear: {"weight": ("params", "kernel", _DENSE), "bias": ("params", "bias", _IDENTITY)},
    ConvTranspose2d: {
        "weight": ("params", "kernel", _CONV),
        "bias": ("params", "bias", _IDENTITY),
    },
    GroupNorm: _NORM,
    LayerNorm: _NORM,
    BatchNorm: {
        **_NORM,
        "running_mean": ("batch_stats", "mean", _IDENTITY),
        "running_var": ("batch_stats", "var", _IDENTITY),
    },
    LayerScale: {"gamma": ("params", "scale", _IDENTITY)},
    DINOv2: {leaf: ("params", leaf, _IDENTITY) for leaf in ("cls_token", "pos_embed")},
}
_ZERO_COUNTER_DTYPE = np.int64


def _expected_constant(key: str, config: ModelConfig) -> np.ndarray:
    if key == "text_adapter.pos_embed.pe":
        return sinusoidal_position_table(config.roe_pos_max_len, config.roe_text_dim)[None]
    raise KeyError(key)


def _constant_tolerance(key: str, config: ModelConfig) -> np.ndarray:
    """Per-entry tolerance of a checkpoint's constant buffer against `_expected_constant`:
    what float32 rounding of another faithful implementation can change."""
    if key == "text_adapter.pos_embed.pe":
        return position_table_tolerance(config.roe_pos_max_len, config.roe_text_dim)[None]
    raise KeyError(key)


def torch_state_dict_to_flax(
    state_dict: Mapping[str, np.ndarray],
    config: ModelConfig,
    *,
    ignore_prefixes: tuple[str, ...] = (),
) -> dict[str, dict[str, Any]]:
    """Official torch-layout state dict -> {"params": ..., "batch_stats": ...} (numpy arrays).

    `ignore_prefixes`: extra torch key prefixes to skip (opt-in, e.g. a DDP wrapper's heads).
    Constant buffers must equal the model's own tables within what float32 rounding allows
    (`nn.embedding.position_table_tolerance`: torch's table of any width is accepted, another
    table is not).
    Raises ConversionError listing every missing leaf, unknown key, shape/dtype mismatch and
    wrong constant.
    """
    leaves, types = model_structure(config)
    filled: dict[str, np.ndarray] = {}
    problems: dict[str, list[str]] = {
        "unknown torch keys": [],
        "shape mismatches": [],
        "dtype errors": [],
        "filled twice": [],
        "wrong constant buffers": [],
    }
    for key, value in state_dict.items():
        value = np.asarray(value)
        if key in keys.CONSTANT_BUFFERS:
            want = _expected_constant(key, config)
            if value.shape != want.shape or not np.all(
                np.abs(value.astype(np.float64) - want) <= _constant_tolerance(key, config)
            ):
                diff = float(np.max(np.abs(value - want))) if value.shape == want.shape else "n/a"
                problems["wrong constant buffers"].append(
                    f"{key}: shape {value.shape} (expected {want.shape}), max abs diff {diff}"
                )
            continue
        if keys.ignore_reason(key, tuple(ignore_prefixes)) is not None:
            continue
        try:
            module, leaf = keys.split_key(key)
            fmodule = keys.torch_module_to_flax(module)
        except KeyError as e:
            problems["unknown torch keys"].append(f"{key} ({e.args[0]})")
            continue
        mtype = types.get(fmodule)
        rule = LEAF_RULES[mtype].get(leaf) if mtype is not None else None
        if rule is None:
            where = f"no Flax module at {fmodule}" if mtype is None else mtype.__name__
            problems["unknown torch keys"].append(f"{key} ({where} has no leaf {leaf!r})")
            continue
        collection, fleaf, (to_flax, _) = rule
        target = keys.SEP.join((collection, fmodule, fleaf))
        spec = leaves[target]
        if not np.issubdtype(value.dtype, np.floating):
            problems["dtype errors"].append(f"{key}: {value.dtype} is not a floating dtype")
            continue
        array = to_flax(value)
        if array.shape != tuple(spec.shape):
            problems["shape mismatches"].append(
                f"{key}: torch {value.shape} -> {array.shape}, expected {tuple(spec.shape)} "
                f"at {target}"
            )
            continue
        if target in filled:
            problems["filled twice"].append(f"{target} (again from {key})")
            continue
        filled[target] = np.ascontiguousarray(array.astype(spec.dtype, copy=False))
    missing = sorted(set(leaves) - set(filled))
    lines = [f"missing Flax leaves ({len(missing)}): " + ", ".join(missing)] if missing else []
    lines += [f"{k} ({len(v)}): " + "; ".join(v) for k, v in problems.items() if v]
    if lines:
        raise ConversionError("state dict does not match the model:\n  " + "\n  ".join(lines))
    nested = traverse_util.unflatten_dict(dict(filled), sep=keys.SEP)
    return {"params": nested.get("params", {}), "batch_stats": nested.get("batch_stats", {})}


def flax_to_torch_state_dict(
    variables: Mapping[str, Any],
    config: ModelConfig,
    *,
    extras: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Flax variables ({"params", "batch_stats"}) -> official torch-layout state dict.

    Emits every mapped leaf under its official key, `num_batches_tracked` = 0 for each
    BatchNorm, the constant buffers (the model's own tables; torch's differ within float32
    rounding, `nn.embedding.position_table_tolerance`), and `extras` unchanged: keys not
    produced otherwise, e.g. the unused post_quant_conv, or a constant buffer to emit
    verbatim. Keys in official order.
    Raises ConversionError when the variables do not have exactly the model's leaves.
    """
    leaves, types = model_structure(config)
    flat = {
        path: v
        for path, v in traverse_util.flatten_dict(dict(variables), sep=keys.SEP).items()
        if path.split(keys.SEP)[0] in ("params", "batch_stats")
    }
    missing = sorted(set(leaves) - set(flat))
    unknown = sorted(set(flat) - set(leaves))
    wrong = [
        f"{p}: {np.shape(flat[p])} expected {tuple(leaves[p].shape)}"
        for p in sorted(set(flat) & set(leaves))
        if tuple(np.shape(flat[p])) != tuple(leaves[p].shape)
    ]
    if missing or unknown or wrong:
        raise ConversionError(
            f"variables do not match the model: missing {missing}; unknown {unknown}; "
            f"shape mismatches {wrong}"
        )
    inverse: dict[tuple[type, str, str], tuple[str, Transform]] = {}
    for mtype, rules in LEAF_RULES.items():
        for tleaf, (collection, fleaf, (_, to_torch)) in rules.items():
            inverse[(mtype, collection, fleaf)] = (tleaf, to_torch)
    out: dict[str, np.ndarray] = {}
    for path, value in flat.items():
        collection, *module, fleaf = path.split(keys.SEP)
        fmodule = keys.SEP.join(module)
        mtype = types[fmodule]
        tleaf, to_torch = inverse[(mtype, collection, fleaf)]
        tmodule = keys.flax_module_to_torch(fmodule)
        out[f"{tmodule}.{tleaf}"] = np.ascontiguousarray(to_torch(np.asarray(value)))
        if mtype is BatchNorm and fleaf == "mean":
            out[f"{tmodule}.num_batches_tracked"] = np.zeros((), _ZERO_COUNTER_DTYPE)
    for key in keys.CONSTANT_BUFFERS:
        out[key] = _expected_constant(key, config)
    for key, value in (extras or {}).items():
        if key in out and key not in keys.CONSTANT_BUFFERS:
            raise ConversionError(f"extras: {key} is produced from the variables already")
        out[key] = np.asarray(value)
    return {k: out[k] for k in sorted(out, key=keys.official_order_key)}
