"""Declarative key tables between the three layouts Stable-Diffusion-1.5 weights come in.

All three are torch state dicts (flat names -> arrays in torch layouts); this module only renames
keys and, in one place, reshapes. It never imports torch or Flax.

1. One2Any (the official model's `state_dict()`, the canonical key space of o2a-jax) and the
   original CompVis/ldm checkpoint (`v1-5-pruned*.ckpt` / `.safetensors`, the `state_dict` of
   LatentDiffusion) differ by a pure prefix substitution (`COMPVIS_TO_ONE2ANY`):

   | CompVis / ldm                        | One2Any                                |
   |--------------------------------------|----------------------------------------|
   | `first_stage_model.encoder.`         | `encoder.encoder_vq.encoder.`          |
   | `first_stage_model.quant_conv.`      | `encoder.encoder_vq.quant_conv.`       |
   | `first_stage_model.post_quant_conv.` | `encoder.encoder_vq.post_quant_conv.`  |
   | `model.diffusion_model.`             | `encoder.unet.unet.diffusion_model.`   |

   (`post_quant_conv` is kept by One2Any but never used by its forward; it is optional.)

   Dropped on purpose (`COMPVIS_IGNORED_PREFIXES`, `COMPVIS_IGNORED_KEYS`): the VAE decoder
   (`first_stage_model.decoder.`, deleted by One2Any), the UNet output head
   (`model.diffusion_model.out.`, deleted), the CLIP text encoder (`cond_stage_model.`), EMA copies
   (`model_ema.`) and the diffusion-schedule buffers (`betas`, `alphas_cumprod`, ...). The UNet
   therefore comes from `model.diffusion_model.*` (in the `*-emaonly` files those are the EMA
   weights already; a file holding both gives the non-EMA ones).

2. The diffusers layout (`vae/diffusion_pytorch_model.safetensors` and
   `unet/diffusion_pytorch_model.safetensors`) renames modules. `diffusers_key_table` lists every
   key pair for a given VAE and UNet configuration. The index arithmetic, with L levels
   (`len(channel_mult)`), R = `num_res_blocks`, level i at downsampling factor ds = 2**i, and
   "attention at level i" meaning ds in `attention_resolutions`:

   VAE (diffusers `encoder.*` <-> ldm `first_stage_model.encoder.*`, leaves weight/bias):
     `conv_in` <-> `conv_in`;
     `down_blocks.{i}.resnets.{j}.(norm1|conv1|norm2|conv2)` <-> `down.{i}.block.{j}.<same>`;
     `down_blocks.{i}.resnets.{j}.conv_shortcut` <-> `down.{i}.block.{j}.nin_shortcut`
       (only where the block changes width: j = 0 and ch_mult[i] != ch_mult[i-1]);
     `down_blocks.{i}.downsamplers.0.conv` <-> `down.{i}.downsample.conv` (i < L-1);
     `mid_block.resnets.{0,1}` <-> `mid.block_{1,2}`;
     `mid_block.attentions.0.group_norm` <-> `mid.attn_1.norm`;
     `mid_block.attentions.0.(to_q|to_k|to_v|to_out.0)` <-> `mid.attn_1.(q|k|v|proj_out)`: a
       Linear weight (out, in) in diffusers, a 1x1 Conv2d weight (out, in, 1, 1) in ldm, so the
       weight is reshaped (exact); older diffusers files name them `query|key|value|proj_attn`,
       accepted on reading;
     `conv_norm_out` <-> `norm_out`; `conv_out` <-> `conv_out`;
     top level `quant_conv` <-> `first_stage_model.quant_conv`, `post_quant_conv` <->
       `first_stage_model.post_quant_conv` (optional); `decoder.*` is ignored.

   UNet (diffusers keys <-> ldm `model.diffusion_model.*`):
     `time_embedding.linear_{1,2}` <-> `time_embed.{0,2}`; `conv_in` <-> `input_blocks.0.0`;
     `down_blocks.{i}.resnets.{j}` <-> `input_blocks.{1 + i(R+1) + j}.0`, j < R;
     `down_blocks.{i}.attentions.{j}` <-> `input_blocks.{1 + i(R+1) + j}.1` (attention levels);
     `down_blocks.{i}.downsamplers.0.conv` <-> `input_blocks.{(i+1)(R+1)}.0.op` (i < L-1);
     `mid_block.resnets.0` <-> `middle_block.0`, `mid_block.attentions.0` <-> `middle_block.1`,
       `mid_block.resnets.1` <-> `middle_block.2`;
     up block u = L-1-i serves level i (deepest first):
     `up_blocks.{u}.resnets.{j}` <-> `output_blocks.{u(R+1) + j}.0`, j <= R;
     `up_blocks.{u}.attentions.{j}` <-> `output_blocks.{u(R+1) + j}.1` (attention levels);
     `up_blocks.{u}.upsamplers.0.conv` <-> `output_blocks.{u(R+1) + R}.{2 if attention else 1}.conv`
       (i > 0);
     `conv_norm_out`, `conv_out` (ldm `out.0`, `out.2`) are ignored (One2Any deletes `out`).
     Inside a ResBlock: `norm1` <-> `in_layers.0`, `conv1` <-> `in_layers.2`, `time_emb_proj` <->
       `emb_layers.1`, `norm2` <-> `out_layers.0`, `conv2` <-> `out_layers.3`, `conv_shortcut` <->
       `skip_connection` (only where input and output widths differ, derived from the widths).
     Inside a SpatialTransformer both layouts use the same names: `norm`, `proj_in`, `proj_out`
       (1x1 convs in SD-1.5: ldm legacy projection and diffusers `use_linear_projection=False`),
       `transformer_blocks.{d}.(norm1|norm2|norm3|attn1.*|attn2.*|ff.net.0.proj|ff.net.2)` with
       `attn*.to_q|to_k|to_v` (weight only) and `attn*.to_out.0`.

   The names were checked against the public diffusers conversion script for original SD
   checkpoints (`convert_ldm_unet_checkpoint` / `convert_ldm_vae_checkpoint`); the SD-1.5 key
   counts (UNet 686 = 682 + 4 `out`, VAE encoder side 110) are asserted in the tests.

Every conversion is total: a key that is neither mapped nor ignored, a required key that is absent
and a shape that the table cannot accept are collected and raised together as one `LayoutError`.
Callers may opt in to dropping further keys with `ignore_prefixes`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:
    from o2a_jax.models.config import ModelConfig

StateDict = dict[str, np.ndarray]
Transform = Literal["identity", "linear_to_conv1x1"]


MAX_LISTED = 40  # offenders per kind spelled out in a message; the attributes hold all


class LayoutError(ValueError):
    """Keys that a layout table cannot place.

    `unknown`, `missing` and `mis_shaped` hold every offender; the message spells out the first
    `MAX_LISTED` of each kind (a wrong-size model otherwise gives a message of hundreds of keys).
    """

    def __init__(
        self,
        what: str,
        *,
        unknown: Sequence[str] = (),
        missing: Sequence[str] = (),
        mis_shaped: Sequence[str] = (),
    ):
        self.unknown = tuple(unknown)
        self.missing = tuple(missing)
        self.mis_shaped = tuple(mis_shaped)
        parts = [f"{what}:"]
        for label, items in (
            (
                "unknown keys (neither mapped nor ignored; pass ignore_prefixes to drop them)",
                unknown,
            ),
            ("missing keys", missing),
            ("mis-shaped keys", mis_shaped),
        ):
            if items:
                shown = ", ".join(items[:MAX_LISTED])
                more = f" ... and {len(items) - MAX_LISTED} more" if len(items) > MAX_LISTED else ""
                parts.append(f"{len(items)} {label}: {shown}{more}")
        super().__init__("\n  ".join(parts))


# --- 1. CompVis / ldm <-> One2Any ---------------------------------------------------------------

COMPVIS_TO_ONE2ANY: tuple[tuple[str, str], ...] = (
    ("first_stage_model.encoder.", "encoder.encoder_vq.encoder."),
    ("first_stage_model.quant_conv.", "encoder.encoder_vq.quant_conv."),
    ("first_stage_model.post_quant_conv.", "encoder.encoder_vq.post_quant_conv."),
    ("model.diffusion_model.", "encoder.unet.unet.diffusion_model."),
)
COMPVIS_IGNORED_PREFIXES: tuple[str, ...] = (
    "first_stage_model.decoder.",
    "model.diffusion_model.out.",
    "cond_stage_model.",
    "model_ema.",
)
COMPVIS_IGNORED_KEYS: frozenset[str] = frozenset(
    {
        "betas",
        "alphas_cumprod",
        "alphas_cumprod_prev",
        "sqrt_alphas_cumprod",
        "sqrt_one_minus_alphas_cumprod",
        "log_one_minus_alphas_cumprod",
        "sqrt_recip_alphas_cumprod",
        "sqrt_recipm1_alphas_cumprod",
        "posterior_variance",
        "posterior_log_variance_clipped",
        "posterior_mean_coef1",
        "posterior_mean_coef2",
        "logvar",
    }
)
ONE2ANY_UNET_PREFIX = "encoder.unet.unet.diffusion_model."
ONE2ANY_SD_PREFIXES: tuple[str, ...] = tuple(dst for _, dst in COMPVIS_TO_ONE2ANY)
# May be absent from a source without error: never used by the One2Any forward.
ONE2ANY_OPTIONAL_PREFIXES: tuple[str, ...] = ("encoder.encoder_vq.post_quant_conv.",)


def _rename(key: str, table: Iterable[tuple[str, str]]) -> str | None:
    for src, dst in table:
        if key.startswith(src):
            return dst + key[len(src) :]
    return None


def _rename_all(
    state_dict: Mapping[str, np.ndarray], table: Sequence[tuple[str, str]], what: str
) -> StateDict:
    """`state_dict` with every key renamed by `table` (in order); keys no prefix of `table`
    maps raise `LayoutError(what)` listing all of them."""
    out: StateDict = {}
    unknown = []
    for key, value in state_dict.items():
        new = _rename(key, table)
        if new is None:
            unknown.append(key)
        else:
            out[new] = value
    if unknown:
        raise LayoutError(what, unknown=unknown)
    return out


def compvis_to_one2any(
    state_dict: Mapping[str, np.ndarray], *, ignore_prefixes: Sequence[str] = ()
) -> StateDict:
    """Rename an original SD-1.5 ldm state dict into One2Any keys (VAE encoder + UNet only).

    Ignored keys (see module docstring, plus `ignore_prefixes`) are dropped; any other key not
    under a mapped prefix raises `LayoutError` listing all of them. Arrays are not copied.
    """
    ignored = COMPVIS_IGNORED_PREFIXES + tuple(ignore_prefixes)
    kept = {
        k: v
        for k, v in state_dict.items()
        if not (k in COMPVIS_IGNORED_KEYS or k.startswith(ignored))
    }
    return _rename_all(kept, COMPVIS_TO_ONE2ANY, "CompVis -> One2Any")


def one2any_to_compvis(state_dict: Mapping[str, np.ndarray]) -> StateDict:
    """Inverse of `compvis_to_one2any` for One2Any VAE/UNet keys; other keys raise LayoutError.

    Select the SD part first with `select_sd_keys` when starting from a whole One2Any state dict.
    """
    inverse = [(dst, src) for src, dst in COMPVIS_TO_ONE2ANY]
    return _rename_all(state_dict, inverse, "One2Any -> CompVis (only VAE/UNet keys map)")


def select_sd_keys(state_dict: Mapping[str, np.ndarray]) -> StateDict:
    """The entries of a One2Any state dict that come from Stable Diffusion (VAE encoder, UNet)."""
    return {k: v for k, v in state_dict.items() if k.startswith(ONE2ANY_SD_PREFIXES)}


def check_against_reference(
    state_dict: Mapping[str, np.ndarray],
    reference: Mapping[str, tuple[int, ...]],
    *,
    what: str,
    optional_prefixes: Sequence[str] = ONE2ANY_OPTIONAL_PREFIXES,
) -> None:
    """Require `state_dict` to hold exactly the keys of `reference` with the same shapes.

    Keys under `optional_prefixes` may be absent. Raises one `LayoutError` listing every unknown,
    missing and mis-shaped key.
    """
    optional = tuple(optional_prefixes)
    unknown = [k for k in state_dict if k not in reference]
    missing = [k for k in reference if k not in state_dict and not k.startswith(optional)]
    mis_shaped = [
        f"{k} {tuple(v.shape)} (expected {tuple(reference[k])})"
        for k, v in state_dict.items()
        if k in reference and tuple(v.shape) != tuple(reference[k])
    ]
    if unknown or missing or mis_shaped:
        raise LayoutError(what, unknown=unknown, missing=missing, mis_shaped=mis_shaped)


# --- 2. diffusers <-> CompVis / ldm -------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class KeyPair:
    """One tensor in both layouts.

    `diffusers` is the key inside the component's own file (`vae/` or `unet/`); `compvis` is the
    full ldm key (with `first_stage_model.` / `model.diffusion_model.`); `transform` says how the
    diffusers array becomes the ldm one (`linear_to_conv1x1`: (out, in) -> (out, in, 1, 1)).
    """

    component: Literal["vae", "unet"]
    diffusers: str
    compvis: str
    transform: Transform = "identity"
    optional: bool = False


DIFFUSERS_VAE_IGNORED_PREFIXES: tuple[str, ...] = ("decoder.",)
DIFFUSERS_UNET_IGNORED_PREFIXES: tuple[str, ...] = ("conv_norm_out.", "conv_out.")
# Names of the VAE mid-block attention in diffusers files written before the attention rewrite.
_LEGACY_VAE_ATTENTION = {"query": "to_q", "key": "to_k", "value": "to_v", "proj_attn": "to_out.0"}
_VAE_MID_ATTN = "encoder.mid_block.attentions.0."

_WB = ("weight", "bias")


def _module(
    component: Literal["vae", "unet"],
    d_prefix: str,
    c_prefix: str,
    leaves: Iterable[tuple[str, str]],
    *,
    transform: Transform = "identity",
    optional: bool = False,
    params: Sequence[str] = _WB,
) -> list[KeyPair]:
    pairs = []
    for d_leaf, c_leaf in leaves:
        for p in params:
            t = transform if p == "weight" else "identity"
            pairs.append(
                KeyPair(
                    component, f"{d_prefix}{d_leaf}.{p}", f"{c_prefix}{c_leaf}.{p}", t, optional
                )
            )
    return pairs


def _vae_resnet(d_prefix: str, c_prefix: str, shortcut: bool) -> list[KeyPair]:
    leaves = [(n, n) for n in ("norm1", "conv1", "norm2", "conv2")]
    if shortcut:
        leaves.append(("conv_shortcut", "nin_shortcut"))
    return _module("vae", d_prefix, c_prefix, leaves)


def _unet_resnet(d_prefix: str, c_prefix: str, shortcut: bool) -> list[KeyPair]:
    leaves = [
        ("norm1", "in_layers.0"),
        ("conv1", "in_layers.2"),
        ("time_emb_proj", "emb_layers.1"),
        ("norm2", "out_layers.0"),
        ("conv2", "out_layers.3"),
    ]
    if shortcut:
        leaves.append(("conv_shortcut", "skip_connection"))
    return _module("unet", d_prefix, c_prefix, leaves)


def _unet_transformer(d_prefix: str, c_prefix: str, depth: int) -> list[KeyPair]:
    pairs = _module("unet", d_prefix, c_prefix, [(n, n) for n in ("norm", "proj_in")])
    for d in range(depth):
        block = f"transformer_blocks.{d}."
        same = [(block + n, block + n) for n in ("norm1", "norm2", "norm3")]
        same += [(f"{block}attn{a}.to_out.0",) * 2 for a in (1, 2)]
        same += [(block + "ff.net.0.proj",) * 2, (block + "ff.net.2",) * 2]
        pairs += _module("unet", d_prefix, c_prefix, same)
        qkv = [(f"{block}attn{a}.to_{x}",) * 2 for a in (1, 2) for x in "qkv"]
        pairs += _module("unet", d_prefix, c_prefix, qkv, params=("weight",))
    pairs += _module("unet", d_prefix, c_prefix, [("proj_out", "proj_out")])
    return pairs


def vae_encoder_key_pairs(config: ModelConfig) -> list[KeyPair]:
    """Key pairs of the VAE encoder, quant_conv and (optional) post_quant_conv.

    Uses `config.vae_ch_mult` and `config.vae_num_res_blocks`. diffusers' encoder blocks have no
    attention, so a config with `vae_attn_resolutions` raises ValueError.
    """
    mults = tuple(config.vae_ch_mult)
    nrb = config.vae_num_res_blocks
    if config.vae_attn_resolutions:
        raise ValueError(
            "config.vae_attn_resolutions: the diffusers VAE encoder has no per-level attention; "
            f"expected (), got {config.vae_attn_resolutions}"
        )
    d, c = "encoder.", "first_stage_model.encoder."
    pairs = _module("vae", d, c, [("conv_in", "conv_in")])
    prev = 1  # conv_in outputs ch * 1 channels
    for i, mult in enumerate(mults):
        for j in range(nrb):
            shortcut = (prev if j == 0 else mult) != mult
            pairs += _vae_resnet(
                f"{d}down_blocks.{i}.resnets.{j}.", f"{c}down.{i}.block.{j}.", shortcut
            )
        prev = mult
        if i != len(mults) - 1:
            pairs += _module(
                "vae",
                f"{d}down_blocks.{i}.downsamplers.0.",
                f"{c}down.{i}.downsample.",
                [("conv",) * 2],
            )
    for k in range(2):
        pairs += _vae_resnet(f"{d}mid_block.resnets.{k}.", f"{c}mid.block_{k + 1}.", False)
    attn = [("group_norm", "norm")]
    pairs += _module("vae", _VAE_MID_ATTN, f"{c}mid.attn_1.", attn)
    proj = [("to_q", "q"), ("to_k", "k"), ("to_v", "v"), ("to_out.0", "proj_out")]
    pairs += _module("vae", _VAE_MID_ATTN, f"{c}mid.attn_1.", proj, transform="linear_to_conv1x1")
    pairs += _module("vae", d, c, [("conv_norm_out", "norm_out"), ("conv_out", "conv_out")])
    pairs += _module("vae", "", "first_stage_model.", [("quant_conv", "quant_conv")])
    pairs += _module("vae", "", "first_stage_model.", [("post_quant_conv",) * 2], optional=True)
    return pairs


def unet_key_pairs(config: ModelConfig) -> list[KeyPair]:
    """Key pairs of the UNet without its output head (`out.*` / `conv_norm_out`, `conv_out`).

    Uses `config.unet_channel_mult`, `unet_num_res_blocks`, `unet_attention_resolutions` and
    `unet_transformer_depth`. Widths are tracked in units of model_channels to decide where a
    ResBlock has a 1x1 shortcut, exactly as ldm's UNetModel builds it (skip widths pushed on the
    way down, popped on the way up).
    """
    mults = tuple(config.unet_channel_mult)
    nrb = config.unet_num_res_blocks
    attn_ds = set(config.unet_attention_resolutions)
    depth = config.unet_transformer_depth
    n_levels = len(mults)
    c = "model.diffusion_model."
    pairs = _module("unet", "", f"{c}time_embed.", [("time_embedding.linear_1", "0")])
    pairs += _module("unet", "", f"{c}time_embed.", [("time_embedding.linear_2", "2")])
    pairs += _module("unet", "", f"{c}input_blocks.0.", [("conv_in", "0")])
    width = 1
    skips = [width]
    for i, mult in enumerate(mults):
        has_attn = 2**i in attn_ds
        for j in range(nrb):
            n = 1 + i * (nrb + 1) + j
            d_res, c_blk = f"down_blocks.{i}.resnets.{j}.", f"{c}input_blocks.{n}."
            pairs += _unet_resnet(d_res, c_blk + "0.", width != mult)
            width = mult
            if has_attn:
                pairs += _unet_transformer(f"down_blocks.{i}.attentions.{j}.", c_blk + "1.", depth)
            skips.append(width)
        if i != n_levels - 1:
            n = (i + 1) * (nrb + 1)
            down = [("conv", "op")]
            pairs += _module(
                "unet", f"down_blocks.{i}.downsamplers.0.", f"{c}input_blocks.{n}.0.", down
            )
            skips.append(width)
    pairs += _unet_resnet("mid_block.resnets.0.", f"{c}middle_block.0.", False)
    pairs += _unet_transformer("mid_block.attentions.0.", f"{c}middle_block.1.", depth)
    pairs += _unet_resnet("mid_block.resnets.1.", f"{c}middle_block.2.", False)
    for u, i in enumerate(reversed(range(n_levels))):
        mult, has_attn = mults[i], 2**i in attn_ds
        for j in range(nrb + 1):
            n = u * (nrb + 1) + j
            c_blk = f"{c}output_blocks.{n}."
            in_width = width + skips.pop()
            pairs += _unet_resnet(f"up_blocks.{u}.resnets.{j}.", c_blk + "0.", in_width != mult)
            width = mult
            if has_attn:
                pairs += _unet_transformer(f"up_blocks.{u}.attentions.{j}.", c_blk + "1.", depth)
            if i != 0 and j == nrb:
                up = f"{c_blk}{2 if has_attn else 1}."
                pairs += _module("unet", f"up_blocks.{u}.upsamplers.0.", up, [("conv",) * 2])
    return pairs


def diffusers_key_table(config: ModelConfig) -> tuple[KeyPair, ...]:
    """Every VAE-encoder and UNet tensor as a (diffusers, CompVis) key pair, in ldm order."""
    return tuple(vae_encoder_key_pairs(config) + unet_key_pairs(config))


def _apply(array: np.ndarray, transform: Transform, inverse: bool) -> np.ndarray | None:
    """The transformed array, or None when its shape is not what the transform accepts."""
    if transform == "identity":
        return array
    if inverse:  # ldm (out, in, 1, 1) -> diffusers (out, in)
        if array.ndim != 4 or array.shape[2:] != (1, 1):
            return None
        return array.reshape(array.shape[:2])
    if array.ndim != 2:
        return None
    return array.reshape(array.shape + (1, 1))


def diffusers_to_compvis(
    vae_state_dict: Mapping[str, np.ndarray],
    unet_state_dict: Mapping[str, np.ndarray],
    config: ModelConfig,
    *,
    ignore_prefixes: Sequence[str] = (),
) -> StateDict:
    """Rename the diffusers VAE and UNet files' state dicts into ldm (CompVis) keys.

    Args:
      vae_state_dict: the keys of `vae/diffusion_pytorch_model.safetensors` (decoder ignored).
      unet_state_dict: the keys of `unet/diffusion_pytorch_model.safetensors` (output head ignored).
      config: the model config whose VAE/UNet layer counts the key table is derived from.
      ignore_prefixes: more diffusers keys to drop (applied to both files).

    Returns:
      ldm-named arrays (`first_stage_model.*`, `model.diffusion_model.*`); VAE attention weights
      are reshaped (out, in) -> (out, in, 1, 1), everything else is passed through uncopied.

    Raises:
      LayoutError: listing every unknown, missing and mis-shaped key of both files.
    """
    table = diffusers_key_table(config)
    by_name = {(p.component, p.diffusers): p for p in table}
    sources = {
        "vae": (_legacy_vae_names(vae_state_dict), DIFFUSERS_VAE_IGNORED_PREFIXES),
        "unet": (dict(unet_state_dict), DIFFUSERS_UNET_IGNORED_PREFIXES),
    }
    out: StateDict = {}
    unknown, missing, mis_shaped = [], [], []
    for component, (sd, ignored) in sources.items():
        ignored = ignored + tuple(ignore_prefixes)
        for key, value in sd.items():
            pair = by_name.get((component, key))
            if pair is None:
                if not key.startswith(ignored):
                    unknown.append(f"{component}/{key}")
                continue
            converted = _apply(value, pair.transform, inverse=False)
            if converted is None:
                mis_shaped.append(f"{component}/{key} {value.shape} (expected a 2-D Linear weight)")
            else:
                out[pair.compvis] = converted
    for pair in table:
        if not pair.optional and pair.diffusers not in sources[pair.component][0]:
            missing.append(f"{pair.component}/{pair.diffusers}")
    if unknown or missing or mis_shaped:
        raise LayoutError(
            "diffusers -> CompVis", unknown=unknown, missing=missing, mis_shaped=mis_shaped
        )
    return out


def compvis_to_diffusers(
    state_dict: Mapping[str, np.ndarray], config: ModelConfig
) -> tuple[StateDict, StateDict]:
    """Inverse of `diffusers_to_compvis`: ldm VAE-encoder/UNet keys -> (vae file, unet file).

    Ignored ldm keys (decoder, `out`, text encoder, schedule) are dropped; other keys outside the
    table, missing required keys and attention weights that are not (out, in, 1, 1) raise one
    `LayoutError`. The VAE decoder and UNet output head are not written.
    """
    table = diffusers_key_table(config)
    by_name = {p.compvis: p for p in table}
    files: dict[str, StateDict] = {"vae": {}, "unet": {}}
    unknown, mis_shaped = [], []
    for key, value in state_dict.items():
        pair = by_name.get(key)
        if pair is None:
            if not (key in COMPVIS_IGNORED_KEYS or key.startswith(COMPVIS_IGNORED_PREFIXES)):
                unknown.append(key)
            continue
        converted = _apply(value, pair.transform, inverse=True)
        if converted is None:
            mis_shaped.append(f"{key} {value.shape} (expected (out, in, 1, 1))")
        else:
            files[pair.component][pair.diffusers] = converted
    missing = [p.compvis for p in table if not p.optional and p.compvis not in state_dict]
    if unknown or missing or mis_shaped:
        raise LayoutError(
            "CompVis -> diffusers", unknown=unknown, missing=missing, mis_shaped=mis_shaped
        )
    return files["vae"], files["unet"]


def _legacy_vae_names(state_dict: Mapping[str, np.ndarray]) -> StateDict:
    """Rename `query|key|value|proj_attn` of the VAE mid attention to the current diffusers names.

    A file that holds both spellings of one tensor raises LayoutError (which one is meant?).
    """
    out: StateDict = {}
    duplicated = []
    for key, value in state_dict.items():
        new = key
        if key.startswith(_VAE_MID_ATTN):
            module, _, param = key[len(_VAE_MID_ATTN) :].rpartition(".")
            if module in _LEGACY_VAE_ATTENTION:
                new = f"{_VAE_MID_ATTN}{_LEGACY_VAE_ATTENTION[module]}.{param}"
        if new in out:
            duplicated.append(f"vae/{key} (also given as vae/{new})")
        out[new] = value
    if duplicated:
        raise LayoutError("diffusers VAE: legacy and current attention names", unknown=duplicated)
    return out
