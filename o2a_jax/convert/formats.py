"""Read and write flat weight files: `.safetensors`, `.npz`, and torch pickles (`.ckpt`, `.pth`).

A *state dict* here is a flat `dict[str, np.ndarray]` keyed by torch parameter names, in torch
layouts (Conv2d weight (out, in, kh, kw), Linear weight (out, in), ...), in file order. Nothing in
this module knows about One2Any, Stable Diffusion or Flax; it only moves named arrays between files
and memory:

* `.safetensors` is read and written with `safetensors.numpy` (no torch needed); bfloat16 arrays
  come back as `ml_dtypes.bfloat16`.
* `.npz` is read with `allow_pickle=False` and written uncompressed.
* `.ckpt` / `.pth` need the optional torch extra (`pip install -e ".[torch]"`); without it,
  `TorchNotInstalledError` (an `ImportError`) says so. Files are read with
  `torch.load(..., weights_only=True)`, so no arbitrary code from a pickle runs.

Checkpoints wrap their state dict in containers: an official One2Any checkpoint is
`{"model": state_dict, "optimizer": ..., ...}`, an original Stable Diffusion `.ckpt` is
`{"state_dict": state_dict, "global_step": ...}`. `unwrap_state_dict` descends through such
containers. A model trained with DistributedDataParallel prefixes every key with `module.`;
`strip_ddp_prefix` removes it when (and only when) every key carries it.
"""

from __future__ import annotations

import logging
import os
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np
import safetensors.numpy

logger = logging.getLogger(__name__)

StateDict = dict[str, np.ndarray]

SAFETENSORS_SUFFIXES = (".safetensors",)
NPZ_SUFFIXES = (".npz",)
TORCH_SUFFIXES = (".ckpt", ".pth", ".pt")
CONTAINER_KEYS = ("state_dict", "model")
DDP_PREFIX = "module."
_LOW_PRECISION = (np.dtype(np.float16), np.dtype(ml_dtypes.bfloat16))


class TorchNotInstalledError(ImportError):
    """A `.ckpt`/`.pth` file was requested but torch, an optional extra, is not installed."""


def import_torch() -> Any:
    """Return the `torch` module, or raise `TorchNotInstalledError` with the install command."""
    try:
        import torch
    except ImportError as err:
        raise TorchNotInstalledError(
            'reading or writing .ckpt/.pth files needs torch: pip install -e ".[torch]" '
            "(or convert the file to .safetensors elsewhere)"
        ) from err
    return torch


def _suffix(path: str | os.PathLike[str]) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in SAFETENSORS_SUFFIXES + NPZ_SUFFIXES + TORCH_SUFFIXES:
        known = SAFETENSORS_SUFFIXES + NPZ_SUFFIXES + TORCH_SUFFIXES
        raise ValueError(
            f"path: unsupported weight-file suffix {suffix!r} of {path}; expected {known}"
        )
    return suffix


def _torch_to_numpy(tensor: Any, torch: Any) -> np.ndarray:
    tensor = tensor.detach().cpu()
    if tensor.dtype == torch.bfloat16:  # numpy has no bfloat16: reinterpret the bits
        return tensor.contiguous().view(torch.int16).numpy().view(ml_dtypes.bfloat16)
    return tensor.numpy()


def unwrap_state_dict(obj: Any, *, source: str = "checkpoint") -> Mapping[str, Any]:
    """Descend through `{"state_dict": ...}` / `{"model": ...}` containers to the flat state dict.

    A mapping is taken as the state dict once none of its `CONTAINER_KEYS` holds a mapping. If
    both container keys hold mappings the choice would be a guess, so that raises ValueError.
    """
    while isinstance(obj, Mapping):
        nested = [k for k in CONTAINER_KEYS if isinstance(obj.get(k), Mapping)]
        if not nested:
            return obj
        if len(nested) > 1:
            raise ValueError(
                f"{source}: ambiguous container, both {nested} hold mappings; extract the state "
                "dict yourself"
            )
        logger.info("%s: using the state dict under %r", source, nested[0])
        obj = obj[nested[0]]
    raise ValueError(f"{source}: expected a mapping of tensors, got {type(obj).__name__}")


def strip_ddp_prefix(state_dict: Mapping[str, Any], prefix: str = DDP_PREFIX) -> dict[str, Any]:
    """Remove `prefix` from every key if all keys carry it; otherwise return the keys unchanged."""
    keys = list(state_dict)
    if keys and all(k.startswith(prefix) for k in keys):
        return {k[len(prefix) :]: v for k, v in state_dict.items()}
    return dict(state_dict)


def cast_low_precision(state_dict: Mapping[str, np.ndarray], dtype: Any = np.float32) -> StateDict:
    """Cast float16/bfloat16 arrays to `dtype` (float32 by default); other arrays pass as they are.

    The cast is exact: every float16 and bfloat16 value is representable in float32.
    """
    target = np.dtype(dtype)
    return {k: v.astype(target) if v.dtype in _LOW_PRECISION else v for k, v in state_dict.items()}


def load_state_dict(
    path: str | os.PathLike[str],
    *,
    to_float32: bool = False,
    strip_ddp: bool = True,
) -> StateDict:
    """Read a flat state dict (torch key names and layouts) from a weight file.

    Args:
      path: a `.safetensors`, `.npz`, `.ckpt`, `.pth` or `.pt` file.
      to_float32: cast float16/bfloat16 arrays to float32 (exact).
      strip_ddp: remove a `module.` prefix that every key carries (DistributedDataParallel).

    Returns:
      `dict[str, np.ndarray]` in file order (safetensors files keep their own order, not the
      order they were written in); arrays keep the file's dtype unless `to_float32`.

    Raises:
      FileNotFoundError: `path` does not exist.
      ValueError: unsupported suffix, or the file holds something other than named arrays
        (torch pickles are read with `weights_only=True`: other objects are refused).
      TorchNotInstalledError: a torch pickle was given and torch is not installed.
    """
    suffix = _suffix(path)
    if not Path(path).is_file():
        raise FileNotFoundError(f"path: no weight file at {path}")
    if suffix in SAFETENSORS_SUFFIXES:
        state_dict: dict[str, Any] = dict(safetensors.numpy.load_file(str(path)))
    elif suffix in NPZ_SUFFIXES:
        with np.load(path, allow_pickle=False) as npz:
            state_dict = {k: npz[k] for k in npz.files}
    else:
        torch = import_torch()
        try:
            raw = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as err:
            raise ValueError(
                f"{path}: holds objects other than tensors and plain containers, which are not "
                "loaded (that would run code from the file); extract its state dict with trusted "
                f"code or use a .safetensors file. torch said: {err}"
            ) from err
        flat = unwrap_state_dict(raw, source=str(path))
        not_tensors = sorted(k for k, v in flat.items() if not isinstance(v, torch.Tensor))
        if not_tensors:
            raise ValueError(f"{path}: entries that are not tensors: {not_tensors}")
        state_dict = {k: _torch_to_numpy(v, torch) for k, v in flat.items()}
    if strip_ddp:
        state_dict = strip_ddp_prefix(state_dict)
    if to_float32:
        state_dict = cast_low_precision(state_dict)
    return state_dict


def save_state_dict(
    path: str | os.PathLike[str],
    state_dict: Mapping[str, np.ndarray],
    *,
    container: str | None = "model",
) -> None:
    """Write a flat state dict to `path`, the format chosen by its suffix.

    Args:
      path: destination `.safetensors`, `.npz`, `.ckpt`, `.pth` or `.pt`; parents are created.
      state_dict: names -> numpy arrays (any shape, 0-d included).
      container: torch pickles only: the key the state dict is stored under (`"model"`, what the
        official One2Any evaluation reads), or None to store the bare state dict.
    """
    suffix = _suffix(path)
    bad = sorted(k for k, v in state_dict.items() if not isinstance(v, np.ndarray))
    if bad:
        raise ValueError(f"state_dict: values must be numpy arrays; not arrays: {bad}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    # np.ascontiguousarray would turn 0-d arrays (BatchNorm num_batches_tracked) into 1-d.
    arrays = {k: v if v.flags.c_contiguous else v.copy(order="C") for k, v in state_dict.items()}
    if suffix in SAFETENSORS_SUFFIXES:
        safetensors.numpy.save_file(arrays, str(path))
    elif suffix in NPZ_SUFFIXES:
        with open(path, "wb") as f:
            np.savez(f, **arrays)
    else:
        torch = import_torch()
        tensors = {}
        for k, v in arrays.items():
            if v.dtype == ml_dtypes.bfloat16:
                tensors[k] = torch.from_numpy(v.view(np.int16).copy()).view(torch.bfloat16)
            else:
                tensors[k] = torch.from_numpy(v.copy())
        torch.save(tensors if container is None else {container: tensors}, path)
