"""The eager-torch port that benchmarks/model_forward.py --torch times as the PyTorch baseline
(o2a_jax/parity/torch_model.py): it must reproduce the official code's parity fixture, notice a
wrong weight, and agree with the Flax model on weights and a shape the fixture does not have."""

import jax
import numpy as np
import pytest
import torch
from helpers.reference_paths import FIXTURE_DIR

from o2a_jax.convert.torch_layout import flax_to_torch_state_dict
from o2a_jax.models.config import tiny
from o2a_jax.models.one2any import One2Any
from o2a_jax.models.structure import host_init
from o2a_jax.parity.torch_model import FIXTURE_ATOL, TorchOne2Any, fixture_errors


@pytest.fixture(scope="module")
def fixture_sd():
    with np.load(FIXTURE_DIR / "state_dict.npz") as npz:
        return {k: npz[k] for k in npz.files}


def test_port_reproduces_the_official_fixture(fixture_sd):
    errors = fixture_errors(str(FIXTURE_DIR), fixture_sd)
    assert set(errors) >= {"vae_latents", "ref_tokens", "unet_hier_0", "pred_nocs"}
    assert max(errors.values()) <= FIXTURE_ATOL, errors


def test_port_check_notices_one_wrong_weight(fixture_sd):
    # One UNet conv 1 % off (a ResBlock's last conv: no GroupNorm after it rescales the error
    # away) must push the fixture's UNet outputs past the tolerance.
    key = "encoder.unet.unet.diffusion_model.output_blocks.11.0.out_layers.3.weight"
    wrong = {**fixture_sd, key: fixture_sd[key] * np.float32(1.01)}
    errors = fixture_errors(str(FIXTURE_DIR), wrong)
    assert errors["unet_hier_0"] > FIXTURE_ATOL
    assert errors["vae_latents"] <= FIXTURE_ATOL  # the VAE does not read that weight


def test_port_and_flax_model_agree_at_another_size_and_batch():
    # tiny config (not the fixture's widths), batch 3, 128 x 64 (not square); same weights.
    cfg = tiny()
    host = host_init(cfg, seed=3)
    rng = np.random.default_rng(1)
    q = rng.uniform(size=(3, 128, 64, 3)).astype(np.float32)
    r = rng.uniform(size=(3, 128, 64, 7)).astype(np.float32)
    forward = jax.jit(lambda v, q, r: One2Any(cfg).apply(v, q, r, train=False))
    ours = forward(jax.device_put(host), q, r)["pred_nocs_preclip"]
    port = TorchOne2Any(cfg, flax_to_torch_state_dict(host, cfg))
    with torch.inference_mode():
        to_nchw = lambda a: torch.from_numpy(a.transpose(0, 3, 1, 2).copy())  # noqa: E731
        theirs = port.forward(to_nchw(q), to_nchw(r))["pred_nocs_preclip"].numpy()
    theirs = theirs.transpose(0, 2, 3, 1)
    assert np.abs(theirs).max() > 1e-3  # not a degenerate all-zero map
    np.testing.assert_allclose(np.asarray(ours), theirs, rtol=0, atol=1e-4)
