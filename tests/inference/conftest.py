"""Fixtures of the inference tests: `views` (a held-out synthetic reference and queries) and a
random tiny-model `checkpoint` of their experiment."""

import pytest
from helpers.eval_helpers import small_experiment, write_random_checkpoint

from o2a_jax.data.synthetic.generator import SyntheticPairSource


@pytest.fixture(scope="module")
def views():
    """Reference and two query views of one held-out synthetic object (+ GT poses)."""
    cfg = small_experiment(num_heldout_pairs=4)
    source = SyntheticPairSource(cfg.data.synthetic, "heldout")
    first = source.generate(0)
    return cfg, first.ref.view, first.query.view, source.generate(1)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, views):
    """A random tiny-model checkpoint of the `views` experiment."""
    cfg = views[0]
    return write_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny", cfg.model)
