"""Choose numpy or jax.numpy from the inputs, so one function serves host and device code.

Host (numpy) inputs are computed in float64 and returned as numpy in the inputs' floating dtype
(float32 stays float32); any jax input (concrete or traced) selects `jax.numpy` and the inputs'
own precision.
"""

from __future__ import annotations

from types import ModuleType

import jax
import jax.numpy as jnp
import numpy as np


def array_module(*arrays: object) -> ModuleType:
    """Return `jax.numpy` if any argument is a jax array or tracer, else `numpy`."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def is_traced(*arrays: object) -> bool:
    """True if any argument is an abstract value inside a jax transformation (jit, vmap, grad)."""
    return any(isinstance(a, jax.core.Tracer) for a in arrays)


def host_float_dtype(*arrays: object) -> np.dtype:
    """The floating dtype numpy results are returned in: the inputs' promoted dtype, >= float32."""
    return np.result_type(*(np.asarray(a).dtype for a in arrays), np.float32)


def as_float(xp: ModuleType, *arrays: object) -> tuple:
    """Arrays ready for arithmetic: float64 copies on numpy, floating jax arrays otherwise."""
    if xp is np:
        return tuple(np.asarray(a, dtype=np.float64) for a in arrays)
    dtype = jnp.result_type(*arrays, jnp.float32)
    return tuple(jnp.asarray(a, dtype=dtype) for a in arrays)


def prepare(*arrays: object) -> tuple[ModuleType, np.dtype | None, tuple]:
    """`(xp, host dtype or None, float arrays)` for a function of `arrays` (see module doc)."""
    xp = array_module(*arrays)
    dtype = host_float_dtype(*arrays) if xp is np else None
    return xp, dtype, as_float(xp, *arrays)


def finish(xp: ModuleType, value, dtype: np.dtype | None):
    """Cast a numpy result back to `dtype`; jax results pass through unchanged."""
    if xp is np and dtype is not None:
        return np.asarray(value, dtype=dtype)
    return value
