"""Test set-up: CPU only, 8 simulated devices, before JAX is imported anywhere; the costliest
files first under xdist; XLA without most optimizations for the files named below."""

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


# CPU seconds of each file of over ~15 s, each run alone in its own process on the 2-core CI
# host (2026-12-25, one pytest process per file, sequentially). Only the order of the files
# depends on these figures, never a result; a file missing here counts as short (a file with a
# `slow` test as SLOW_FILE_S).
FILE_CPU_S = {
    "test_winograd.py": 135, "test_checkpoint_resume.py": 201, "test_train_step_parity.py": 200,
    "test_parity.py": 181, "test_tpu_compile.py": 180, "test_latents_model.py": 123,
    "test_train_then_eval.py": 101, "test_parallel_step.py": 95, "test_eval_protocols.py": 82,
    "test_eval.py": 81, "test_multiprocess.py": 68, "test_model_shapes.py": 67,
    "test_validation_loss.py": 66, "test_predict.py": 40, "test_dinov2_train.py": 52,
    "test_dinov2_model.py": 51, "test_ply_export.py": 32, "test_precision.py": 49,
    "test_mesh_2d.py": 48, "test_torch_port.py": 46, "test_train_loop_step_log.py": 44,
    "test_init_from.py": 41, "test_train_loop_host_sync.py": 31, "test_train_cli.py": 29,
    "test_optim.py": 12, "test_train_loop_latents.py": 28, "test_latents_tpu_compile.py": 27,
    "test_ransac.py": 18, "test_kernel_policy.py": 27, "test_inference_layout.py": 26,
    "test_worker_loader.py": 25, "test_losses.py": 23, "test_nn_layers.py": 23,
    "test_keep_epochs.py": 22, "test_dataset_registry.py": 20, "test_pose_step.py": 13,
    "test_inference_session.py": 13, "test_convert_pipeline.py": 18, "test_tless.py": 17,
}  # fmt: skip
SLOW_FILE_S = 60


def pytest_collection_modifyitems(items):
    """The costliest files first (FILE_CPU_S), each file's tests kept together and in order:
    `-n 2 --dist loadfile` hands the files out in this order to whichever worker is free, so
    the long files run early on both workers and the short ones fill in at the end (longest
    first), instead of a long file starting last on one worker while the other idles."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}

    def cost(item) -> int:
        return FILE_CPU_S.get(item.path.name, SLOW_FILE_S if item.path in slow_files else 0)

    items.sort(key=lambda item: -cost(item))


# Files compiled with `jax_disable_most_optimizations` (a quarter to a third less XLA compile
# time on CPU). Each one's assertions hold for any correct program: shapes, parameters that move
# or stay, two programs agreeing to float tolerance. Never the model's parity fixtures, cost or
# memory analysis, or kernel-choice tests: their figures are the optimized program's. One
# exception: test_winograd.py's fixture check certifies an algorithm's float32 accuracy, which the
# optimization level does not change (measured: its six max errors within 25 % of the optimized
# program's, each at least 8x under its bound; CPU 168 -> 101 s for the file).
UNOPTIMIZED_XLA = {
    "test_dinov2_train.py": "one step: DINOv2 kept bitwise, the other groups move",
    "test_inference_session.py": "padding, keys, oracle poses vs float64 record poses",
    "test_keep_epochs.py": "which states are kept; resumed = uninterrupted (same programs)",
    "test_latents_model.py": "stored latents vs the encoder, two train steps agree (tolerance)",
    "test_mesh_2d.py": "2-D mesh steps vs the 1-D mesh and one device (equalities)",
    "test_model_shapes.py": "tiny forward shapes, split call vs full call, remat = no remat",
    "test_optim.py": "which parameter groups have moments and move, lr multipliers",
    "test_parallel_step.py": "data-parallel steps vs one device / full batch (tolerances)",
    "test_ply_export.py": "the PLY file holds the prediction the API reports",
    "test_pose_step.py": "clipped predictor outputs, oracle poses (tolerances)",
    "test_predict.py": "the CLI's poses equal the API's, tracking = per-frame estimates",
    "test_ransac.py": "fits vs float64 numpy / hand-made outliers, batched = per sample",
    "test_train_loop_host_sync.py": "when the loop reads from and dispatches to the devices",
    "test_validation_loss.py": "val_loss vs a host loss (tolerance), training unchanged by it",
    "test_winograd.py": "Winograd vs float64 correlation / XLA's conv, fixture within bounds",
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
