"""Where the official reference data live for tests: `tests/fixtures/` in the repository, so a
clone alone runs the suite. `parity_tiny_a/` is a forward of the official code (its README says
what it is); `one2any_torch_state_dict.tsv` lists every entry of the official full-size state
dict (key, shape, dtype, trainable). REPO is the repository root, TESTS its tests folder."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TESTS = REPO / "tests"
FIXTURES = TESTS / "fixtures"
FIXTURE_DIR = FIXTURES / "parity_tiny_a"
STATE_DICT_TSV = FIXTURES / "one2any_torch_state_dict.tsv"
for _required in (FIXTURE_DIR / "state_dict.npz", STATE_DICT_TSV):
    if not _required.is_file():
        raise FileNotFoundError(f"reference data missing: {_required}")
