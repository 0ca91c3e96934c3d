"""train.py flags: --help lists every option; config errors fail before compiling, naming keys."""

import os
import re
import subprocess
import sys

import pytest
from helpers.reference_paths import REPO

from o2a_jax.cli.train import build_parser

OPTIONS = (
    "--config",
    "--set",
    "--workdir",
    "--resume",
    "--init-from",
    "--profile",
    "--coordinator",
    "--num-processes",
    "--process-id",
    "--init-timeout",
    "--heartbeat-timeout",
    "--log-level",
)


def _run(args, devices=8, timeout=300):
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
        JAX_LOG_COMPILES="1",
    )
    return subprocess.run(
        [sys.executable, str(REPO / "train.py"), *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_help_documents_every_option():
    out = _run(["--help"])
    assert out.returncode == 0
    for option in OPTIONS:
        assert re.search(rf"^\s+{re.escape(option)}\b", out.stdout, re.M), option
    parser_options = {
        flag
        for action in build_parser()._actions
        for flag in action.option_strings
        if flag.startswith("--") and flag != "--help"
    }
    assert parser_options == set(OPTIONS)  # the test's list is the parser's list


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (["train.stepz=3"], "train.stepz"),
        (["train.steps=abc"], "train.steps"),
        (["model.remat=maybe"], "model.remat"),
        (["train.global_batch_size=12"], "train.global_batch_size"),  # 12 % 8 devices
    ],
)
def test_config_errors_name_the_key_and_fail_before_compiling(tmp_path, overrides, key):
    args = ["--workdir", str(tmp_path / "w")]
    for item in overrides:
        args += ["--set", item]
    out = _run(args)
    assert out.returncode == 2, out.stderr[-2000:]
    assert key in out.stderr
    assert "Compiling" not in out.stderr and "Finished XLA compilation" not in out.stderr
    assert not (tmp_path / "w").exists()


def test_unknown_config_module_is_an_error(tmp_path):
    out = _run(["--config", "configs/nope", "--workdir", str(tmp_path / "w")])
    assert out.returncode == 2 and "configs/nope" in out.stderr
