"""Generated DINOv2 hub-layout weights and a numpy float64 reference of the official DINOv2
query features (hub DinoVisionTransformer.get_intermediate_layers(..., reshape=True)[-1] on the
padded, normalised image, then One2Any's grid_sample), written from the torch-layout arrays."""

from __future__ import annotations

import numpy as np
from scipy.special import erf

from o2a_jax.models.config import tiny

MEAN = np.array([0.485, 0.456, 0.406])
STD = np.array([0.229, 0.224, 0.225])
TINY_DINOV2 = dict(
    query_features="vae+dinov2",
    dinov2_embed_dim=32,
    dinov2_depth=2,
    dinov2_num_heads=2,
    dinov2_pos_grid=4,
    conv_impl="xla",
)


def tiny_dinov2(**overrides):
    """The `tiny` model with a 2-block, 32-wide DINOv2 (position table 4 x 4)."""
    return tiny(**{**TINY_DINOV2, **overrides})


def hub_state_dict(cfg, seed: int = 0) -> dict[str, np.ndarray]:
    """Random float32 tensors under the hub's names and shapes, in the hub's order."""
    rng = np.random.default_rng(seed)
    c, p, g = cfg.dinov2_embed_dim, cfg.dinov2_patch_size, cfg.dinov2_pos_grid
    hidden = cfg.dinov2_mlp_ratio * c

    def linear(name, out, inp):
        bound = 1.0 / np.sqrt(inp)
        return {
            f"{name}.weight": rng.uniform(-bound, bound, (out, inp)),
            f"{name}.bias": rng.uniform(-bound, bound, (out,)),
        }

    def norm(name):
        return {
            f"{name}.weight": 1 + 0.2 * rng.normal(size=c),
            f"{name}.bias": 0.1 * rng.normal(size=c),
        }

    bound = 1.0 / np.sqrt(3 * p * p)
    sd = {
        "cls_token": rng.normal(0, 0.5, (1, 1, c)),
        "pos_embed": rng.normal(0, 0.5, (1, 1 + g * g, c)),
        "mask_token": rng.normal(0, 0.5, (1, c)),
        "patch_embed.proj.weight": rng.uniform(-bound, bound, (c, 3, p, p)),
        "patch_embed.proj.bias": rng.uniform(-bound, bound, (c,)),
    }
    for i in range(cfg.dinov2_depth):
        b = f"blocks.{i}"
        sd.update(norm(f"{b}.norm1"))
        sd.update(linear(f"{b}.attn.qkv", 3 * c, c))
        sd.update(linear(f"{b}.attn.proj", c, c))
        sd[f"{b}.ls1.gamma"] = rng.uniform(0.5, 1.5, c)
        sd.update(norm(f"{b}.norm2"))
        sd.update(linear(f"{b}.mlp.fc1", hidden, c))
        sd.update(linear(f"{b}.mlp.fc2", c, hidden))
        sd[f"{b}.ls2.gamma"] = rng.uniform(0.5, 1.5, c)
    sd.update(norm("norm"))
    return {k: v.astype(np.float32) for k, v in sd.items()}


def layer_norm(x, sd, name, eps=1e-6):
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * sd[f"{name}.weight"] + sd[f"{name}.bias"]


def linear(x, sd, name):
    return x @ sd[f"{name}.weight"].astype(np.float64).T + sd[f"{name}.bias"]


def attention_block(x, sd, name, heads):
    """One hub Block on tokens x (B, N, C) float64."""
    b, n, c = x.shape
    qkv = linear(layer_norm(x, sd, f"{name}.norm1"), sd, f"{name}.attn.qkv")
    q, k, v = qkv.reshape(b, n, 3, heads, c // heads).transpose(2, 0, 3, 1, 4)
    logits = (q * (c // heads) ** -0.5) @ k.transpose(0, 1, 3, 2)
    weights = np.exp(logits - logits.max(-1, keepdims=True))
    weights /= weights.sum(-1, keepdims=True)
    a = (weights @ v).transpose(0, 2, 1, 3).reshape(b, n, c)
    x = x + linear(a, sd, f"{name}.attn.proj") * sd[f"{name}.ls1.gamma"]
    h = linear(layer_norm(x, sd, f"{name}.norm2"), sd, f"{name}.mlp.fc1")
    h = 0.5 * h * (1 + erf(h / np.sqrt(2)))
    return x + linear(h, sd, f"{name}.mlp.fc2") * sd[f"{name}.ls2.gamma"]


def patch_embed(image, sd, patch):
    """image (B, H, W, 3) -> (B, H/p, W/p, C): the stride-p conv as a sum over each patch."""
    b, h, w, _ = image.shape
    tiles = image.reshape(b, h // patch, patch, w // patch, patch, 3)
    kernel = sd["patch_embed.proj.weight"].astype(np.float64)  # (C, 3, p, p)
    return np.einsum("bipjqc,ocpq->bijo", tiles, kernel) + sd["patch_embed.proj.bias"]


def cubic(d):
    """Keys' cubic convolution weight (a = -0.75) at distance d."""
    d, a = abs(d), -0.75
    if d <= 1:
        return (a + 2) * d**3 - (a + 3) * d**2 + 1
    if d < 2:
        return a * d**3 - 5 * a * d**2 + 8 * a * d - 4 * a
    return 0.0


def bicubic(table, rows, cols, scale_y, scale_x):
    """torch bicubic (align_corners=False, scale factors given, border-clamped taps) of
    table (G, G, C), one output pixel at a time over its 4 x 4 taps."""
    g = table.shape[0]
    out = np.zeros((rows, cols, table.shape[2]))
    for i in range(rows):
        sy = (i + 0.5) / scale_y - 0.5
        for j in range(cols):
            sx = (j + 0.5) / scale_x - 0.5
            for ty in range(int(np.floor(sy)) - 1, int(np.floor(sy)) + 3):
                for tx in range(int(np.floor(sx)) - 1, int(np.floor(sx)) + 3):
                    weight = cubic(sy - ty) * cubic(sx - tx)
                    out[i, j] += weight * table[min(max(ty, 0), g - 1), min(max(tx, 0), g - 1)]
    return out


def grid_sample(features, points_y, points_x):
    """grid_sample(bilinear, align_corners=True, zero padding) of features (B, H, W, C) at
    normalised coordinates in [-1, 1]: (B, len(points_y), len(points_x), C)."""
    _, h, w, _ = features.shape
    out = np.zeros((features.shape[0], len(points_y), len(points_x), features.shape[3]))
    for i, gy in enumerate(points_y):
        y = (gy + 1) / 2 * (h - 1)
        for j, gx in enumerate(points_x):
            x = (gx + 1) / 2 * (w - 1)
            for yy in (int(np.floor(y)), int(np.floor(y)) + 1):
                for xx in (int(np.floor(x)), int(np.floor(x)) + 1):
                    weight = (1 - abs(y - yy)) * (1 - abs(x - xx))
                    if 0 <= yy < h and 0 <= xx < w:
                        out[:, i, j] += weight * features[:, yy, xx]
    return out


def query_features(query_rgb, sd, cfg):
    """The official DINOv2 features of query_rgb (B, H, W, 3) in [0, 1]: (B, H/32, W/32, C)."""
    p, g, c = cfg.dinov2_patch_size, cfg.dinov2_pos_grid, cfg.dinov2_embed_dim
    b, h, w, _ = query_rgb.shape
    ph, pw = -(-h // p) * p, -(-w // p) * p
    image = np.zeros((b, ph, pw, 3))
    image[:, :h, :w] = query_rgb
    image = (image - MEAN) / STD
    patches = patch_embed(image, sd, p)
    gh, gw = ph // p, pw // p
    pos = sd["pos_embed"][0].astype(np.float64)
    grid = pos[1:].reshape(g, g, c)
    if not gh == gw == g:
        grid = bicubic(grid, gh, gw, (gh + 0.1) / g, (gw + 0.1) / g)
    tokens = np.concatenate(
        [np.broadcast_to(sd["cls_token"] + pos[:1], (b, 1, c)), patches.reshape(b, -1, c)], 1
    )
    tokens = tokens + np.concatenate([np.zeros((1, c)), grid.reshape(-1, c)])[None]
    for i in range(cfg.dinov2_depth):
        tokens = attention_block(tokens, sd, f"blocks.{i}", cfg.dinov2_num_heads)
    tokens = layer_norm(tokens, sd, "norm")[:, 1:].reshape(b, gh, gw, c)
    points_y = np.arange(h // 32) * 32 / ph * 2 - 1
    points_x = np.arange(w // 32) * 32 / pw * 2 - 1
    return grid_sample(tokens, points_y, points_x)
