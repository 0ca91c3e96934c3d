"""Every repository file the user-facing docs cite exists (README.md, docs/, benchmarks/README.md).

A citation is a backticked token that starts at a top-level folder of the repository
(`o2a_jax/...`, `configs/...`, `benchmarks/...`, `docs/...`, `tests/...`) or a top-level file,
or a bare file name ending in `.py` / `.md`, which must then exist somewhere in the repository.
`configs/<name>` may omit `.py`. Names of files the commands write or that belong to other
projects are listed below with where they come from.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from helpers.reference_paths import REPO

DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")), REPO / "benchmarks/README.md"]
TOP_FOLDERS = ("o2a_jax/", "configs/", "benchmarks/", "docs/", "tests/", ".ci/")
TOP_FILES = ("train.py", "eval.py", "pyproject.toml", "README.md")
NOT_IN_REPO = {
    "report.md": "written by eval.py",
    "create_test_targets.py": "a bop_toolkit script",
}
SKIPPED_DIRS = {".git", ".venv", "__pycache__", ".ruff_cache", ".pytest_cache"}


def cited_tokens(text: str) -> list[str]:
    """Backticked tokens without spaces, trailing punctuation and `::test` / `:line` removed."""
    tokens = []
    for raw in re.findall(r"`([^`\s]+)`", text):
        token = raw.rstrip(".,;:").split("::")[0]
        tokens.append(re.sub(r":\d+(-\d+)?$", "", token))
    return tokens


def missing_citations(text: str, repo: Path, names: set[str]) -> list[str]:
    """The tokens of `text` that cite a repository file that does not exist."""
    missing = []
    for token in cited_tokens(text):
        if "<" in token or "*" in token:
            continue  # a pattern, not a file
        if token.startswith(TOP_FOLDERS) or token in TOP_FILES:
            path = repo / token
            if not (path.exists() or path.with_suffix(".py").exists()):
                missing.append(token)
        elif re.fullmatch(r"[\w.-]+\.(py|md)", token):
            if token not in names and token not in NOT_IN_REPO:
                missing.append(token)
    return missing


def _repo_file_names(repo: Path) -> set[str]:
    names = set()
    for _, dirs, files in os.walk(repo):
        dirs[:] = [d for d in dirs if d not in SKIPPED_DIRS]
        names.update(files)
    return names


def test_the_scanner_finds_a_missing_path_a_missing_bare_name_and_accepts_configs(tmp_path):
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "tiny.py").write_text("")
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("")
    text = "`configs/tiny` `configs/gone` `docs/a.md`, `b.md` `a.md` `configs/<name>.py` `x.json`"
    names = _repo_file_names(tmp_path)
    assert missing_citations(text, tmp_path, names) == ["configs/gone", "b.md"]


def test_every_file_the_docs_cite_exists():
    names = _repo_file_names(REPO)
    missing = {
        doc.relative_to(REPO).as_posix(): found
        for doc in DOCS
        if (found := missing_citations(doc.read_text(), REPO, names))
    }
    assert not missing, missing
