"""Test set-up: CPU only, 8 simulated devices, before JAX is imported anywhere; files with a
`slow` test first under xdist; XLA without most optimizations for the files named below."""

import os

import pytest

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


# Files compiled with `jax_disable_most_optimizations` (a quarter to a third less XLA compile
# time on CPU). Each one's assertions hold for any correct program: shapes, parameters that move
# or stay, two programs agreeing to float tolerance. Never the parity fixtures, cost or memory
# analysis, or kernel-choice tests: their figures are the optimized program's.
UNOPTIMIZED_XLA = {
    "test_dinov2_train.py": "one step: DINOv2 kept bitwise, the other groups move",
    "test_keep_epochs.py": "which states are kept; resumed = uninterrupted (same programs)",
    "test_latents_model.py": "stored latents vs the encoder, two train steps agree (tolerance)",
    "test_mesh_2d.py": "2-D mesh steps vs the 1-D mesh and one device (equalities)",
    "test_model_shapes.py": "tiny forward shapes, split call vs full call, remat = no remat",
    "test_parallel_step.py": "data-parallel steps vs one device / full batch (tolerances)",
    "test_train_loop_host_sync.py": "when the loop reads from and dispatches to the devices",
    "test_validation_loss.py": "val_loss vs a host loss (tolerance), training unchanged by it",
}


@pytest.fixture(scope="module", autouse=True)
def _xla_optimizations(request):
    """`jax_disable_most_optimizations` on for a module listed in UNOPTIMIZED_XLA, then back
    as it was and its programs dropped from JAX's in-memory caches (the flag is not part of their
    keys), so that later files in the same xdist worker compile optimized programs."""
    if request.path.name not in UNOPTIMIZED_XLA:
        yield
        return
    import jax

    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", before)
    jax.clear_caches()
