"""The `[project.scripts]` commands: each names a module function that runs its CLI.

Protects: the six commands exist in pyproject.toml, each target imports and, run as the
installed script would (argv = [name, "--help"]), prints its usage and exits 0; train.py and
eval.py stay at the top level as the same CLIs.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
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
