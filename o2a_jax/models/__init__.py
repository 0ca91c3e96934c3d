"""o2a_jax.models: One2Any in Flax Linen (NHWC), module tree mirroring the official torch model.

config (ModelConfig + presets), vae_encoder, unet, ref_encoder (ROE), heads (fusion, decoder,
ROC head), one2any (composed model, input checks), structure (abstract shapes, host init).
"""
