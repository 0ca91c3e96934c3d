"""The `[project.scripts]` commands: each names a module function that runs its CLI.

Protects: the six commands exist in pyproject.toml, each target imports and, run as the
installed script would (argv = [name, "--help"]), prints its usage and exits 0; train.py and
eval.py stay at the top level as the same CLIs; every command's `main(argv)` answers input it
cannot use (a missing file, an unknown name) with exit status 2 and one `error:` line naming
it on stderr, not a traceback (`o2a_jax.command`).
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import sys
import tomllib

import pytest
from helpers.reference_paths import REPO

COMMANDS = ("o2a-train", "o2a-eval", "o2a-predict", "o2a-convert", "o2a-shards", "o2a-compare")
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def test_the_six_commands_are_declared():
    assert sorted(SCRIPTS) == sorted(COMMANDS)


@pytest.mark.parametrize("name", COMMANDS)
def test_each_command_prints_its_usage(name, monkeypatch, capsys):
    module, _, function = SCRIPTS[name].partition(":")
    entry = getattr(importlib.import_module(module), function)
    monkeypatch.setenv("O2A_HUGE_PAGES", "0")  # no re-exec of the test process
    monkeypatch.setattr(sys, "argv", [name, "--help"])
    with pytest.raises(SystemExit) as done:
        entry()
    assert done.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_top_level_scripts_are_the_same_clis():
    for script, module in (("train.py", "o2a_jax.cli.train"), ("eval.py", "o2a_jax.cli.evaluate")):
        spec = importlib.util.spec_from_file_location(script[:-3] + "_script", REPO / script)
        loaded = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(loaded)
        assert loaded.main is importlib.import_module(module).main


MISSING = "no_such_file.npz"
BAD_INPUT = {
    "o2a-train": ["--config", "configs/no_such_config"],
    "o2a-eval": ["--dataset", "no_such_dataset"],
    "o2a-predict": [
        *("--ref-rgb", MISSING, "--ref-depth", MISSING, "--ref-mask", MISSING),
        *("--query-rgb", MISSING, "--query-depth", MISSING, "--query-mask", MISSING),
        *("--checkpoint", MISSING, "--fx", "500", "--fy", "500", "--cx", "32", "--cy", "32"),
    ],
    "o2a-convert": ["--from", "one2any", "--input", MISSING, "--out", "out", "--config", "tiny"],
    "o2a-shards": ["write", "--source", "no_such_dataset", "--out", "out", "--num-shards", "1"],
    "o2a-compare": [
        *("--config", "tiny", "--weights", MISSING),
        *("--inputs", MISSING, "--reference", MISSING),
    ],
}
NAMED = {
    "o2a-train": "no_such_config",
    "o2a-eval": "no_such_dataset",
    "o2a-shards": "no_such_dataset",
}


@pytest.mark.parametrize("name", COMMANDS)
def test_each_command_refuses_bad_input_with_one_error_line(name, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(logging.root, "handlers", list(logging.root.handlers))  # main replaces them
    module = importlib.import_module(SCRIPTS[name].partition(":")[0])
    assert module.main(BAD_INPUT[name]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    lines = [line for line in err if "error:" in line]
    assert len(lines) == 1 and "Traceback" not in "\n".join(err), err
    assert NAMED.get(name, MISSING) in lines[0], lines[0]
