"""File access shared by the dataset readers: images, JSON, layout errors.

Per-sample problems (missing or corrupt file, wrong shape) raise `SampleSkipped` with a counted
reason; problems with the dataset as a whole (missing root, unknown layout) raise
`DatasetLayoutError` naming the path and what was expected.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .. import skips
from ..skips import SampleSkipped


class DatasetLayoutError(ValueError):
    """The dataset folder does not have the expected layout; the message names path and layout."""


def require_dir(path: Path, what: str) -> Path:
    """`path` if it is a directory, else DatasetLayoutError naming it and `what` was expected."""
    if not path.is_dir():
        raise DatasetLayoutError(f"{path}: missing; expected {what}")
    return path


def load_json(path: Path) -> Any:
    """Parsed JSON; a missing or unparseable file raises SampleSkipped(ANNOTATION_INVALID)."""
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as err:
        raise SampleSkipped(skips.ANNOTATION_INVALID, f"{path}: {err}") from err


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a PNG / JPEG; unreadable -> SampleSkipped(IMAGE_UNREADABLE)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise SampleSkipped(skips.IMAGE_UNREADABLE, str(path))
    return np.ascontiguousarray(image[:, :, ::-1])


def read_raw(path: Path) -> np.ndarray:
    """The image at `path` as stored (any depth / channels); unreadable -> SampleSkipped."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise SampleSkipped(skips.IMAGE_UNREADABLE, str(path))
    return image


def check_shape(array: np.ndarray, shape: tuple[int, int], path: Path) -> np.ndarray:
    """`array` if its first two dims are `shape`, else SampleSkipped(SHAPE_MISMATCH)."""
    if tuple(array.shape[:2]) != tuple(shape):
        raise SampleSkipped(
            skips.SHAPE_MISMATCH, f"{path}: shape {array.shape[:2]}, expected {tuple(shape)}"
        )
    return array


def read_lines(path: Path) -> list[str]:
    """Non-empty stripped lines of a text file (DatasetLayoutError if missing)."""
    if not path.is_file():
        raise DatasetLayoutError(f"{path}: missing; expected a text file")
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]
