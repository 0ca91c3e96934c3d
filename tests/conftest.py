"""Test set-up: CPU only, 8 simulated devices, before JAX is imported anywhere; files with a
`slow` test first under xdist."""

import os

os.environ["JAX_PLATFORMS"] = "cpu"
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("JAX_ENABLE_X64", "0")
# Two test files compile for TPU topologies (test_tpu_compile, test_latents_tpu_compile) and
# pytest-xdist may run them in its two workers at once: without this the second libtpu load
# fails on libtpu's process lockfile. Compile-only, nothing runs on a TPU, so sharing is safe.
os.environ.setdefault("ALLOW_MULTIPLE_LIBTPU_LOAD", "1")


def pytest_configure(config):
    """Under xdist, files are handed out in collection order (not by test count), so that the
    order below holds."""
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(items):
    """Files holding a `slow` test first, each file's tests kept together and in order: with
    `-n 2 --dist loadfile` the long files start early on both workers and the short ones fill
    in at the end, instead of a long file starting last on one worker while the other idles."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)
