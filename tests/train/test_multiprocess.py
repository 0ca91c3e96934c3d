"""Multi-host for real: 2 processes x 4 CPU devices on loopback vs 1 x 8 vs 1 device.

BatchNorm statistics over the whole `data` axis make the three runs the same computation, so
their parameters agree to float tolerance after a few steps; each process reads only its shard.
"""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from helpers.reference_paths import TESTS

STEPS = 3


def _env(devices, cache):
    return dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        JAX_DISABLE_MOST_OPTIMIZATIONS="1",
        XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
        JAX_COMPILATION_CACHE_DIR=str(cache),
    )


def _cmd(workdir, cache, *extra):
    return [
        sys.executable,
        str(TESTS / "helpers" / "fake_train.py"),
        str(workdir),
        "--steps",
        str(STEPS),
        "--bn",
        "global",
        "--cache",
        str(cache),
        *extra,
    ]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("mp")
    cache = root / "cache"
    port = _free_port()
    procs = [
        subprocess.Popen(
            _cmd(
                root / "2x4",
                cache,
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ),
            env=_env(4, cache),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    single = {}
    for name, devices in (("1x8", 8), ("1x1", 1)):
        single[name] = subprocess.run(
            _cmd(root / name, cache),
            env=_env(devices, cache),
            capture_output=True,
            text=True,
            timeout=400,
        )
    outs = [p.communicate(timeout=400)[0] for p in procs]
    for p, out in zip(procs, outs, strict=True):
        assert p.returncode == 0, out[-3000:]
    for name, res in single.items():
        assert res.returncode == 0, (name, res.stderr[-3000:])
    return root


def _final(path):
    with np.load(path / "final.npz") as f:
        return dict(f)


@pytest.mark.slow
def test_two_processes_match_one_process_and_one_device(runs):
    multi, eight, one = (_final(runs / n) for n in ("2x4", "1x8", "1x1"))
    assert set(multi) == set(eight) == set(one)
    assert int(multi["['step']"]) == STEPS
    for key in multi:
        np.testing.assert_allclose(multi[key], eight[key], rtol=1e-4, atol=1e-6, err_msg=key)
        np.testing.assert_allclose(multi[key], one[key], rtol=1e-4, atol=1e-6, err_msg=key)
    lines = [json.loads(x) for x in (runs / "2x4" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == list(range(1, STEPS + 1))  # process 0 logs, once
    assert all(np.isfinite(x["loss"]) and x["update_norm"] > 0 for x in lines)


def test_each_process_reads_only_its_shard(runs):
    p0 = json.loads((runs / "2x4" / "indices_0.json").read_text())
    p1 = json.loads((runs / "2x4" / "indices_1.json").read_text())
    whole = json.loads((runs / "1x8" / "indices_0.json").read_text())
    assert len(p0) == len(p1) == 4 * STEPS
    assert not set(p0) & set(p1)
    for step in range(STEPS):  # process 0 holds rows 0-3 of every global batch, process 1 4-7
        assert p0[4 * step : 4 * step + 4] == whole[8 * step : 8 * step + 4]
        assert p1[4 * step : 4 * step + 4] == whole[8 * step + 4 : 8 * step + 8]
