"""Real275 (NOCS `real_test`) with the Oryon fixed pair lists -> pair records.

Layout (docs/evaluation.md §10.4, 10.5), under `root`:
    split/real_test/scene_<s>/<img:04d>_color.png, _depth.png (uint16 mm), _mask.png
        (instance ids, 255 = background), _meta.txt ("<inst_id> <class_id> <model_name>")
    gts/real_test/results_real_test_scene_<s>_<img:04d>.pkl ("gt_RTs" (N, 4, 4) sR|t in m,
        "gt_class_ids"; row i <-> instance id i + 1)
    obj_models/real_test/<model_name>_vertices.txt (m) [, models_info.json (Oryon, mm)]
    fixed_split/<split>/instance_list.txt ("real_test, <sa> <ia>, <sq> <iq>, <cls> <model>")
    [fixed_split/<split>/annots.pkl]
The scale is removed from `gt_RTs` (3x3 block / cbrt(det)). Object ids are 1-based positions in
the sorted list of model names of the pair list (`object_names`). Fixed camera (10.4).
"""

from __future__ import annotations

import logging
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from o2a_jax.geometry.pose import remove_scale

from .. import skips
from ..pairs import ObjectInfo, View
from ..record_settings import RecordSettings
from ..skips import SampleSkipped
from ..view_source import ViewPair
from ._io import (
    DatasetLayoutError,
    check_shape,
    load_json,
    read_lines,
    read_raw,
    read_rgb,
    require_dir,
)
from .base import PairReader

log = logging.getLogger(__name__)

REAL275_K = np.array(
    [[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]], dtype=np.float64
)
SUBSET = "real_test"


@dataclass(frozen=True)
class Real275Pair:
    """One listed pair: (scene, image) of anchor (reference) and query, class id, model name."""

    ref: tuple[int, int]
    query: tuple[int, int]
    class_id: int
    model: str


def _parse_pair(line: str) -> Real275Pair:
    _, view_a, view_q, obj = (part.strip() for part in line.split(","))
    (sa, ia), (sq, iq) = view_a.split(), view_q.split()
    class_id, model = obj.split()
    return Real275Pair((int(sa), int(ia)), (int(sq), int(iq)), int(class_id), model)


def extreme_vertex_diameter(vertices: np.ndarray) -> float:
    """Max distance between the 6 axis-extreme vertices (Oryon's Real275 diameter rule)."""
    idx = np.concatenate([vertices.argmin(0), vertices.argmax(0)])
    ext = vertices[idx]
    return float(np.linalg.norm(ext[:, None] - ext[None], axis=-1).max())


class Real275Reader(PairReader):
    """Pair records of the Oryon Real275 pair list (see module doc).

    Args:
      root: the Real275 folder. split: `fixed_split/<split>` (e.g. "cross_scene_test").
      pair_list: explicit instance_list.txt (default `fixed_split/<split>/instance_list.txt`).
      settings, max_pairs: as `BopReader`.
    """

    name = "real275"

    @classmethod
    def from_config(cls, cfg) -> Real275Reader:
        return cls(cfg.root, cfg.split, pair_list=cfg.pair_list or None, **cls._common(cfg))

    def __init__(
        self,
        root: str | Path,
        split: str = "cross_scene_test",
        *,
        pair_list: str | Path | None = None,
        settings: RecordSettings | None = None,
        max_pairs: int = 0,
    ) -> None:
        super().__init__(settings=settings, max_pairs=max_pairs)
        self.root = require_dir(Path(root), "a Real275 (NOCS) folder")
        self.image_dir = require_dir(self.root / "split" / SUBSET, "NOCS split/real_test/")
        self.gt_dir = require_dir(self.root / "gts" / SUBSET, "NOCS gts/real_test/")
        self.model_dir = require_dir(self.root / "obj_models" / SUBSET, "obj_models/real_test/")
        list_path = Path(pair_list) if pair_list else self.root / "fixed_split" / split
        if list_path.is_dir():
            list_path = list_path / "instance_list.txt"
        self.list_path = list_path
        for line in read_lines(list_path):
            try:
                self._pairs.append(_parse_pair(line))
            except ValueError as err:
                self.skips.add(skips.ANNOTATION_INVALID, f"{list_path}: {line!r} ({err})")
        self.object_names = sorted({p.model for p in self._pairs})
        self._ids = {n: i + 1 for i, n in enumerate(self.object_names)}
        info_path = self.model_dir / "models_info.json"
        self._info_file = load_json(info_path) if info_path.is_file() else {}
        if not info_path.is_file():
            log.warning(
                "%s: missing; diameters from the 6 extreme vertices (Oryon's rule) and no "
                "symmetries, so the BOP errors treat bottle / bowl / can as asymmetric",
                info_path,
            )
        self._points: dict[int, np.ndarray] = {}
        self._annots_path = list_path.parent / "annots.pkl"
        self._annots: dict | None = None
        self._finish_index()
        log.info("%s: %d pairs; %s", list_path, len(self._pairs), self.skips.summary("lines"))

    def view(self, scene: int, image: int, model: str, class_id: int) -> View:
        """Full-resolution view of instance `model` in `scene_<scene>/<image:04d>`."""
        stem = self.image_dir / f"scene_{scene}" / f"{image:04d}"
        rgb = read_rgb(Path(f"{stem}_color.png"))
        depth_path = Path(f"{stem}_depth.png")
        depth = check_shape(read_raw(depth_path), rgb.shape[:2], depth_path)
        if depth.ndim == 3:  # NOCS 3-channel encoding (cv2 BGR order)
            depth = depth[:, :, 1].astype(np.uint32) * 256 + depth[:, :, 2]
        mask_path = Path(f"{stem}_mask.png")
        ids = check_shape(read_raw(mask_path), rgb.shape[:2], mask_path)
        ids = ids[:, :, 2] if ids.ndim == 3 else ids
        inst_id = self._instance_id(Path(f"{stem}_meta.txt"), model)
        gt_path = self.gt_dir / f"results_{SUBSET}_scene_{scene}_{image:04d}.pkl"
        try:
            with open(gt_path, "rb") as f:
                gts = pickle.load(f)
            pose = np.asarray(gts["gt_RTs"][inst_id - 1], dtype=np.float64)
            gt_class = int(np.asarray(gts["gt_class_ids"])[inst_id - 1])
        except (OSError, KeyError, IndexError, ValueError, pickle.UnpicklingError) as err:
            raise SampleSkipped(skips.ANNOTATION_INVALID, f"{gt_path}: {err!r}") from err
        if gt_class != class_id or pose.shape != (4, 4):
            raise SampleSkipped(
                skips.ANNOTATION_INVALID,
                f"{gt_path}: instance {inst_id} has class {gt_class}, pair list says {class_id}",
            )
        return View(
            rgb=rgb,
            depth=(depth.astype(np.float64) / 1000.0).astype(np.float32),
            mask=ids == inst_id,
            K=REAL275_K,
            pose=remove_scale(pose),
        )

    @staticmethod
    def _instance_id(meta_path: Path, model: str) -> int:
        try:
            lines = meta_path.read_text().splitlines()
        except OSError as err:
            raise SampleSkipped(skips.ANNOTATION_INVALID, f"{meta_path}: {err}") from err
        for line in lines:
            parts = line.split()
            if len(parts) >= 3 and parts[2] == model:
                return int(parts[0])
        raise SampleSkipped(skips.OBJECT_NOT_VISIBLE, f"{meta_path}: no instance {model}")

    def object_id(self, model: str) -> int:
        """The object id of instance `model` (no file is read)."""
        return self._ids[model]

    def object_info(self, model: str) -> ObjectInfo:
        """Id, diameter (m) and models_info entry of instance `model`."""
        obj_id = self._ids[model]
        entry = self._info_file.get(model, self._info_file.get(str(obj_id)))
        if entry and "diameter" in entry:
            diameter = float(entry["diameter"]) / 1000.0
        else:
            diameter = extreme_vertex_diameter(self.model_points(obj_id))
        return ObjectInfo(obj_id=obj_id, diameter_m=diameter, models_info=entry)

    def pair(self, index: int) -> Real275Pair:
        """The listed pair `index`."""
        return self._pairs[index]

    def annotated_rel_pose(self, index: int) -> np.ndarray | None:
        """`annots.pkl` GT relative pose of pair `index` (translation in m), None if absent."""
        if self._annots is None:
            if not self._annots_path.is_file():
                return None
            with open(self._annots_path, "rb") as f:
                self._annots = pickle.load(f)
        p = self._pairs[index]
        for obj in (p.model, str(p.class_id)):
            key = f"{p.ref[0]}_{p.ref[1]}_{p.query[0]}_{p.query[1]}_{obj}"
            if key in self._annots:
                gt = np.array(self._annots[key]["gt"], dtype=np.float64)
                gt[:3, 3] /= 1000.0
                return gt
        return None

    def _view_pair(self, pair: Real275Pair) -> ViewPair:
        query = self.view(*pair.query, pair.model, pair.class_id)  # first, as for BOP
        ref = self.view(*pair.ref, pair.model, pair.class_id)
        return ViewPair(ref, query, self.object_info(pair.model))

    def model_points(self, obj_id: int) -> np.ndarray:
        if obj_id not in self._points:
            if not 1 <= obj_id <= len(self.object_names):
                raise ValueError(f"obj_id: {obj_id} not in 1..{len(self.object_names)}")
            path = self.model_dir / f"{self.object_names[obj_id - 1]}_vertices.txt"
            if not path.is_file():
                raise DatasetLayoutError(f"{path}: missing vertices of object {obj_id}")
            self._points[obj_id] = np.loadtxt(path, dtype=np.float64).reshape(-1, 3)
            self._points[obj_id] = self._points[obj_id].astype(np.float32)
        return self._points[obj_id]

    def models_info(self) -> dict[int, dict]:
        out = {}
        for name, obj_id in self._ids.items():
            entry = self._info_file.get(name, self._info_file.get(str(obj_id)))
            if entry is not None:
                out[obj_id] = entry
        return out
