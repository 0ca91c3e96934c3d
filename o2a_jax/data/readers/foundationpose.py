"""FoundationPose / Isaac-Replicator synthetic renders (GSO, Objaverse) -> pair records.

Layout (docs/evaluation.md §10.2): `<root>/<set>/<scene>/<sub_scene>/states.json` and per frame
`<sub_scene>/<frame>/RenderProduct_Replicator[_01]/{rgb, distance_to_image_plane,
instance_segmentation, camera_params, bounding_box_2d_loose}/<name>_000000.<ext>`. The `_01`
product is the reference view, the plain product the query (same object placement, two cameras).
One pair per (frame, object) labelled in both products, in sorted order.

* Instances: ids "0" and "1" are background; an id belongs to object `<name>` when its prim path
  is `/World/objects/<set>_<name>/...`. Instance PNGs are single-channel ids, or 4-channel
  (uint32 ids stored as RGBA bytes, little-endian: id = R + 256 G + 65536 B + 2^24 A).
* Camera: `cameraViewTransform` (16 numbers, column-major) is world -> GL camera;
  `f_x = f_y = W focal / h_aperture`, `c = (W/2, H/2)`; GL -> CV by `diag(1, -1, -1, 1)`:
  `cam_in_world = inv(world_in_glcam) diag(1,-1,-1,1)`, `world_in_cam = inv(cam_in_world)`.
* Object pose `world_in_cam @ ob_in_world` (`states.json` `transform_matrix_world`, column-major);
  it includes the object scale, which cancels in T_rel.
* Occlusion: a pair is skipped when it is read and either view's `bounding_box_2d_loose`
  occlusion ratio (last field) for the object exceeds `max_occlusion` (0.5), or that view has no
  box row (prim path naming exactly the object) or no box files: stricter than the official
  loader, which filters at index time and keeps pairs without a ratio (docs/official_recipe.md).
* Depth: `distance_to_image_plane` metres, +-inf (background) -> 0.
These renders carry no CAD models or symmetries: `models_info()` is empty.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import skips
from ..pairs import ObjectInfo, View
from ..record_settings import RecordSettings
from ..skips import SampleSkipped
from ..view_source import ViewPair
from ._io import DatasetLayoutError, check_shape, load_json, read_raw, read_rgb, require_dir
from .base import PairReader

log = logging.getLogger(__name__)

QUERY_PRODUCT = "RenderProduct_Replicator"
REF_PRODUCT = "RenderProduct_Replicator_01"
SUFFIX = "000000"
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def _file(product: Path, kind: str, ext: str, stem: str | None = None) -> Path:
    return product / kind / f"{stem or kind}_{SUFFIX}.{ext}"


_BOX_PATHS = "bounding_box_2d_loose_prim_paths"


def _mapping_file(product: Path) -> Path:
    return _file(product, "instance_segmentation", "json", "instance_segmentation_mapping")


def object_name(prim_path: str) -> str | None:
    """`<name>` of a prim path `/World/objects/<set>_<name>/...`, else None."""
    parts = str(prim_path).split("/")
    if len(parts) < 4 or parts[2] != "objects" or "_" not in parts[3]:
        return None
    return parts[3].split("_", 1)[1]


def _column_major(values: Any, what: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.size != 16 or not np.all(np.isfinite(arr)):
        raise SampleSkipped(skips.ANNOTATION_INVALID, f"{what}: expected 16 finite numbers")
    return arr.reshape(4, 4).T


def camera_from_params(params: Mapping[str, Any], what: str) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, 3), world_in_cam (4, 4) OpenCV convention) of a Replicator camera_params dict."""
    try:
        world_in_gl = _column_major(params["cameraViewTransform"], f"{what} cameraViewTransform")
        focal = float(params["cameraFocalLength"])
        h_aperture = float(params["cameraAperture"][0])
        width, height = (int(v) for v in params["renderProductResolution"])
    except (KeyError, TypeError, ValueError, IndexError) as err:
        raise SampleSkipped(skips.ANNOTATION_INVALID, f"{what}: {err!r}") from err
    if not (focal > 0 and h_aperture > 0 and width > 0 and height > 0):
        raise SampleSkipped(skips.ANNOTATION_INVALID, f"{what}: non-positive camera parameters")
    f = width * focal / h_aperture
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    cam_in_world = np.linalg.inv(world_in_gl) @ GL_TO_CV
    return K, np.linalg.inv(cam_in_world)


def instance_ids(image: np.ndarray) -> np.ndarray:
    """(H, W) int64 instance ids of a Replicator instance PNG (see module doc)."""
    if image.ndim == 2:
        return image.astype(np.int64)
    if image.ndim == 3 and image.shape[2] == 4:
        b, g, r, a = (image[:, :, i].astype(np.int64) for i in range(4))
        return r + (g << 8) + (b << 16) + (a << 24)
    raise SampleSkipped(skips.SHAPE_MISMATCH, f"instance image of shape {image.shape}")


def _object_ids(mapping: Mapping[str, Any]) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for key, prim in mapping.items():
        if key in ("0", "1"):
            continue
        name = object_name(prim)
        if name is not None:
            out.setdefault(name, []).append(int(key))
    return out


@dataclass(frozen=True)
class FoundationPosePair:
    """One pair: the frame folder and the object name."""

    frame_dir: Path
    states_path: Path
    name: str


class FoundationPoseReader(PairReader):
    """Pair records of FoundationPose-style Replicator renders (see module doc).

    Args:
      root: folder holding `<set>/<scene>/<sub_scene>/states.json` (`split` is ignored: the
        data has no split folders).
      max_occlusion: occlusion-ratio threshold of the filter (official 0.5).
      settings, max_pairs: as `BopReader`.
    """

    name = "foundationpose"

    @classmethod
    def from_config(cls, cfg) -> FoundationPoseReader:
        return cls(cfg.root, **cls._common(cfg))

    def __init__(
        self,
        root: str | Path,
        *,
        max_occlusion: float = 0.5,
        settings: RecordSettings | None = None,
        max_pairs: int = 0,
    ) -> None:
        super().__init__(settings=settings, max_pairs=max_pairs)
        self.root = require_dir(Path(root), "a FoundationPose render folder")
        self.max_occlusion = max_occlusion
        states = sorted(self.root.glob("*/*/*/states.json"))
        if not states:
            raise DatasetLayoutError(
                f"{self.root}: no '<set>/<scene>/<sub_scene>/states.json'; expected the "
                "FoundationPose Isaac-Replicator layout"
            )
        self._pairs = [pair for path in states for pair in self._index_sub_scene(path)]
        self.object_names = sorted({p.name for p in self._pairs})
        self._ids = {n: i + 1 for i, n in enumerate(self.object_names)}
        self._finish_index()
        log.info("%s: %d pairs; %s", self.root, len(self._pairs), self.skips.summary("frames"))

    def _index_sub_scene(self, states_path: Path) -> list[FoundationPosePair]:
        try:
            objects = load_json(states_path)["objects"]
        except (SampleSkipped, KeyError, TypeError) as err:
            self.skips.add(skips.ANNOTATION_INVALID, f"{states_path}: {err}")
            return []
        pairs = []
        for frame in sorted(p for p in states_path.parent.iterdir() if p.is_dir()):
            if not (frame / QUERY_PRODUCT).is_dir() or not (frame / REF_PRODUCT).is_dir():
                continue
            try:
                names = None
                for product in (QUERY_PRODUCT, REF_PRODUCT):
                    path = _mapping_file(frame / product)
                    found = set(_object_ids(load_json(path)))
                    names = found if names is None else names & found
            except (SampleSkipped, AttributeError, ValueError) as err:
                self.skips.add(skips.ANNOTATION_INVALID, f"{frame}: {err}")
                continue
            pairs.extend(
                FoundationPosePair(frame, states_path, n) for n in sorted(names) if n in objects
            )
        return pairs

    def _occlusion(self, product: Path, name: str) -> float:
        table_path = _file(product, "bounding_box_2d_loose", "npy")
        paths_path = _file(product, "bounding_box_2d_loose", "json", _BOX_PATHS)
        try:
            table = np.load(table_path, allow_pickle=False)
            prims = load_json(paths_path)
            last = table.dtype.names[-1]
        except (OSError, ValueError, TypeError) as err:
            raise SampleSkipped(skips.ANNOTATION_INVALID, f"{table_path}: {err}") from err
        for row, prim in zip(table, prims, strict=False):
            if object_name(prim) == name:
                return float(row[last])
        raise SampleSkipped(skips.OBJECT_NOT_VISIBLE, f"{table_path}: no box for {name}")

    def view(self, frame_dir: Path, product_name: str, name: str, ob_in_world) -> View:
        """Full-resolution view of object `name` in one render product."""
        product = frame_dir / product_name
        rgb = read_rgb(_file(product, "rgb", "png"))
        depth_path = _file(product, "distance_to_image_plane", "npy")
        try:
            depth = np.load(depth_path, allow_pickle=False).astype(np.float32)
        except (OSError, ValueError) as err:
            raise SampleSkipped(skips.IMAGE_UNREADABLE, f"{depth_path}: {err}") from err
        depth = check_shape(np.squeeze(depth), rgb.shape[:2], depth_path)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0))
        seg_path = _file(product, "instance_segmentation", "png")
        ids = check_shape(instance_ids(read_raw(seg_path)), rgb.shape[:2], seg_path)
        mapping_path = _mapping_file(product)
        wanted = _object_ids(load_json(mapping_path)).get(name)
        if not wanted:
            raise SampleSkipped(
                skips.ANNOTATION_INVALID, f"{mapping_path}: no instance id for object {name!r}"
            )
        params_path = _file(product, "camera_params", "json")
        K, world_in_cam = camera_from_params(load_json(params_path), str(params_path))
        return View(
            rgb=rgb,
            depth=depth,
            mask=np.isin(ids, wanted),
            K=K,
            pose=world_in_cam @ ob_in_world,
        )

    def _view_pair(self, pair: FoundationPosePair) -> ViewPair:
        objects = load_json(pair.states_path)["objects"]
        ob_in_world = _column_major(
            objects[pair.name]["transform_matrix_world"], f"{pair.states_path} {pair.name}"
        )
        for product in (REF_PRODUCT, QUERY_PRODUCT):
            ratio = self._occlusion(pair.frame_dir / product, pair.name)
            if ratio > self.max_occlusion:
                raise SampleSkipped(
                    skips.OCCLUDED, f"{pair.frame_dir}/{product} {pair.name}: {ratio:.2f}"
                )
        ref = self.view(pair.frame_dir, REF_PRODUCT, pair.name, ob_in_world)
        query = self.view(pair.frame_dir, QUERY_PRODUCT, pair.name, ob_in_world)
        return ViewPair(ref, query, ObjectInfo(self._ids[pair.name]))

    def model_points(self, obj_id: int) -> np.ndarray:
        raise DatasetLayoutError(
            f"{self.root}: the FoundationPose render layout holds no CAD models (object {obj_id})"
        )

    def models_info(self) -> dict[int, dict]:
        return {}
