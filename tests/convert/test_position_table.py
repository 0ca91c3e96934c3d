"""The ROE positional table of an official checkpoint is accepted at every width.

Protects: torch's float32 table (computed here by torch, as the official PositionalEncoding
does) lies within `position_table_tolerance` of ours at the sd15 size (400 x 768, where they
differ by 6.1e-5) and others; a state dict of another width carrying torch's table converts;
a table that is not the official one (another base, shifted positions) is rejected, naming
the buffer.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from o2a_jax.convert.torch_layout import (
    ConversionError,
    flax_to_torch_state_dict,
    torch_state_dict_to_flax,
)
from o2a_jax.models.config import tiny
from o2a_jax.models.structure import host_init
from o2a_jax.nn.embedding import position_table_tolerance, sinusoidal_position_table

KEY = "text_adapter.pos_embed.pe"


def torch_table(max_len: int, d_model: int, base: float = 10000.0, shift: int = 0) -> np.ndarray:
    pe = torch.zeros(max_len, d_model)
    position = torch.arange(shift, max_len + shift, dtype=torch.float).unsqueeze(1)
    div = torch.exp(torch.arange(0, d_model, 2).float() * (-math.log(base) / d_model))
    pe[:, 0::2] = torch.sin(position * div)
    pe[:, 1::2] = torch.cos(position * div)
    return pe.numpy()


@pytest.mark.parametrize(("max_len", "d_model"), [(400, 768), (400, 96), (400, 64), (1000, 32)])
def test_torch_table_within_the_float32_rounding_bound(max_len, d_model):
    ours = sinusoidal_position_table(max_len, d_model).astype(np.float64)
    diff = np.abs(torch_table(max_len, d_model).astype(np.float64) - ours)
    assert np.all(diff <= position_table_tolerance(max_len, d_model))
    if (max_len, d_model) == (400, 768):
        assert diff.max() > 1e-5  # the case the former flat 1e-5 tolerance rejected


@pytest.mark.parametrize(("base", "shift"), [(10001.0, 0), (10000.0, 1)])
def test_other_tables_fall_outside_the_bound(base, shift):
    ours = sinusoidal_position_table(400, 768).astype(np.float64)
    other = torch_table(400, 768, base=base, shift=shift).astype(np.float64)
    assert np.any(np.abs(other - ours) > position_table_tolerance(400, 768))


def test_state_dict_of_another_width_with_torch_table_converts_and_a_wrong_one_is_named():
    cfg = tiny(roe_text_dim=96, unet_context_dim=96)
    variables = host_init(cfg, seed=0)
    state = flax_to_torch_state_dict(variables, cfg)
    state[KEY] = torch_table(cfg.roe_pos_max_len, 96)[None]
    back = torch_state_dict_to_flax(state, cfg)
    np.testing.assert_array_equal(
        back["params"]["unet"]["time_embed_0"]["kernel"],
        variables["params"]["unet"]["time_embed_0"]["kernel"],
    )
    state[KEY] = torch_table(cfg.roe_pos_max_len, 96, base=10001.0)[None]
    with pytest.raises(ConversionError, match="pos_embed.pe"):
        torch_state_dict_to_flax(state, cfg)
