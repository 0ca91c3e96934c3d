"""BOP scene-wise datasets (LM, LM-O, YCB-V, T-LESS, TYO-L, OO3D-9D) -> pair records.

Layout (docs/evaluation.md §10.1): `<root>/<split>/<scene>/scene_camera.json, scene_gt.json,
[scene_gt_info.json], rgb/<im:06d>.png|jpg, depth/<im:06d>.png, mask_visib/<im:06d>_<k:06d>.png`
(scene folders may sit one level deeper, as in OO3D-9D `test/<category>/<scene>`), models in
`<root>/<models_dir>/obj_<id:06d>.ply` + `models_info.json` (mm). Poses: `cam_R_m2c`,
`cam_t_m2c / 1000` (m); depth m = png x depth_scale / 1000.

Pairing (docs/evaluation.md §7):
* "first_view" (LM / LM-O / YCB-V): per (scene, object) the first instance in `scene_camera`
  key order is the reference; every instance of that object in the scene, the reference
  included, is a query.
* "random_in_scene" (OO3D-9D): each instance is a query with a reference drawn uniformly from
  the instances of the same object in the same scene folder, fixed by `seed`: those passing the
  query filters (reference pool "filtered"), or every one of them before the query filters
  (`single_object_only`, `min_bbox_visib`; pool "all_views", the official OO3D-9D rule).
* "pair_list" (Oryon TYO-L `instance_list.txt`: `test, <scene_a> <img_a>, <scene_q> <img_q>,
  <obj_id>`).
A broken camera entry leaves its frame out of the index, a broken annotation only its instance
(counted in `skips`; the instances whose ids are still readable are listed in `dropped`, and
listed pairs that cannot be resolved in `dropped_pairs`, so an evaluation can count them as
failed targets); a missing or corrupt image, or a depth / mask of the wrong size raises
`SampleSkipped` at read time.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from o2a_jax.geometry.camera import validate_intrinsics

from .. import skips
from ..config import REFERENCE_POOLS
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
from .base import DroppedTarget, PairReader
from .ply import read_ply
from .validate import (
    check_depth_png,
    check_diameter,
    check_in_front,
    check_model_points,
    check_pose_depth,
    check_rotation,
    finite_number,
)

log = logging.getLogger(__name__)

PAIRINGS = ("first_view", "random_in_scene", "pair_list")


@dataclass(frozen=True, eq=False)
class BopInstance:
    """One annotated object instance: scene folder, image id, index k in scene_gt, pose (m);
    `frame_objects`: the number of annotations of its image in scene_gt.json.

    Equality is by `key` (scene folder, image id, k); the other fields take no part.
    """

    scene_dir: Path
    im_id: int
    k: int
    obj_id: int
    K: np.ndarray
    depth_scale: float
    pose: np.ndarray
    bbox_visib: tuple[int, int, int, int] | None
    visib_fract: float | None = None
    frame_objects: int = 1

    @property
    def key(self) -> tuple[Path, int, int]:
        """(scene folder, image id, index in scene_gt): identifies the instance."""
        return (self.scene_dir, self.im_id, self.k)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, BopInstance) and self.key == other.key

    def __hash__(self) -> int:
        return hash(self.key)


def _object_id(gt: Any) -> int | None:
    """The obj_id of a scene_gt.json entry when it is an integer (not a bool, float or string:
    no id is guessed), else None."""
    value = gt.get("obj_id") if isinstance(gt, dict) else None
    if isinstance(value, bool) or not isinstance(value, int):
        return None
    return value


def _floats(value: Any, n: int, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: expected {n} finite numbers, got {value!r}")
    return arr


def _parse_camera(cam) -> tuple[np.ndarray, float]:
    """(K, depth_scale) of one scene_camera.json entry; ValueError / KeyError naming the field
    (no default: a missing depth_scale would silently rescale every depth map). K must be a
    pinhole matrix the pair builder and MSPD accept (`geometry.camera.validate_intrinsics`)."""
    if "depth_scale" not in cam:
        raise KeyError("depth_scale (depth units of the PNG; no default is assumed)")
    depth_scale = finite_number(cam["depth_scale"], "depth_scale", positive=True)
    K = _floats(cam["cam_K"], 9, "cam_K").reshape(3, 3)
    validate_intrinsics(K, "cam_K")
    return K, depth_scale


def _visib_fract(info: Any) -> float | None:
    """The `visib_fract` of a scene_gt_info.json entry (None when absent), in [0, 1]."""
    if not isinstance(info, dict) or "visib_fract" not in info:
        return None
    value = finite_number(info["visib_fract"], "visib_fract")
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"visib_fract: expected in [0, 1], got {value!r}")
    return value


def _readable_visib_fract(info: Any) -> float | None:
    """`_visib_fract(info)`, or None when it is missing or invalid."""
    try:
        return _visib_fract(info)
    except (TypeError, ValueError):
        return None


def _parse_instance(scene_dir, im_id, k, K, depth_scale, gt, info) -> BopInstance:
    """One scene_gt.json annotation; ValueError / KeyError / TypeError on a broken entry,
    including a `cam_R_m2c` that scoring would refuse (`validate.check_rotation`). The
    visib_fract of `info` is read by the caller (`_visib_fract`, another file)."""
    pose = np.eye(4)
    pose[:3, :3] = _floats(gt["cam_R_m2c"], 9, "cam_R_m2c").reshape(3, 3)
    check_rotation(pose[:3, :3], "cam_R_m2c")
    pose[:3, 3] = _floats(gt["cam_t_m2c"], 3, "cam_t_m2c") / 1000.0
    bbox = None
    if info is not None and "bbox_visib" in info:
        bbox = tuple(int(v) for v in info["bbox_visib"])
    obj_id = _object_id(gt)
    if obj_id is None:
        raise ValueError(f"obj_id: expected an integer, got {gt['obj_id']!r}")
    return BopInstance(scene_dir, im_id, k, obj_id, K, depth_scale, pose, bbox)


def _listed_query(line: str) -> tuple[str, int, int] | None:
    """(scene folder name, image id, object id) of a pair-list line's query, or None."""
    try:
        _, _, view_q, obj = (part.strip() for part in line.split(","))
        scene, image = view_q.split()
        return f"{int(scene):06d}", int(image), int(obj)
    except ValueError:
        return None


class BopReader(PairReader):
    """Pair records of a BOP scene-wise split (see module doc).

    Args:
      root: dataset folder (holding `<split>/` and `<models_dir>/`).
      split: split folder name ("test", "train", "test_primesense"...).
      pairing: one of PAIRINGS. pair_list: path of the Oryon pair list (pairing "pair_list").
      models_dir: "models_eval" (metrics, docs/evaluation.md §1.5) or "models".
      models_info_path: explicit models_info JSON (OO3D: models_info_with_symmetry.json), a
        DatasetLayoutError naming it when missing; default: `<models_dir>/models_info.json`,
        else `<root>/models_info_with_symmetry.json`, else `<root>/models_info.json`.
      mask_dir: "mask_visib" (default, official) or "mask".
      obj_ids: keep only these objects (empty = all).
      single_object_only: keep only frames with one annotated object (OO3D official).
      min_bbox_visib: keep instances whose visible bbox w and h are >= this (OO3D: 50).
      reference_pool: one of REFERENCE_POOLS ("random_in_scene" only for "all_views"): the
        instances a reference is drawn from (module doc).
      seed: pairing seed ("random_in_scene").
      accept_unit_mismatch: read a depth PNG that is not 16-bit as it is (else the view is a
        `SampleSkipped` DEPTH_NOT_16_BIT naming the file).
      settings: the `RecordSettings` of the records. max_pairs: first N pairs (0 = all).

    `instances`: every instance pairs are made of (queries and the reference pool);
    `queries`: those of them that pass the query filters.
    """

    name = "bop"

    def __init__(
        self,
        root: str | Path,
        split: str = "test",
        *,
        pairing: str = "first_view",
        pair_list: str | Path | None = None,
        models_dir: str = "models_eval",
        models_info_path: str | Path | None = None,
        mask_dir: str = "mask_visib",
        obj_ids: Sequence[int] = (),
        single_object_only: bool = False,
        min_bbox_visib: int = 0,
        reference_pool: str = "filtered",
        seed: int = 0,
        accept_unit_mismatch: bool = False,
        settings: RecordSettings | None = None,
        max_pairs: int = 0,
    ) -> None:
        super().__init__(
            settings=settings, max_pairs=max_pairs, accept_unit_mismatch=accept_unit_mismatch
        )
        if pairing not in PAIRINGS:
            raise ValueError(f"pairing: expected one of {PAIRINGS}, got {pairing!r}")
        if reference_pool not in REFERENCE_POOLS or (
            reference_pool != "filtered" and pairing != "random_in_scene"
        ):
            raise ValueError(
                f"reference_pool: expected one of {REFERENCE_POOLS} ('filtered' unless pairing "
                f"'random_in_scene'), got {reference_pool!r} with pairing {pairing!r}"
            )
        self.root = require_dir(Path(root), "a BOP dataset folder")
        self.split_dir = require_dir(self.root / split, f"the BOP split folder '{split}'")
        self.models_dir = self.root / models_dir
        self.mask_dir = mask_dir
        self._models_info = self._load_models_info(models_info_path)
        self._points: dict[int, np.ndarray] = {}
        self._infos: dict[int, ObjectInfo] = {}
        self.dropped: list[DroppedTarget] = []
        self.dropped_pairs: list[DroppedTarget] = []
        self.behind_camera: list[BopInstance] = []
        wanted = set(obj_ids)
        indexed = [
            inst
            for inst in self._index(single_object_only and reference_pool == "filtered")
            if not wanted or inst.obj_id in wanted
        ]
        self.queries = {
            inst
            for inst in indexed
            if (not single_object_only or inst.frame_objects == 1)
            and self._big_enough(inst, min_bbox_visib)
        }
        self.instances = self._reference_pool(indexed, reference_pool)
        self.dropped = [d for d in self.dropped if not wanted or d.obj_id in wanted]
        self._check_objects()
        self.instances = [inst for inst in self.instances if self._in_front(inst)]
        self._pairs = self._make_pairs(pairing, pair_list, seed)
        self.dropped_pairs = [d for d in self.dropped_pairs if not wanted or d.obj_id in wanted]
        self._finish_index()
        log.info(
            "%s: %d instances, %d pairs; %s",
            self.split_dir,
            len(self.instances),
            len(self._pairs),
            self.skips.summary("frames"),
        )

    @classmethod
    def from_config(cls, cfg) -> BopReader:
        return cls(
            cfg.root,
            cfg.split,
            pairing=cfg.pairing,
            pair_list=cfg.pair_list or None,
            models_dir=cfg.models_dir,
            obj_ids=cfg.obj_ids,
            single_object_only=cfg.single_object_only,
            min_bbox_visib=cfg.min_bbox_visib,
            reference_pool=cfg.reference_pool,
            models_info_path=Path(cfg.root) / cfg.models_info if cfg.models_info else None,
            seed=cfg.seed,
            **cls._common(cfg),
        )

    # -- index -------------------------------------------------------------------------------
    def _load_models_info(self, explicit) -> dict[int, dict]:
        if explicit and not Path(explicit).is_file():
            raise DatasetLayoutError(f"{explicit}: no such models_info JSON (named explicitly)")
        candidates = (
            [Path(explicit)]
            if explicit
            else [
                self.models_dir / "models_info.json",
                self.root / "models_info_with_symmetry.json",
                self.root / "models_info.json",
            ]
        )
        for path in candidates:
            if path.is_file():
                self._models_info_path = path
                try:
                    return {int(k): v for k, v in load_json(path).items()}
                except SampleSkipped as err:
                    raise DatasetLayoutError(f"{path}: unreadable models_info ({err})") from err
        raise DatasetLayoutError(
            f"{self.root}: no models_info JSON; expected one of {[str(c) for c in candidates]}"
        )

    def _scene_dirs(self) -> list[Path]:
        patterns = ("*/scene_gt.json", "*/*/scene_gt.json")
        found = sorted({p.parent for pat in patterns for p in self.split_dir.glob(pat)})
        if not found:
            raise DatasetLayoutError(
                f"{self.split_dir}: no scene folder; expected BOP scene-wise layout "
                "<split>/<scene>/scene_gt.json (+ scene_camera.json, rgb/, depth/, mask_visib/)"
            )
        return found

    def _index(self, single_object_only: bool) -> list[BopInstance]:
        """Every annotated instance; a broken camera entry skips its frame, a broken annotation
        only its instance, an image annotated in scene_gt.json without a camera entry is a
        counted skip (each with file, image and field in the log)."""
        instances: list[BopInstance] = []
        for scene_dir in self._scene_dirs():
            try:
                cams = load_json(scene_dir / "scene_camera.json")
                gts = load_json(scene_dir / "scene_gt.json")
                info_path = scene_dir / "scene_gt_info.json"
                infos = load_json(info_path) if info_path.is_file() else {}
            except SampleSkipped as err:
                self.skips.add(err.reason, err.detail)
                continue
            for im_key in sorted(set(gts) - set(cams), key=str):
                detail = (
                    f"{scene_dir / 'scene_camera.json'}: no entry for image {im_key} "
                    f"(annotated in scene_gt.json)"
                )
                self.skips.add(skips.ANNOTATION_INVALID, detail, count=len(gts[im_key]) or 1)
                self._drop_frame(scene_dir, im_key, gts[im_key], detail, infos.get(im_key))
            for im_key, cam in cams.items():
                if im_key not in gts:
                    continue
                try:
                    K, depth_scale = _parse_camera(cam)
                except (KeyError, TypeError, ValueError) as err:
                    where = f"{scene_dir / 'scene_camera.json'} image {im_key}"
                    self.skips.add(skips.ANNOTATION_INVALID, f"{where}: {err}")
                    self._drop_frame(
                        scene_dir, im_key, gts[im_key], f"{where}: {err}", infos.get(im_key)
                    )
                    continue
                if single_object_only and len(gts[im_key]) != 1:
                    continue
                frame_infos = infos.get(im_key) or []
                for k, gt in enumerate(gts[im_key]):
                    info = frame_infos[k] if k < len(frame_infos) else None
                    where = f"{scene_dir / 'scene_gt.json'} image {im_key} annotation {k}"
                    try:
                        inst = _parse_instance(scene_dir, int(im_key), k, K, depth_scale, gt, info)
                        where = f"{info_path} image {im_key} annotation {k}"
                        inst = dataclasses.replace(
                            inst, visib_fract=_visib_fract(info), frame_objects=len(gts[im_key])
                        )
                    except (KeyError, TypeError, ValueError) as err:
                        self.skips.add(skips.ANNOTATION_INVALID, f"{where}: {err}")
                        self._drop_frame(scene_dir, im_key, [gt], f"{where}: {err}", [info])
                        continue
                    instances.append(inst)
        return instances

    def _drop_frame(
        self, scene_dir: Path, im_key: Any, gts: Any, detail: str, infos: Any = None
    ) -> None:
        """Record the instances of `gts` (annotations of image `im_key`) whose ids are readable
        as dropped targets (`dropped`), with their visib_fract from `infos` (the matching
        scene_gt_info.json entries) where it is readable."""
        try:
            im_id = int(im_key)
        except (TypeError, ValueError):
            return
        infos = infos if isinstance(infos, list) else []
        for k, gt in enumerate(gts if isinstance(gts, list) else []):
            obj_id = _object_id(gt)
            if obj_id is None:
                continue
            visib = _readable_visib_fract(infos[k] if k < len(infos) else None)
            self.dropped.append(
                DroppedTarget(
                    scene_dir.name, im_id, obj_id, skips.ANNOTATION_INVALID, detail, visib
                )
            )

    def _check_objects(self) -> None:
        """DatasetLayoutError naming models_info's path and the object ids it lacks (or whose
        diameter it lacks) among the indexed instances: no diameter is guessed. Each present
        entry is checked as scoring will use it (`validate.check_diameter`, via
        `object_info`)."""
        ids = sorted({inst.obj_id for inst in self.instances})
        missing = [i for i in ids if i not in self._models_info]
        no_diameter = [
            i for i in ids if i in self._models_info and "diameter" not in self._models_info[i]
        ]
        if missing or no_diameter:
            raise DatasetLayoutError(
                f"{self._models_info_path}: objects {missing} have no entry"
                + (f", objects {no_diameter} no 'diameter'" if no_diameter else "")
                + " (needed: the diameter in mm and the symmetries of every annotated object)"
            )
        for obj_id in ids:
            self.object_info(obj_id)

    def _in_front(self, inst: BopInstance) -> bool:
        """False (a counted drop naming file, entry and field) when the GT pose puts a model
        point at or behind the camera, which MSPD would refuse after the predictions. Objects
        without a model file are left to the evaluation, which refuses them."""
        path = self.models_dir / f"obj_{inst.obj_id:06d}.ply"
        if not path.is_file():
            return True
        where = f"{inst.scene_dir / 'scene_gt.json'} image {inst.im_id} annotation {inst.k}"
        points = self.model_points(inst.obj_id)  # a broken model stops the run, naming it
        try:
            check_in_front(inst.pose, points, "cam_R_m2c, cam_t_m2c")
        except ValueError as err:
            self.behind_camera.append(inst)
            detail = f"{where}: {err} (model {path})"
            self.skips.add(skips.ANNOTATION_INVALID, detail)
            self.dropped.append(
                DroppedTarget(
                    inst.scene_dir.name,
                    inst.im_id,
                    inst.obj_id,
                    skips.ANNOTATION_INVALID,
                    detail,
                    inst.visib_fract,
                )
            )
            return False
        return True

    def _reference_pool(self, indexed: list[BopInstance], pool: str) -> list[BopInstance]:
        """The instances pairs are made of: the queries ("filtered"), or ("all_views") every
        indexed instance of a (scene folder, object) that has a query."""
        if pool == "filtered":
            return [inst for inst in indexed if inst in self.queries]
        groups = {(q.scene_dir, q.obj_id) for q in self.queries}
        return [inst for inst in indexed if (inst.scene_dir, inst.obj_id) in groups]

    @staticmethod
    def _big_enough(inst: BopInstance, min_bbox: int) -> bool:
        if min_bbox <= 0:
            return True
        return inst.bbox_visib is not None and min(inst.bbox_visib[2:]) >= min_bbox

    def _make_pairs(self, pairing, pair_list, seed) -> list[tuple[int, int]]:
        if pairing == "pair_list":
            if not pair_list:
                raise ValueError("pair_list: a path is required for pairing 'pair_list'")
            return self._listed_pairs(Path(pair_list))
        groups: dict[tuple[Path, int], list[int]] = {}
        for i, inst in enumerate(self.instances):
            groups.setdefault((inst.scene_dir, inst.obj_id), []).append(i)
        pairs = []
        for g, members in enumerate(groups.values()):
            if pairing == "first_view":
                pairs.extend((members[0], q) for q in members)
            else:
                queries = [q for q in members if self.instances[q] in self.queries]
                rng = np.random.default_rng([seed, g])
                refs = rng.integers(0, len(members), size=len(queries))
                pairs.extend((members[r], q) for r, q in zip(refs, queries, strict=True))
        return pairs

    def _listed_pairs(self, path: Path) -> list[tuple[int, int]]:
        lookup: dict[tuple[str, int, int], int] = {}
        for i, inst in enumerate(self.instances):
            lookup.setdefault((inst.scene_dir.name, inst.im_id, inst.obj_id), i)
        dropped = {(d.scene, d.im_id, d.obj_id): d.detail for d in self.dropped}
        pairs = []
        for line in read_lines(path):
            try:
                _, view_a, view_q, obj = (part.strip() for part in line.split(","))
                (sa, ia), (sq, iq) = view_a.split(), view_q.split()
                key_a = (f"{int(sa):06d}", int(ia), int(obj))
                key_q = (f"{int(sq):06d}", int(iq), int(obj))
                pairs.append((lookup[key_a], lookup[key_q]))
            except (KeyError, ValueError) as err:
                known = dropped.get(err.args[0]) if isinstance(err, KeyError) else None
                detail = f"{path}: pair {line!r} ({known or err})"
                self.skips.add(skips.ANNOTATION_INVALID, detail)
                query = _listed_query(line)
                if query is not None:
                    self.dropped_pairs.append(
                        DroppedTarget(*query, reason=skips.ANNOTATION_INVALID, detail=detail)
                    )
        return pairs

    # -- records -----------------------------------------------------------------------------
    def view(self, inst: BopInstance, *, depth_png: np.ndarray | None = None) -> View:
        """Full-resolution view of one instance (SampleSkipped on unreadable / mis-sized files);
        `depth_png`: its depth PNG when already read (the unit probe), else read here."""
        stem = f"{inst.im_id:06d}"
        rgb_path = inst.scene_dir / "rgb" / f"{stem}.png"
        if not rgb_path.is_file():
            rgb_path = rgb_path.with_suffix(".jpg")
        rgb = read_rgb(rgb_path)
        depth_path = inst.scene_dir / "depth" / f"{stem}.png"
        if depth_png is None:
            depth_png = read_raw(depth_path)
        depth_png = check_shape(depth_png, rgb.shape[:2], depth_path)
        if depth_png.ndim != 2:
            raise SampleSkipped(skips.SHAPE_MISMATCH, f"{depth_path}: expected 1 channel")
        depth_png = self.depth_16_bit(depth_png, depth_path)
        mask_path = inst.scene_dir / self.mask_dir / f"{stem}_{inst.k:06d}.png"
        mask = check_shape(read_raw(mask_path), rgb.shape[:2], mask_path)
        mask = (mask if mask.ndim == 2 else mask[:, :, 0]) > 0
        depth = (depth_png.astype(np.float64) * inst.depth_scale / 1000.0).astype(np.float32)
        return View(rgb=rgb, depth=depth, mask=mask, K=inst.K, pose=inst.pose)

    def object_info(self, obj_id: int) -> ObjectInfo:
        """Id, diameter (m) and models_info entry (mm) of `obj_id`, checked and built once per
        object (every pair of the object shares it, with its symmetry cache)."""
        if obj_id not in self._infos:
            entry = self._models_info.get(obj_id)
            if entry is None or "diameter" not in entry:
                raise DatasetLayoutError(
                    f"{self._models_info_path}: no entry with a 'diameter' for object {obj_id}"
                )
            diameter_mm = check_diameter(entry, f"{self._models_info_path}: object {obj_id}")
            self._infos[obj_id] = ObjectInfo(
                obj_id=obj_id, diameter_m=diameter_mm / 1000.0, models_info=entry
            )
        return self._infos[obj_id]

    def pair_instances(self, index: int) -> tuple[BopInstance, BopInstance]:
        """(reference, query) instances of pair `index`."""
        ref, query = self._pairs[index]
        return self.instances[ref], self.instances[query]

    def _view_pair(self, pair) -> ViewPair:
        ref, query = self.instances[pair[0]], self.instances[pair[1]]
        query_view = self.view(query)  # first: a broken query is the reason a target fails
        return ViewPair(self.view(ref), query_view, self.object_info(query.obj_id))

    def model_points(self, obj_id: int) -> np.ndarray:
        if obj_id not in self._points:
            path = self.models_dir / f"obj_{obj_id:06d}.ply"
            if not path.is_file():
                raise DatasetLayoutError(f"{path}: missing model of object {obj_id}")
            points = check_model_points(read_ply(path).vertices, path) / 1000.0
            self._points[obj_id] = points.astype(np.float32)
        return self._points[obj_id]

    def models_info(self) -> dict[int, dict]:
        return dict(self._models_info)

    def probe_units(self, instances: Sequence[BopInstance]) -> int:
        """Unit plausibility (`validate`) in each scene folder on the first of `instances` whose
        files can be read and whose mask has valid depth: a 16-bit depth PNG, and its GT depth
        within the object's diameter of the depth map at its mask. A scene none of whose
        `instances` can be probed is probed on its instances dropped as behind the camera
        (`behind_camera`: a whole scene behind the camera is a translation in the wrong unit).
        `UnitMismatch` naming the files unless `accept_unit_mismatch` (a warning); unreadable
        files are left to the pair's own read. Returns the number of scenes probed."""
        probed: set[Path] = set()
        for inst in [*instances, *self.behind_camera]:
            if inst.scene_dir not in probed and self._probe(inst):
                probed.add(inst.scene_dir)
        return len(probed)

    def _probe(self, inst: BopInstance) -> bool:
        """The unit checks on one instance (its depth PNG read once); False when its files
        cannot be read or its mask has no valid depth (nothing checked)."""
        depth_path = inst.scene_dir / "depth" / f"{inst.im_id:06d}.png"
        accept = self.accept_unit_mismatch
        try:
            depth_png = read_raw(depth_path)
            check_depth_png(depth_png, depth_path, accept=accept)
            view = self.view(inst, depth_png=depth_png)
        except SampleSkipped:
            return False
        return check_pose_depth(
            view.depth,
            view.mask,
            float(inst.pose[2, 3]),
            self.object_info(inst.obj_id).diameter_m,
            f"{inst.scene_dir / 'scene_gt.json'} image {inst.im_id} annotation {inst.k} "
            f"(cam_t_m2c) vs {depth_path} (depth_scale {inst.depth_scale:g})",
            accept=accept,
        )
