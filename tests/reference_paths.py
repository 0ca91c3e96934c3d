"""Where the shared reference material lives for tests.

The checkout sits beside `shared/` (`<root>/main` and `<root>/shared`), in the workspace and in
CI alike; `O2A_REFERENCE_DIR` overrides it. A missing folder is an error, never a skip.
"""

from __future__ import annotations

import os
from pathlib import Path

REFERENCE_DIR = Path(
    os.environ.get(
        "O2A_REFERENCE_DIR", Path(__file__).resolve().parents[2] / "shared" / "reference"
    )
)
if not (REFERENCE_DIR / "parity_tiny_a").is_dir():
    raise FileNotFoundError(
        f"reference material not found at {REFERENCE_DIR} (expected parity_tiny_a/ inside); "
        "set O2A_REFERENCE_DIR to the shared/reference folder"
    )
FIXTURE_DIR = REFERENCE_DIR / "parity_tiny_a"
