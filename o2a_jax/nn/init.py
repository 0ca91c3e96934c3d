"""Weight initialisers as values: what a layer draws, for Flax init and for host-side numpy draws.

A `WeightInit` names the distribution of a Conv2d / ConvTranspose2d / Linear kernel and bias:
- "torch_uniform" (default): torch's Conv / Linear default, kernel and bias
  U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (kaiming_uniform with a = sqrt(5));
- "normal": kernel N(0, std^2), bias 0 (mmcv `normal_init(std, bias=0)`);
- "trunc_normal": kernel N(0, std^2) truncated to [-2, 2] (absolute bounds, as torch's and
  timm's `trunc_normal_(std=...)` defaults), bias 0.
The same value drives the module's `param` initialisers (jax.random) and
`models.structure.host_init` (numpy), so both draw the same distribution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

TRUNC_BOUND = 2.0  # absolute truncation bounds of "trunc_normal" (torch's a=-2, b=2)


@dataclass(frozen=True)
class WeightInit:
    """Distribution of a layer's kernel and bias (module docstring)."""

    kind: Literal["torch_uniform", "normal", "trunc_normal"] = "torch_uniform"
    std: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("torch_uniform", "normal", "trunc_normal"):
            raise ValueError(f"WeightInit.kind: unknown {self.kind!r}")
        if self.kind != "torch_uniform" and not self.std > 0:
            raise ValueError(f"WeightInit({self.kind!r}): std must be > 0, got {self.std}")

    def kernel(self, fan_in: int):
        """Flax initialiser of the kernel (`fan_in` as torch counts it)."""
        if self.kind == "torch_uniform":
            return _uniform(1.0 / math.sqrt(max(fan_in, 1)))
        if self.kind == "normal":
            return lambda key, shape, dtype=jnp.float32: (
                self.std * jax.random.normal(key, shape, dtype)
            )
        lo, hi = -TRUNC_BOUND / self.std, TRUNC_BOUND / self.std
        return lambda key, shape, dtype=jnp.float32: (
            self.std * jax.random.truncated_normal(key, lo, hi, shape, dtype)
        )

    def bias(self, fan_in: int):
        """Flax initialiser of the bias."""
        if self.kind == "torch_uniform":
            return _uniform(1.0 / math.sqrt(max(fan_in, 1)))
        return jax.nn.initializers.zeros

    def draw(self, rng: np.random.Generator, leaf: str, shape: tuple[int, ...], fan_in: int):
        """numpy float64 draw of `leaf` ("kernel" or "bias") of `shape`."""
        if self.kind == "torch_uniform":
            bound = 1.0 / math.sqrt(max(fan_in, 1))
            return rng.uniform(-bound, bound, shape)
        if leaf == "bias":
            return np.zeros(shape)
        values = rng.normal(0.0, self.std, shape)
        if self.kind == "trunc_normal":
            out = np.abs(values) > TRUNC_BOUND
            while np.any(out):  # redraw outside [-2, 2] (never at the stds used here)
                values[out] = rng.normal(0.0, self.std, int(out.sum()))
                out = np.abs(values) > TRUNC_BOUND
        return values


def _uniform(bound: float):
    def init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.Array:
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


# Official One2Any head initialisation: OV9DEncoder's fusion layers trunc_normal(std 0.02) with
# zero bias; the decoder's ConvTranspose2d / Conv2d layers normal(std 0.001) with zero bias.
FUSION_INIT = WeightInit("trunc_normal", 0.02)
DECODER_INIT = WeightInit("normal", 0.001)
