"""Save and load a converted model as an orbax checkpoint directory.

Layout (one orbax composite checkpoint, no step folders)::

    DIR/
      variables/   orbax StandardCheckpointHandler: {"params": ..., "batch_stats": ...}
      config/      orbax JsonCheckpointHandler: the model config, `o2a_jax.config.to_dict(cfg)`
      torch_extras/  optional, orbax StandardCheckpointHandler: source state-dict entries that the
                   Flax variables do not hold (the unused post_quant_conv, BatchNorm step counters,
                   the positional table as stored), nested by splitting their keys at "."; they let
                   the reverse conversion reproduce the source file exactly

`load_converted` is strict: given an abstract variable tree (arrays or `jax.ShapeDtypeStruct`s,
e.g. from `jax.eval_shape(model.init, ...)`), every saved leaf must exist in it with the same
shape and dtype and vice versa; otherwise one ValueError names the first mismatched parameter with
both shapes and then lists every other mismatch. Nothing is ever silently re-initialised.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp

from o2a_jax.config import to_dict

VARIABLES_ITEM = "variables"
CONFIG_ITEM = "config"
EXTRAS_ITEM = "torch_extras"
VARIABLE_COLLECTIONS = ("params", "batch_stats")


class ConvertedCheckpoint(NamedTuple):
    """What `load_converted` returns.

    variables: {"params", "batch_stats"}; config: the saved model-config dict; torch_extras: flat
    {torch key: numpy array} saved alongside (empty when none were saved).
    """

    variables: dict[str, Any]
    config: dict[str, Any]
    torch_extras: dict[str, np.ndarray]


def _checkpointer() -> ocp.Checkpointer:
    handler = ocp.CompositeCheckpointHandler(
        **{
            VARIABLES_ITEM: ocp.StandardCheckpointHandler(),
            CONFIG_ITEM: ocp.JsonCheckpointHandler(),
            EXTRAS_ITEM: ocp.StandardCheckpointHandler(),
        }
    )
    return ocp.Checkpointer(handler)


def flatten_variables(tree: Any) -> dict[str, Any]:
    """`{"a/b/kernel": leaf}` for a nested-dict variable tree (orbax metadata leaves included)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {"/".join(str(getattr(k, "key", k)) for k in path): leaf for path, leaf in flat}


def _check_collections(variables: Any, name: str) -> None:
    if not isinstance(variables, dict) or set(variables) - set(VARIABLE_COLLECTIONS):
        got = sorted(variables) if isinstance(variables, dict) else type(variables).__name__
        raise ValueError(
            f"{name}: expected a dict with collections from {VARIABLE_COLLECTIONS}, got {got}"
        )
    if "params" not in variables:
        raise ValueError(f"{name}: expected a 'params' collection, got {sorted(variables)}")


def _nest_torch_keys(flat: dict[str, np.ndarray]) -> dict[str, Any]:
    """{"a.b.weight": x} -> {"a": {"b": {"weight": x}}}; raises if one key lies below another."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        *parents, leaf = key.split(".")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"torch_extras: {key} lies below another entry")
        if leaf in node:
            raise ValueError(f"torch_extras: {key} collides with an entry below it")
        node[leaf] = np.asarray(value)
    return out


def save_converted(
    path: str | os.PathLike[str],
    variables: dict[str, Any],
    model_config: Any,
    *,
    torch_extras: dict[str, np.ndarray] | None = None,
) -> None:
    """Write `variables` ({"params", "batch_stats"}) and `model_config` to a new directory `path`.

    Args:
      path: destination directory; it must not exist yet (a converted checkpoint is never
        overwritten in place).
      variables: Flax variables; leaves are numpy or jax arrays.
      model_config: a config dataclass (saved as `to_dict(model_config)`) or an already
        JSON-ready dict.
      torch_extras: optional flat {torch key: array} kept for the reverse conversion.
    """
    _check_collections(variables, "variables")
    path = Path(path).absolute()
    if path.exists():
        raise ValueError(f"path: {path} already exists; choose a new directory")
    config = model_config if isinstance(model_config, dict) else to_dict(model_config)
    items = {
        VARIABLES_ITEM: ocp.args.StandardSave(variables),
        CONFIG_ITEM: ocp.args.JsonSave(config),
    }
    if torch_extras:
        items[EXTRAS_ITEM] = ocp.args.StandardSave(_nest_torch_keys(dict(torch_extras)))
    with _checkpointer() as ckptr:
        ckptr.save(path, args=ocp.args.Composite(**items))


def variable_mismatches(saved: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """Every difference between two flat {path: leaf-with-shape-and-dtype} maps, in path order."""
    out = []
    for key in sorted(set(saved) | set(wanted)):
        if key not in wanted:
            out.append(f"{key}: in the checkpoint {tuple(saved[key].shape)}, not in the model")
        elif key not in saved:
            out.append(f"{key}: in the model {tuple(wanted[key].shape)}, not in the checkpoint")
        else:
            s, w = saved[key], wanted[key]
            if tuple(s.shape) != tuple(w.shape) or np.dtype(s.dtype) != np.dtype(w.dtype):
                out.append(
                    f"{key}: checkpoint {tuple(s.shape)} {np.dtype(s.dtype)} vs "
                    f"model {tuple(w.shape)} {np.dtype(w.dtype)}"
                )
    return out


def is_converted(path: str | os.PathLike[str]) -> bool:
    """True when `path` is a directory written by `save_converted`."""
    path = Path(path)
    return (path / VARIABLES_ITEM).is_dir() and (path / CONFIG_ITEM).is_dir()


def load_converted(
    path: str | os.PathLike[str], abstract_variables: dict[str, Any] | None = None
) -> ConvertedCheckpoint:
    """Restore a directory written by `save_converted`.

    Args:
      path: the checkpoint directory.
      abstract_variables: optional target tree ({"params", "batch_stats"}) of arrays or
        `jax.ShapeDtypeStruct`s (with shardings, if the arrays should land on devices). Without
        it, the variables come back as host numpy arrays exactly as saved.

    Returns:
      `ConvertedCheckpoint(variables, config, torch_extras)`; `config` is the saved dict (build
      the dataclass with `o2a_jax.config.from_dict`). Collections present in
      `abstract_variables` only are returned; an empty saved collection it leaves out (a model
      without BatchNorm) is dropped.

    Raises:
      FileNotFoundError: `path` is not a converted checkpoint.
      ValueError: `abstract_variables` does not match the saved tree (names, shapes, dtypes).
    """
    path = Path(path).absolute()
    if not is_converted(path):
        raise FileNotFoundError(
            f"path: {path} is not a converted checkpoint (expected {VARIABLES_ITEM}/ and "
            f"{CONFIG_ITEM}/ inside)"
        )
    with _checkpointer() as ckptr:
        metadata = ckptr.metadata(path).item_metadata
        saved_tree = metadata[VARIABLES_ITEM].tree
        saved = flatten_variables(saved_tree)
        if abstract_variables is None:
            target = jax.tree.map(_host_array, saved_tree)
        else:
            _check_collections(abstract_variables, "abstract_variables")
            problems = variable_mismatches(saved, flatten_variables(abstract_variables))
            if problems:
                raise ValueError(
                    f"checkpoint {path} does not match abstract_variables; first mismatch: "
                    f"{problems[0]}" + "".join(f"\n  {p}" for p in problems[1:])
                )
            # orbax restores whole trees: give empty saved collections an empty target.
            target = {**{k: {} for k in saved_tree}, **abstract_variables}
        items = {
            VARIABLES_ITEM: ocp.args.StandardRestore(target),
            CONFIG_ITEM: ocp.args.JsonRestore(),
        }
        has_extras = (path / EXTRAS_ITEM).is_dir()
        if has_extras:
            extras_tree = metadata[EXTRAS_ITEM].tree
            items[EXTRAS_ITEM] = ocp.args.StandardRestore(jax.tree.map(_host_array, extras_tree))
        restored = ckptr.restore(path, args=ocp.args.Composite(**items))
    variables = dict(restored[VARIABLES_ITEM])
    if abstract_variables is not None:
        variables = {k: v for k, v in variables.items() if k in abstract_variables}
    extras = _torch_keys(restored[EXTRAS_ITEM]) if has_extras else {}
    return ConvertedCheckpoint(variables, dict(restored[CONFIG_ITEM]), extras)


def _host_array(metadata: Any) -> np.ndarray:
    """A numpy restore target (host memory, the saved dtype) for one saved leaf."""
    return np.empty(metadata.shape, metadata.dtype)


def _torch_keys(tree: Any) -> dict[str, np.ndarray]:
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {".".join(str(k.key) for k in path): np.asarray(leaf) for path, leaf in flat}
