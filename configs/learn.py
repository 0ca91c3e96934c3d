"""From-scratch learning config of benchmarks/learn_synthetic.py: a widened `tiny` at 64 x 64.

COMMAND: python benchmarks/learn_synthetic.py            (same as: --config configs/learn)
         python train.py --config configs/learn          (the same training, 1000 steps)

Model: `tiny` with a 64-wide UNet (4 heads), 64-wide reference tokens and a 128-wide fusion
output (the fused map is 2 x 2 at 64 px, so its width carries the whole ROC map).

Training from random weights: the official recipe fine-tunes a pretrained SD-1.5 VAE + UNet
(VAE frozen, UNet lr x 0.01); from random weights a frozen VAE would leave the query only a
random 4-channel latent at 1/8 scale and a UNet at lr x 0.01 (it carries the cross-attention to
the reference) would barely move, so both train at the full, constant rate.

Pairs: 300 procedural objects (225 train / 75 held out), no symmetric objects (so the mean
rotation error needs no symmetry handling), clean scenes (no background texture, distractors or
occluders), reference and query seen along the same viewing direction at different distances
and camera rolls of +-45 deg each. The relative rotation is then the roll difference (up to
90 deg), which the model can only get from the reference. Measured on the 2-core CI-class CPU
(benchmarks/learn_synthetic.py defaults: 20 minutes, 3165 steps, 128 held-out pairs): mean
rotation error 14.5 deg against the identity baseline's 32.0 deg, ADD(S)-0.1d 0.68 vs 0.40.
Harder pairs (views 0-30 deg apart plus +-60 deg roll, or the cluttered default scenes) do not
learn within such a budget: the model predicts the query-independent mean map and stays at the
baseline's error.
"""

import dataclasses

from configs.tiny import get_config as tiny_config
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.models.config import tiny

WIDTH = 64


def get_config() -> ExperimentConfig:
    cfg = tiny_config()
    model = tiny(
        unet_model_channels=WIDTH,
        unet_num_heads=4,
        unet_context_dim=WIDTH,
        roe_text_dim=WIDTH,
        fusion_ldm_prior=(WIDTH, WIDTH, 2 * WIDTH),
        fusion_out_dim=2 * WIDTH,
    )
    synthetic = dataclasses.replace(
        cfg.data.synthetic,
        num_objects=300,
        symmetric_fraction=0.0,
        background="none",
        num_distractors=0,
        occluders=False,
        view_angle_min_deg=0.0,
        view_angle_max_deg=0.0,
        inplane_max_deg=45.0,
    )
    train = dataclasses.replace(
        cfg.train,
        steps=1000,
        schedule="constant",
        max_lr=1e-3,
        min_lr=1e-3,
        warmup_steps=0,
        unet_lr_scale=1.0,
        freeze_vae=False,
        log_every=20,
        checkpoint_every=250,
    )
    return dataclasses.replace(
        cfg, model=model, data=dataclasses.replace(cfg.data, synthetic=synthetic), train=train
    )
