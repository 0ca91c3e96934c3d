"""Test set-up: CPU only, 8 simulated devices, before JAX is imported anywhere."""

import os

os.environ["JAX_PLATFORMS"] = "cpu"
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("JAX_ENABLE_X64", "0")

# The slowest files (minutes each on 2 cores) first: `-n 2 --dist loadfile` hands whole files to
# the two workers in collection order, so a slow file collected last leaves one worker idle
# while the other finishes it. Sorting is stable: the order inside each file is unchanged.
SLOW_FILES_FIRST = (
    "test_train_step_parity.py",
    "test_train_then_eval.py",
    "test_tpu_compile.py",
    "test_winograd.py",
    "test_checkpoint_resume.py",
    "test_multiprocess.py",
    "test_parity.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
