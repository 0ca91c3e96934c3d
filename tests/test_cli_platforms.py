"""The commands choose JAX's platforms where the user did not, so a host with libtpu installed
but no TPU attached starts no TPU runtime (whose probe prints errors the user cannot act on)."""

import os
import subprocess
import sys
from pathlib import Path

from o2a_jax.platforms import choose_quiet_platforms, platforms_without_tpu, tpu_attached


def _host(tmp_path: Path, vendors=(), dev=()) -> Path:
    """A fake root: PCI devices with these vendor ids and these /dev nodes."""
    for i, vendor in enumerate(vendors):
        d = tmp_path / f"sys/bus/pci/devices/0000:00:0{i}.0"
        d.mkdir(parents=True)
        (d / "vendor").write_text(vendor + "\n")
    (tmp_path / "dev").mkdir(parents=True, exist_ok=True)
    for node in dev:
        (tmp_path / "dev" / node).write_text("")
    return tmp_path


def test_a_google_pci_device_or_an_accel_node_is_a_tpu(tmp_path):
    assert not tpu_attached(_host(tmp_path / "virtio", vendors=("0x1af4", "0x8086")))
    assert tpu_attached(_host(tmp_path / "tpu_vm", vendors=("0x8086", "0x1ae0")))
    assert tpu_attached(_host(tmp_path / "accel", dev=("accel0",)))


def test_without_a_tpu_the_platforms_are_cpu_unless_a_gpu_and_its_plugin_are_there(tmp_path):
    assert platforms_without_tpu(_host(tmp_path / "cpu")) == "cpu"
    # A device node alone is not enough: the CUDA plugin is not installed in the test env
    # unless jax_cuda12/13_plugin is importable.
    import importlib.util

    has_cuda_plugin = any(
        importlib.util.find_spec(m) for m in ("jax_cuda12_plugin", "jax_cuda13_plugin")
    )
    gpu = _host(tmp_path / "gpu", dev=("nvidia0",))
    assert platforms_without_tpu(gpu) == ("cuda,cpu" if has_cuda_plugin else "cpu")


def test_a_users_choice_and_a_tpu_host_are_left_alone(tmp_path):
    cpu_host = _host(tmp_path / "cpu")
    env = {"JAX_PLATFORMS": "tpu"}
    assert choose_quiet_platforms(env, cpu_host) is None and env == {"JAX_PLATFORMS": "tpu"}
    env = {}
    assert choose_quiet_platforms(env, _host(tmp_path / "tpu", vendors=("0x1ae0",))) is None
    assert env == {}
    assert choose_quiet_platforms(env, cpu_host) == "cpu" and env == {"JAX_PLATFORMS": "cpu"}


def test_a_command_on_this_host_prints_no_tpu_probe_errors():
    """Every command enters through command.run_main; one whose main starts JAX's backend,
    on a host with libtpu installed (the dev extra) and no TPU, writes no libtpu probe line."""
    if tpu_attached():
        raise AssertionError("this test expects a host without a TPU (CI, the dev machine)")
    env = {k: v for k, v in os.environ.items() if k != "JAX_PLATFORMS"}
    main = (
        "import jax; from o2a_jax.command import run_main; "
        "run_main(lambda: 0 if jax.devices() else 1)"
    )
    res = subprocess.run(
        [sys.executable, "-c", main], env=env, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    for probe in ("TPU accelerator type", "libtpu_init_utils", "E0000", "TPU_WORKER_HOSTNAMES"):
        assert probe not in res.stderr, res.stderr
