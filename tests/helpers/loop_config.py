"""The `tiny` config with the settings in-process loop tests share: no prefetch thread, no
warm-up, synchronous checkpoints, a log line per step, programs cached in `cache`."""

from __future__ import annotations

from configs.tiny import get_config
from o2a_jax.config import apply_overrides

LOOP_TEST_SETTINGS = (
    "data.prefetch=0",
    "train.warmup_steps=0",
    "train.async_checkpoint=false",
    "train.log_every=1",
)


def loop_test_config(cache, *overrides):
    """`tiny` with LOOP_TEST_SETTINGS, the compile cache in `cache`, then `overrides`."""
    base = [f"train.compile_cache_dir={cache}", *LOOP_TEST_SETTINGS]
    return apply_overrides(get_config(), base + list(overrides))
