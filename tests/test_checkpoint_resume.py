"""Checkpoints: SIGKILL + --resume is bitwise exact; 8 -> 4 devices; failed restores raise."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from helpers.fake_state import abstract_train_state, fake_train_state
from helpers.reference_paths import REPO, TESTS

from o2a_jax.checkpoint import Checkpointer, CheckpointError
from o2a_jax.train import sharding

STEPS = 4
# train.py on the tiny config, without UNet attention (halves its compile time on CPU)
FLAGS = [
    "--set", f"train.steps={STEPS}", "--set", "train.checkpoint_every=2",
    "--set", "train.log_every=1", "--set", "data.prefetch=0",
    "--set", "model.unet_attention_resolutions=[]",
]  # fmt: skip


def _env(devices=1):
    return dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        JAX_DISABLE_MOST_OPTIMIZATIONS="1",
        XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
    )


def _train(workdir, cache, *extra):
    cmd = [
        sys.executable,
        str(REPO / "train.py"),
        "--workdir",
        str(workdir),
        *FLAGS,
        "--set",
        f"train.compile_cache_dir={cache}",
        *extra,
    ]
    return cmd


def _run_train(workdir, cache, *extra, timeout):
    """train.py run to its end on one CPU device (captured output)."""
    cmd = _train(workdir, cache, *extra)
    return subprocess.run(
        cmd, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=timeout
    )


def _restore_numpy(step_dir: Path):
    tree = ocp.StandardCheckpointer().restore(step_dir / "state")
    return jax.tree.map(np.asarray, tree)


@pytest.fixture(scope="module")
def killed_and_resumed(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    cache = root / "cache"
    full = _run_train(root / "full", cache, timeout=900)
    assert full.returncode == 0, full.stderr[-3000:]

    proc = subprocess.Popen(
        _train(root / "killed", cache),
        cwd=REPO,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    ckpts = root / "killed" / "checkpoints"
    deadline = time.time() + 600
    while not (ckpts / "2" / "commit_success.txt").exists():
        assert proc.poll() is None and time.time() < deadline, "run ended before checkpoint 2"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    steps_at_kill = sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit())
    resumed = _run_train(root / "killed", cache, "--resume", timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    return root, steps_at_kill, resumed.stderr


@pytest.mark.slow
def test_sigkill_then_resume_is_bitwise_equal_to_an_uninterrupted_run(killed_and_resumed):
    root, steps_at_kill, log = killed_and_resumed
    assert STEPS not in steps_at_kill  # really killed mid-training
    assert "resumed" in log
    full = _restore_numpy(root / "full" / "checkpoints" / str(STEPS))
    again = _restore_numpy(root / "killed" / "checkpoints" / str(STEPS))
    flat_full = jax.tree_util.tree_leaves_with_path(full)
    flat_again = jax.tree.leaves(again)
    assert len(flat_full) == len(flat_again) > 10
    for (path, a), b in zip(flat_full, flat_again, strict=True):
        np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))
    assert int(full["train"]["step"]) == STEPS
    for item in ("data", "config"):
        a = json.loads(next((root / "full/checkpoints" / str(STEPS) / item).glob("*")).read_text())
        b = json.loads(
            next((root / "killed/checkpoints" / str(STEPS) / item).glob("*")).read_text()
        )
        assert a == b, item
    metrics = [json.loads(x) for x in (root / "killed/metrics.jsonl").read_text().splitlines()]
    full_metrics = [json.loads(x) for x in (root / "full/metrics.jsonl").read_text().splitlines()]
    by_step = {m["step"]: m["loss"] for m in full_metrics}
    assert all(by_step[m["step"]] == m["loss"] for m in metrics)  # same losses, replayed steps too


def test_resume_without_a_checkpoint_fails_loudly(tmp_path):
    out = _run_train(tmp_path / "empty", tmp_path / "cache", "--resume", timeout=300)
    assert out.returncode != 0
    assert "no checkpoint" in out.stderr
    assert not list((tmp_path / "empty" / "checkpoints").glob("[0-9]*"))


RESTORE_ON_4 = """
import sys, jax, numpy as np
sys.path.insert(0, {tests!r})
from helpers.fake_state import abstract_train_state, fake_train_state
from o2a_jax.train import sharding
from o2a_jax.checkpoint import Checkpointer
assert jax.device_count() == 4
mesh = sharding.make_mesh()
init, _ = fake_train_state(mesh)
ck = Checkpointer({path!r}, max_to_keep=2, async_save=False)
rng = jax.ShapeDtypeStruct((2,), np.uint32, sharding=sharding.replicated(mesh))
tree, data, cfg = ck.restore({{"train": abstract_train_state(init, mesh), "rng": rng}})
leaf = tree["train"].params["decoder"]["kernel"]
assert len(leaf.sharding.device_set) == 4
np.save({out!r}, np.asarray(leaf))
print(data["position"], cfg["name"])
"""


def test_save_on_8_devices_restore_on_4(tmp_path):
    mesh = sharding.make_mesh()
    assert mesh.size == 8
    _, state = fake_train_state(mesh)
    ck = Checkpointer(tmp_path / "ck", max_to_keep=2, async_save=True)
    ck.save(5, {"train": state, "rng": jax.random.PRNGKey(1)}, {"position": 17}, {"name": "x"})
    ck.close()
    script = RESTORE_ON_4.format(
        tests=str(TESTS), path=str(tmp_path / "ck"), out=str(tmp_path / "kernel.npy")
    )
    out = subprocess.run(
        [sys.executable, "-c", script], env=_env(4), capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split()[-2:] == ["17", "x"]
    np.testing.assert_array_equal(
        np.load(tmp_path / "kernel.npy"), np.asarray(state.params["decoder"]["kernel"])
    )


def test_restore_failures_raise_and_never_reinitialise(tmp_path):
    mesh = sharding.make_mesh()
    init, state = fake_train_state(mesh)
    empty = Checkpointer(tmp_path / "none", max_to_keep=2)
    with pytest.raises(CheckpointError, match="no complete checkpoint"):
        empty.restore({"train": abstract_train_state(init, mesh)})
    ck = Checkpointer(tmp_path / "ck", max_to_keep=2, async_save=False)
    ck.save(1, {"train": state, "rng": jax.random.PRNGKey(1)}, {}, {})
    wrong = abstract_train_state(init, mesh)
    kernel = wrong.params["decoder"]["kernel"]
    wrong_shape = kernel.shape[:-1] + (kernel.shape[-1] + 1,)
    wrong.params["decoder"]["kernel"] = jax.ShapeDtypeStruct(
        wrong_shape, kernel.dtype, sharding=kernel.sharding
    )
    # refused on the saved metadata, naming the leaf, before orbax reads any array
    expected = f"train/params/decoder/kernel: saved {kernel.shape}, expected {wrong_shape}"
    with pytest.raises(CheckpointError, match=re.escape(expected)):
        ck.restore({"train": wrong, "rng": jax.ShapeDtypeStruct((2,), np.uint32)})
    key = jax.ShapeDtypeStruct((2,), np.uint32)
    with pytest.raises(CheckpointError, match="1 leaves do not match.*: extra: not saved"):
        ck.restore({"train": abstract_train_state(init, mesh), "rng": key, "extra": key})
    ck.close()


def test_sigterm_saves_the_current_step_and_exits_cleanly(tmp_path):
    env = _env(2)
    cmd = [
        sys.executable,
        str(TESTS / "helpers" / "fake_train.py"),
        str(tmp_path / "run"),
        "--steps",
        "500",
    ]
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    ckpts = tmp_path / "run" / "checkpoints"
    deadline = time.time() + 300
    while not (ckpts / "2" / "commit_success.txt").exists():
        assert proc.poll() is None and time.time() < deadline, proc.stderr.read()[-3000:]
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    saved = max(int(p.name) for p in ckpts.iterdir() if p.name.isdigit())
    assert 2 <= saved < 500
    assert f"SIGTERM: saved step {saved}, stopping" in err
