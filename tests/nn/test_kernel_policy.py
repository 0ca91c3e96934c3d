"""The conv kernel policy (o2a_jax.nn.kernel_policy): chosen by the backend compiled for.

Protects: "auto" resolves to the CPU-tuned algorithms on cpu and to XLA's convolution on every
accelerator, from the devices given (not from the host's default backend) or from the trace's
abstract mesh; explicit choices are kept; on CPU "auto" computes bit for bit what "cpu_tuned"
does, and "xla" the same correlation within float32; the out-major inference layout is applied
only where the CPU-tuned kernels run; bad values are clear errors. (tests/test_tpu_compile.py:
the model lowered for TPU devices runs XLA's convolution for every conv.)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.conv_reference import direct_correlation
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from o2a_jax.config import ConfigError
from o2a_jax.inference.layout import inference_variables
from o2a_jax.models.config import tiny
from o2a_jax.models.structure import host_init
from o2a_jax.nn import conv as conv_module
from o2a_jax.nn.conv import INFERENCE_KERNELS, Conv2d
from o2a_jax.nn.kernel_policy import (
    ConvPolicy,
    compile_platform,
    platform_of,
    resolve_conv_impl,
)

RNG = np.random.default_rng(11)


@dataclasses.dataclass(frozen=True)
class _Device:  # what the policy reads of a jax device
    platform: str


@pytest.mark.parametrize(
    ("impl", "platform", "want"),
    [
        ("auto", "cpu", "cpu_tuned"),
        ("auto", "tpu", "xla"),
        ("auto", "gpu", "xla"),
        ("auto", "METAL", "xla"),  # any other backend: the vendor convolution
        ("xla", "cpu", "xla"),
        ("cpu_tuned", "tpu", "cpu_tuned"),  # an explicit choice is kept
    ],
)
def test_resolve_conv_impl_table(impl, platform, want):
    assert resolve_conv_impl(impl, platform) == want
    assert ConvPolicy(impl).resolved(platform).impl == want


def test_platform_of_devices_names_cuda_and_rocm_gpu_and_rejects_a_mix():
    assert platform_of([_Device("cuda"), _Device("cuda")]) == "gpu"
    assert platform_of([_Device("rocm")]) == "gpu"
    assert platform_of(jax.devices()) == "cpu"
    with pytest.raises(ValueError, match="one platform"):
        platform_of([_Device("cpu"), _Device("tpu")])
    with pytest.raises(ValueError, match="one platform"):
        platform_of([])


def test_bad_conv_impl_is_a_config_error():
    with pytest.raises(ValueError, match="conv_impl"):
        ConvPolicy("winograd")
    with pytest.raises(ConfigError, match="conv_impl"):
        tiny(conv_impl="fast")


def test_model_config_for_devices_resolves_auto_from_the_devices_given():
    """A TPU compile from a CPU host must get the TPU choice: the devices decide."""
    assert tiny().for_devices([_Device("tpu")] * 4).conv_impl == "xla"
    assert tiny().for_devices(jax.devices()).conv_impl == "cpu_tuned"
    assert tiny(conv_impl="cpu_tuned").for_devices([_Device("tpu")]).conv_impl == "cpu_tuned"


def test_compile_platform_reads_the_abstract_mesh_inside_shard_map():
    seen = []

    def body(x):
        seen.append(compile_platform())
        return x

    mesh = Mesh(np.asarray(jax.devices()[:2]), ("data",))
    fn = jax.shard_map(body, mesh=mesh, in_specs=P("data"), out_specs=P("data"))
    jax.eval_shape(fn, jax.ShapeDtypeStruct((4,), jnp.float32))
    assert seen == ["cpu"]
    assert compile_platform() == jax.default_backend()  # outside any mesh


@pytest.mark.parametrize(
    ("x_shape", "k_shape", "stride", "pads", "cpu_algorithm"),
    [
        ((4, 24, 24, 64), (3, 3, 64, 64), 1, ((1, 1), (1, 1)), "winograd4"),
        ((1, 6, 6, 32), (3, 3, 32, 16), 1, ((1, 1), (1, 1)), "im2col"),
        ((2, 30, 31, 64), (3, 3, 64, 16), 2, ((0, 1), (0, 1)), "strided_im2col"),
        ((2, 12, 11, 48), (1, 1, 48, 40), 1, ((0, 0), (0, 0)), "matmul"),
    ],
)
def test_xla_policy_runs_xla_everywhere_and_computes_the_same_correlation(
    x_shape, k_shape, stride, pads, cpu_algorithm
):
    x = RNG.standard_normal(x_shape).astype(np.float32)
    k = (RNG.standard_normal(k_shape) / np.sqrt(np.prod(k_shape[:3]))).astype(np.float32)
    tuned, xla = ConvPolicy("cpu_tuned"), ConvPolicy("xla")
    assert conv_module.conv_algorithm(x, k, stride, pads, policy=tuned) == cpu_algorithm
    assert conv_module.conv_algorithm(x, k, stride, pads, policy=xla) == "xla"
    want = direct_correlation(x, k, stride, pads)
    for policy in (tuned, xla):
        got = jax.jit(lambda x, k, p=policy: conv_module.conv2d_nhwc(x, k, stride, pads, policy=p))(
            x, k
        )
        np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=2e-5, atol=2e-5)


@pytest.mark.parametrize(
    ("x_shape", "features", "k", "stride", "padding"),
    [
        ((2, 24, 24, 64), 64, 3, 1, 1),  # winograd
        ((1, 6, 6, 32), 16, 3, 1, 1),  # im2col
        ((2, 30, 31, 64), 16, 3, 2, ((0, 1), (0, 1))),  # strided im2col
        ((2, 12, 11, 48), 40, 1, 1, 0),  # matmul
    ],
)
def test_conv2d_auto_on_cpu_is_bit_for_bit_cpu_tuned(x_shape, features, k, stride, padding):
    """On the cpu backend "auto" is "cpu_tuned" exactly (the CPU outputs are unchanged), and
    "xla" gives the same correlation within float32."""
    x = RNG.standard_normal(x_shape).astype(np.float32)
    params = Conv2d(features, k, stride, padding).init(jax.random.PRNGKey(0), x)

    def run(impl):
        conv = Conv2d(features, k, stride, padding, conv_policy=ConvPolicy(impl))
        return np.asarray(jax.jit(conv.apply)(params, x))

    auto, tuned, xla = run("auto"), run("cpu_tuned"), run("xla")
    np.testing.assert_array_equal(auto, tuned)
    np.testing.assert_allclose(xla, tuned, rtol=2e-5, atol=2e-5)


def test_inference_layout_only_where_the_cpu_kernels_run():
    cfg = tiny()
    variables = host_init(cfg, seed=3)
    assert INFERENCE_KERNELS in inference_variables(variables, cfg)  # auto on cpu
    kept = inference_variables(variables, cfg.replace(conv_impl="xla"))
    assert INFERENCE_KERNELS not in kept
    assert jax.tree.structure(kept) == jax.tree.structure(variables)
