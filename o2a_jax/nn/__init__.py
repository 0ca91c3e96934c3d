"""o2a_jax.nn: layers with PyTorch-parity padding, epsilons and layouts (NHWC activations).

conv (Conv2d, ConvTranspose2d, Linear), norm (GroupNorm, LayerNorm, BatchNorm), attention
(multi-head attention, GEGLU), embedding (timestep and positional tables), resize (nearest and
bilinear upsampling).
"""
