"""Compile-only TPU checks on this CPU host (libtpu, dev extra; o2a_jax.tpu_compile).

Protects: the model lowered for TPU devices runs XLA's convolution for every model conv (no
CPU algorithm on an accelerator: one `stablehlo.convolution` per Conv2d / ConvTranspose2d,
counted before compiling, since the TPU compiler itself turns dots into convolutions), and
every sd15 conv shape resolves to "xla" under "auto" for a TPU; an explicit "cpu_tuned" is
honoured there (fewer native convolutions); the real train step compiles for v5e:2x2, fits
its HBM, and the compiled program keeps the state shardings the step declares (ZeRO-2 moments
split over `data`).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import pytest

from o2a_jax import tpu_compile
from o2a_jax.experiment import load_experiment
from o2a_jax.hardware import tpu_generation
from o2a_jax.nn import conv as conv_module
from o2a_jax.nn.conv import Conv2d
from o2a_jax.nn.kernel_policy import ConvPolicy

TOPOLOGY = "v5e:2x2"


@pytest.fixture(scope="module")
def v5e_devices():
    return tpu_compile.tpu_devices(TOPOLOGY)


def _recording_convs(calls: list):
    """An interceptor recording (module, input shape) of every Conv2d call."""

    def intercept(next_fun, args, kwargs, context):
        if isinstance(context.module, Conv2d) and context.method_name == "__call__":
            calls.append((context.module, tuple(args[0].shape)))
        return next_fun(*args, **kwargs)

    return intercept


def _pads(padding):
    return conv_module.padding_pairs(padding)


@pytest.mark.slow
def test_sd15_forward_for_tpu_has_one_native_convolution_per_model_conv(v5e_devices):
    cfg = load_experiment("sd15")[1]
    calls: list = []
    with nn.intercept_methods(_recording_convs(calls)):
        lowered = tpu_compile.forward_program(cfg, v5e_devices, 1)
    text = lowered.as_text()
    assert tpu_compile.count_ops(text, "convolution") == tpu_compile.model_convolutions(cfg)
    assert len(calls) > 100
    cpu_choices = set()
    for module, x_shape in calls:
        assert module.conv_policy.impl == "xla", module.path  # resolved for the TPU devices
        k = module.kernel_size
        x = jax.ShapeDtypeStruct(x_shape, jnp.float32)
        kernel = jax.ShapeDtypeStruct((k, k, x_shape[-1], module.features), jnp.float32)
        args = (x, kernel, module.stride, _pads(module.padding))
        assert conv_module.conv_algorithm(*args, policy=ConvPolicy("auto").resolved("tpu")) == (
            "xla"
        )
        cpu_choices.add(conv_module.conv_algorithm(*args, policy=ConvPolicy("cpu_tuned")))
    # the same shapes on the cpu backend take the CPU algorithms: the table is not trivial
    assert {"winograd2", "im2col", "matmul"} <= cpu_choices


def test_explicit_cpu_tuned_is_kept_on_tpu_and_replaces_native_convolutions(v5e_devices):
    cfg = load_experiment("tiny")[1]
    auto = tpu_compile.forward_program(cfg, v5e_devices, 1).as_text()
    forced = dataclasses.replace(cfg, model=cfg.model.replace(conv_impl="cpu_tuned"))
    tuned = tpu_compile.forward_program(forced, v5e_devices, 1).as_text()
    n = tpu_compile.model_convolutions(cfg)
    assert tpu_compile.count_ops(auto, "convolution") == n
    assert tpu_compile.count_ops(tuned, "convolution") < n


def _small_config():
    """`tiny` with one UNet attention level and 4 symmetry slots: every module type, a short
    TPU compile (the generator then makes no symmetric objects: 4 slots cannot hold a
    continuous symmetry; only the shapes are used here)."""
    cfg = load_experiment("tiny")[1]
    synthetic = dataclasses.replace(cfg.data.synthetic, symmetric_fraction=0.0)
    return dataclasses.replace(
        cfg,
        model=cfg.model.replace(unet_attention_resolutions=(4,)),
        data=dataclasses.replace(cfg.data, max_symmetries=4, synthetic=synthetic),
    )


@pytest.mark.slow
def test_train_step_compiles_for_v5e_fits_and_keeps_the_declared_state_shardings(v5e_devices):
    cfg = _small_config()
    lowered, declared = tpu_compile.train_step_program(cfg, v5e_devices, 2)
    compiled, figures = tpu_compile.compile_and_analyse(lowered, tpu_generation(TOPOLOGY), 2)
    assert figures["fits"] and 0 < figures["peak_gib"] < 1.0
    assert figures["flops"] > 0 and figures["bytes_accessed"] > 0

    def specs(tree):
        return jax.tree.map(lambda s: (s.spec, s.mesh.shape_tuple), tree)

    state_in = compiled.input_shardings[0][0]
    state_out = compiled.output_shardings[0]
    assert specs(state_in) == specs(declared)
    assert specs(state_out) == specs(declared)
    moments = [
        s.spec
        for s in jax.tree.leaves(declared.opt_state)
        if s.spec != jax.sharding.PartitionSpec()
    ]
    assert moments, "ZeRO-2: some AdamW moments must be split over the chips"


HAND_WRITTEN_HLO = """HloModule step, entry_computation_layout={()->()}

%fused (p0: f32[8,128]) -> f32[8,128] {
  %p0 = f32[8,128]{1,0:T(8,128)} parameter(0)
  ROOT %m = f32[8,128]{1,0:T(8,128)} multiply(%p0, %p0)
}

%body (p: (s32[], f32[8,128])) -> (s32[], f32[8,128]) {
  %p = (s32[]{:T(128)}, f32[8,128]{1,0:T(8,128)}) parameter(0)
  %i = s32[]{:T(128)} get-tuple-element(%p), index=0
  %x = f32[8,128]{1,0:T(8,128)} get-tuple-element(%p), index=1
  %y = f32[8,128]{1,0:T(8,128)} fusion(%x), kind=kLoop, calls=%fused, metadata={op_name="jit(step)/shard_map/jvp(One2Any)/unet/block/mul"}
  ROOT %t = (s32[]{:T(128)}, f32[8,128]{1,0:T(8,128)}) tuple(%i, %y)
}

%cond (q: (s32[], f32[8,128])) -> pred[] {
  %q = (s32[]{:T(128)}, f32[8,128]{1,0:T(8,128)}) parameter(0)
  ROOT %c = pred[]{:T(128)} constant(true)
}

ENTRY %main (a: f32[8,128], w: f32[128,128]) -> (s32[], f32[8,128]) {
  %a = f32[8,128]{1,0:T(8,128)} parameter(0)
  %w = f32[128,128]{1,0:T(8,128)} parameter(1)
  %cs = (f32[128,128]{1,0:T(8,128)S(1)}, f32[128,128]{1,0:T(8,128)}, u32[]{:S(2)}) copy-start(%w)
  %cd = f32[128,128]{1,0:T(8,128)S(1)} copy-done(%cs)
  %d = f32[8,128]{1,0:T(8,128)} convolution(%a, %cd), dim_labels=bf_io->bf, metadata={op_name="jit(step)/shard_map/unet/conv/dot_general"}
  %joined = f32[128,128]{1,0:T(8,128)S(1)} custom-call(%cd), custom_call_target="ConcatBitcast"
  %zero = s32[]{:T(128)} constant(0)
  %init = (s32[]{:T(128)}, f32[8,128]{1,0:T(8,128)}) tuple(%zero, %d)
  ROOT %loop = (s32[]{:T(128)}, f32[8,128]{1,0:T(8,128)}) while(%init), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"3"}}
}
"""  # noqa: E501 (HLO lines as the compiler prints them)


def test_hlo_traffic_counts_operands_outputs_loops_and_memory_spaces():
    """Hand-derived: the prefetch reads w (128 x 128 f32 = 65536 B) from HBM and writes it on
    chip (S(1)); the convolution reads a (4096 B, HBM) and the on-chip w, writes 4096 B; the
    loop body's fusion reads and writes 4096 B, 3 trips; copy-done, tuples, parameters and the
    TPU's in-place ConcatBitcast move nothing."""
    traffic = tpu_compile.hlo_traffic(HAND_WRITTEN_HLO, depth=2)
    assert traffic.hbm_bytes == 65536 + 4096 + 4096 + 3 * 8192
    assert traffic.on_chip_bytes == 65536 + 65536
    assert traffic.by_scope == {
        "(no scope)": (65536, 65536),
        "unet/conv": (8192, 65536),
        "unet/block": (3 * 8192, 0),
    }
    with pytest.raises(ValueError, match="no ENTRY"):
        tpu_compile.hlo_traffic("HloModule empty\n")


def test_hlo_traffic_sums_the_same_bytes_by_operation_kind():
    """The hand-written module by kind: the op_name-less prefetch, the shard_map convolution
    outside the model, the model forward's loop fusion (3 trips); kinds add up to the total."""
    traffic = tpu_compile.hlo_traffic(HAND_WRITTEN_HLO, depth=2)
    assert traffic.by_kind == {
        "(no metadata): copy / prefetch": (65536, 65536),
        "loss and per-device work: compute": (8192, 65536),
        "model forward: compute": (3 * 8192, 0),
        "(no metadata): compute": (0, 0),
    }
    assert sum(h for h, _ in traffic.by_kind.values()) == traffic.hbm_bytes


@pytest.mark.parametrize(
    ("op", "op_name", "root", "kind"),
    [
        ("fusion", "jit(s)/shard_map/transpose(jvp(One2Any))/unet/x", "convert",
         "model backward: dtype cast"),
        ("fusion", "jit(s)/shard_map/jvp(One2Any)/vae/conv", "add", "model forward: compute"),
        ("reduce-scatter", "jit(s)/shard_map/reduce_scatter", None,
         "loss and per-device work: collective"),
        ("all-gather-start", "jit(s)/add", None, "update, norms, skip guard: collective"),
        ("fusion", "jit(s)/jit(_where)/select_n", "select", "update, norms, skip guard: compute"),
        ("slice-start", "", None, "(no metadata): copy / prefetch"),
    ],
)  # fmt: skip
def test_operation_kind_names_the_part_of_the_step_and_the_class(op, op_name, root, kind):
    assert tpu_compile.operation_kind(op, op_name, root) == kind
