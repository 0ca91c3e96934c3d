"""Torch state-dict key <-> Flax variable path rules for One2Any (declarative; no torch import).

A torch key is `<module path>.<leaf>`. The module path maps to a Flax module path by
  1. the longest matching prefix in `PREFIX_RULES` (torch module prefix -> Flax path), then
  2. Linen's list naming for the remainder: a numeric token joins the previous name with "_"
     (`input_blocks.1.1.transformer_blocks.0.attn2.to_k` -> `input_blocks_1_1/transformer_blocks_0/
     attn2/to_k`; `last_layer_nocs.0` -> `roc_head/layers_0`).
The leaf (`weight`, `bias`, `running_mean`, ...) maps to a Flax leaf according to the Flax module
type found at the target path (see `torch_layout.py`), never from the tensor rank.

The inverse splits `_<digits>` suffixes back into tokens, except for the torch attribute names
listed in `LITERAL_NAMES` (the VAE's `mid.block_1`, `mid.attn_1`, `mid.block_2`).

Keys that carry no model parameter are listed explicitly: `IGNORED_PREFIXES` (never used by the
forward), `IGNORED_LEAVES` (bookkeeping buffers) and `CONSTANT_BUFFERS` (deterministic tables the
model recomputes; the converter verifies their values).
"""

from __future__ import annotations

import re

SEP = "/"

# torch module prefix -> Flax module path (top-level names are fixed project-wide).
PREFIX_RULES: tuple[tuple[str, str], ...] = (
    ("encoder.encoder_vq.encoder", "vae/encoder"),
    ("encoder.encoder_vq.quant_conv", "vae/quant_conv"),
    ("encoder.unet.unet.diffusion_model", "unet"),
    ("encoder.layer1", "fusion/layer1"),
    ("encoder.layer2", "fusion/layer2"),
    ("encoder.out_layer", "fusion/out_layer"),
    ("text_adapter", "ref_encoder"),
    ("decoder", "decoder"),
    ("last_layer_nocs", "roc_head/layers"),
    ("dino", "dino"),  # the DINOv2 ViT of query_features="vae+dinov2" (hub key names below)
)

# Present in the official state dict, unused by the forward.
IGNORED_PREFIXES: tuple[str, ...] = (
    "encoder.encoder_vq.post_quant_conv.",
    "dino.mask_token",  # DINOv2's masked-token embedding, used in its own training only
)
# BatchNorm's step counter (unused with a fixed momentum).
IGNORED_LEAVES: tuple[str, ...] = ("num_batches_tracked",)
# Deterministic buffers: torch key -> description; checked against the model's own table.
CONSTANT_BUFFERS: dict[str, str] = {
    "text_adapter.pos_embed.pe": "(1, roe_pos_max_len, roe_text_dim) sinusoidal table",
}
# Flax parent path -> child names that are torch attribute names ending in _<digits>.
LITERAL_NAMES: dict[str, tuple[str, ...]] = {
    "vae/encoder/mid": ("block_1", "attn_1", "block_2"),
}

_SUFFIX = re.compile(r"^(.*?)((?:_\d+)+)$")


def split_key(key: str) -> tuple[str, str]:
    """'a.b.weight' -> ('a.b', 'weight')."""
    module, _, leaf = key.rpartition(".")
    if not module:
        raise KeyError(f"torch key {key!r} has no module path")
    return module, leaf


def ignore_reason(key: str, extra_prefixes: tuple[str, ...] = ()) -> str | None:
    """Why `key` is skipped by the converter, or None when it must be mapped."""
    for p in IGNORED_PREFIXES:
        if key.startswith(p):
            return f"unused by the forward ({p}*)"
    for p in extra_prefixes:
        if key.startswith(p):
            return f"ignored on request ({p}*)"
    if split_key(key)[1] in IGNORED_LEAVES:
        return "BatchNorm num_batches_tracked"
    return None


def torch_module_to_flax(module: str) -> str:
    """Torch module path ('encoder.layer1.0') -> Flax module path ('fusion/layer1_0')."""
    tokens = module.split(".")
    best = None
    for torch_prefix, flax_prefix in PREFIX_RULES:
        n = torch_prefix.count(".") + 1
        if tokens[:n] == torch_prefix.split(".") and (best is None or n > best[0]):
            best = (n, flax_prefix)
    if best is None:
        raise KeyError(f"torch module {module!r} matches no prefix rule")
    n, flax_prefix = best
    segments = flax_prefix.split(SEP)
    for tok in tokens[n:]:
        if tok.isdigit():
            segments[-1] += f"_{tok}"
        else:
            segments.append(tok)
    return SEP.join(segments)


def flax_module_to_torch(path: str) -> str:
    """Inverse of `torch_module_to_flax`."""
    segments = path.split(SEP)
    tokens: list[str] = []
    for i, seg in enumerate(segments):
        parent = SEP.join(segments[:i])
        m = _SUFFIX.match(seg)
        if m and seg not in LITERAL_NAMES.get(parent, ()):
            tokens.append(m.group(1))
            tokens.extend(m.group(2)[1:].split("_"))
        else:
            tokens.append(seg)
    best = None
    for torch_prefix, flax_prefix in PREFIX_RULES:
        ftoks = flax_prefix.split(SEP)
        if tokens[: len(ftoks)] == ftoks and (best is None or len(ftoks) > len(best[0])):
            best = (ftoks, torch_prefix)
    if best is None:
        raise KeyError(f"Flax module path {path!r} matches no prefix rule")
    ftoks, torch_prefix = best
    return ".".join([torch_prefix, *tokens[len(ftoks) :]])


# Registration order of torch child modules and tensors, as siblings appear in the official
# state dict (torch lists a module's parameters, then its buffers, then its children in the
# order they were assigned in __init__). Only the relative order of siblings matters.
TORCH_ORDER: tuple[str, ...] = (
    # One2Any, OV9DEncoder, AutoencoderKL, UNetWrapper / DiffusionWrapper
    "encoder", "text_adapter", "decoder", "dino", "last_layer_nocs",
    "layer1", "layer2", "out_layer", "encoder_vq", "unet", "diffusion_model",
    "quant_conv", "post_quant_conv",
    # ldm Encoder and its blocks
    "conv_in", "down", "mid", "norm_out", "conv_out",
    "block", "attn", "downsample", "block_1", "attn_1", "block_2",
    "attn1", "ff", "attn2", "norm1", "conv1", "bn1", "norm2", "conv2", "bn2", "norm3",
    "nin_shortcut", "norm", "q", "k", "v", "proj_in", "transformer_blocks", "proj_out",
    # ldm UNetModel and its blocks
    "time_embed", "input_blocks", "middle_block", "output_blocks",
    "in_layers", "emb_layers", "out_layers", "skip_connection", "op", "conv",
    "to_q", "to_k", "to_v", "to_out", "net", "proj",
    # TextAdapterDepth, Decoder
    "cond_encoder", "pos_embed", "deconv_layers", "conv_layers",
    # tensors
    "weight", "bias", "running_mean", "running_var", "num_batches_tracked", "pe",
)  # fmt: skip
# The same below `dino` (the DINOv2 hub model: its parameters, then patch_embed, blocks, norm).
DINOV2_ORDER: tuple[str, ...] = (
    "cls_token", "pos_embed", "mask_token", "patch_embed", "blocks", "norm",
    "norm1", "attn", "ls1", "norm2", "mlp", "ls2", "qkv", "proj", "fc1", "fc2",
    "weight", "bias", "gamma",
)  # fmt: skip
_RANK = {name: i for i, name in enumerate(TORCH_ORDER)}
_DINOV2_RANK = {name: i for i, name in enumerate(DINOV2_ORDER)}


def official_order_key(key: str) -> tuple[tuple[int, int], ...]:
    """Sort key that reproduces the official state-dict order (KeyError on unknown names)."""
    head, *rest = key.split(".")
    ranks = _DINOV2_RANK if head == "dino" else _RANK
    return ((1, _RANK[head]),) + tuple((0, int(t)) if t.isdigit() else (1, ranks[t]) for t in rest)
