"""Evaluation pair sources per protocol: the data readers wrapped as `ViewEvalSource`s.

`open_dataset_source(protocol, data_root, ...)` returns `(source, models)`: a random-access
source of `runner.EvalPair` (ids, pair record, full query view for VSD) and `scoring.ObjectModel`
per object id (model points, diameter, models_info, mesh). The readers are built with the
protocol's preprocessing settings, which cut their records.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..data.readers import BopReader, Real275Reader
from ..data.readers.obj import read_obj
from ..data.readers.ply import read_ply
from ..data.record_settings import RecordSettings
from ..data.skips import SkipCounter
from ..metrics.degree_cm import nocs_symmetry
from ..render.mesh import Mesh
from .failures import INDEX_PREFIX, FailedTarget
from .protocols import EvalProtocol
from .runner import PairMeta
from .scoring import ObjectModel
from .view_eval_source import ViewEvalSource

MESH_DIR = "models"
"""Default BOP folder with the meshes rendered for VSD (`EvalProtocol.vsd_mesh_dir`; models_eval
holds the resampled points); the official evaluator renders `EvalProtocol.official_vsd_mesh_dir`
instead in official mode."""

log = logging.getLogger(__name__)

TARGETS_FILE = "test_targets_bop19.json"
MISSING_TARGET = "listed_target_without_pair"


def _scene_number(scene_dir: Path) -> int:
    digits = "".join(ch for ch in scene_dir.name if ch.isdigit())
    return int(digits) if digits else 0


class BopEvalSource(ViewEvalSource):
    """A `BopReader` (LM, LM-O, YCB-V, TYO-L) as an evaluation source.

    The query view is read once and used both for the record and as VSD test depth.
    `reference_query` False drops the pairs whose query is the reference image itself.
    `skips` tallies what the reader left out while indexing; `failed_targets` lists the targets
    among them (`failures.FailedTarget`, reason "index: ..."): with a BOP target list, each
    listed instance without a pair; with a pair list, each line that names an unusable view;
    otherwise each annotated instance of a protocol object whose annotation was unusable.
    """

    def __init__(
        self,
        reader: BopReader,
        *,
        reference_query: bool,
        tracking: bool,
        targets: Mapping[tuple[int, int, int], int] | None = None,
        pair_list: bool = False,
        mesh_dir: str = MESH_DIR,
    ) -> None:
        super().__init__(
            reader,
            reader.settings,
            [
                i for i in range(len(reader))
                if reference_query or reader.pair_instances(i)[0] != reader.pair_instances(i)[1]
            ],
        )  # fmt: skip
        self.reader = reader
        self.tracking = tracking
        self.mesh_dir = mesh_dir
        self.skips = SkipCounter({**reader.skips.as_dict()})
        dropped = reader.dropped_pairs if pair_list else reader.dropped
        self.failed_targets = [
            FailedTarget(
                PairMeta(scene_id=_scene_number(Path(d.scene)), im_id=d.im_id, obj_id=d.obj_id),
                INDEX_PREFIX + d.reason,
                d.detail,
            )
            for d in dropped
        ]
        if targets is not None:
            self.indices = self._restrict(targets)

    def _restrict(self, targets: Mapping[tuple[int, int, int], int]) -> list[int]:
        """The pairs whose query is a listed target ((scene, image, object) -> instance count:
        the first `inst_count` instances of that object in that image); each listed instance
        without a pair is a failed target, with the reader's reason when it dropped that
        instance, else `MISSING_TARGET` (also counted in `skips`)."""
        kept, used = [], dict.fromkeys(targets, 0)
        for i in self.indices:
            q = self.reader.pair_instances(i)[1]
            key = (_scene_number(q.scene_dir), q.im_id, q.obj_id)
            if key in used and used[key] < targets[key]:
                used[key] += 1
                kept.append(i)
        dropped: dict[tuple[int, int, int], list[FailedTarget]] = {}
        for f in self.failed_targets:
            dropped.setdefault((f.meta.scene_id, f.meta.im_id, f.meta.obj_id), []).append(f)
        failed = []
        for key, n in used.items():
            known = dropped.get(key, [])
            for j in range(targets[key] - n):
                if j < len(known):
                    failed.append(known[j])
                    continue
                meta = PairMeta(scene_id=key[0], im_id=key[1], obj_id=key[2])
                detail = f"listed in {TARGETS_FILE}, no usable annotated instance"
                failed.append(FailedTarget(meta, INDEX_PREFIX + MISSING_TARGET, detail))
        self.failed_targets = failed
        missing = sum(f.reason == INDEX_PREFIX + MISSING_TARGET for f in failed)
        if missing:
            first = next(f.meta for f in failed if f.reason == INDEX_PREFIX + MISSING_TARGET)
            self.skips.add(
                MISSING_TARGET,
                f"{missing} listed target instance(s) without a pair, e.g. scene "
                f"{first.scene_id} image {first.im_id} object {first.obj_id}",
                count=missing,
            )
        return kept

    def meta(self, index: int) -> PairMeta:
        """The ids of pair `index` (no file is read)."""
        ref, query = self.reader.pair_instances(self.indices[index])
        sequence = f"{ref.scene_dir.name}/{ref.obj_id}/{ref.im_id}" if self.tracking else ""
        return PairMeta(
            scene_id=_scene_number(query.scene_dir),
            im_id=query.im_id,
            obj_id=query.obj_id,
            ref_scene_id=_scene_number(ref.scene_dir),
            ref_im_id=ref.im_id,
            sequence=sequence,
        )

    def object_models(self) -> dict[int, ObjectModel]:
        """Model points (models_eval), diameters, symmetries and meshes (`mesh_dir`) per
        object."""
        ids = sorted({self.reader.pair_instances(i)[1].obj_id for i in self.indices})
        out = {}
        for obj_id in ids:
            info = self.reader.object_info(obj_id)
            out[obj_id] = ObjectModel(
                obj_id=obj_id,
                points=np.asarray(self.reader.model_points(obj_id), np.float64),
                diameter_m=info.diameter_m,
                models_info=info.models_info,
                mesh=_bop_mesh(self.reader.root / self.mesh_dir / f"obj_{obj_id:06d}.ply"),
            )
        return out


def _bop_mesh(path: Path) -> Mesh | None:
    """The mesh at `path` (mm -> m) for VSD, or None when missing or without faces (logged;
    the report then labels its AR as computed without VSD)."""
    if not path.is_file():
        log.warning("%s: no mesh; VSD not computed for this object (AR without VSD)", path)
        return None
    ply = read_ply(path)
    faces = getattr(ply, "faces", None)
    if faces is None or len(faces) == 0:
        log.warning("%s: no faces; VSD not computed for this object (AR without VSD)", path)
        return None
    return Mesh(vertices=np.asarray(ply.vertices, np.float64) / 1000.0, faces=faces)


class Real275EvalSource(ViewEvalSource):
    """The Oryon Real275 pair list as an evaluation source; VSD renders the NOCS mesh
    `obj_models/real_test/<name>.obj` (metres) where it exists (else AR is labelled as
    computed without VSD)."""

    def __init__(self, reader: Real275Reader) -> None:
        super().__init__(reader, reader.settings)
        self.reader = reader

    def meta(self, index: int) -> PairMeta:
        """The ids of pair `index`."""
        pair = self.reader.pair(self.indices[index])
        return PairMeta(
            scene_id=pair.query[0],
            im_id=pair.query[1],
            obj_id=self.reader.object_id(pair.model),
            ref_scene_id=pair.ref[0],
            ref_im_id=pair.ref[1],
        )

    def object_models(self) -> dict[int, ObjectModel]:
        out = {}
        for name in self.reader.object_names:
            info = self.reader.object_info(name)
            category = name.split("_")[0]
            out[info.obj_id] = ObjectModel(
                obj_id=info.obj_id,
                points=np.asarray(self.reader.model_points(info.obj_id), np.float64),
                diameter_m=info.diameter_m,
                models_info=info.models_info,
                mesh=_obj_mesh(self.reader.model_dir / f"{name}.obj"),
                nocs_symmetry=nocs_symmetry(category),
            )
        return out


def _obj_mesh(path: Path) -> Mesh | None:
    """The OBJ mesh at `path` (metres) for VSD, or None when the file is missing (logged)."""
    if not path.is_file():
        log.warning("%s: no mesh; VSD not computed for this object (AR without VSD)", path)
        return None
    obj = read_obj(path)
    return Mesh(vertices=obj.vertices, faces=obj.faces)


def _find_pair_list(root: Path) -> Path:
    found = sorted(root.glob("**/instance_list.txt"))
    if not found:
        raise FileNotFoundError(
            f"data root {root}: no Oryon pair list (fixed_split/<split>/instance_list.txt)"
        )
    return found[0]


def read_bop_targets(path: Path) -> dict[tuple[int, int, int], int]:
    """{(scene_id, im_id, obj_id): inst_count} of a BOP `test_targets_bop19.json`; ValueError
    naming the file, entry and field on anything else."""
    try:
        entries = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: unreadable BOP target list ({err})") from err
    if not isinstance(entries, list):
        raise ValueError(f"{path}: expected a list of targets, got {type(entries).__name__}")
    out: dict[tuple[int, int, int], int] = {}
    for i, entry in enumerate(entries):
        try:
            key = (int(entry["scene_id"]), int(entry["im_id"]), int(entry["obj_id"]))
            out[key] = out.get(key, 0) + int(entry["inst_count"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(
                f"{path}: entry {i}: expected scene_id, im_id, obj_id, inst_count ({err!r})"
            ) from err
    return out


def open_dataset_source(
    protocol: EvalProtocol,
    data_root: str | Path,
    *,
    settings: RecordSettings,
    all_targets: bool = False,
    metrics_mode: str = "default",
):
    """(source, object models) of a dataset protocol under `data_root`, its records cut with
    `settings` (`EvalProtocol.record_settings`).

    BOP layouts: when `<data_root>/test_targets_bop19.json` exists the queries are its targets
    (the BOP challenge's test set), unless `all_targets` (every annotated instance). VSD meshes
    come from `models/`, in official mode from the protocol's `official_vsd_mesh_dir` if set.
    Raises FileNotFoundError / `DatasetLayoutError` (a ValueError) naming what is missing.
    """
    root = Path(data_root)
    if not root.is_dir():
        raise FileNotFoundError(f"--data-root: {root} is not a directory ({protocol.title})")
    if protocol.name == "real275":
        reader = Real275Reader(root, settings=settings)
        source = Real275EvalSource(reader)
    else:
        pairing = "pair_list" if protocol.reference_rule == "pair_list" else "first_view"
        reader = BopReader(
            root,
            protocol.split,
            pairing=pairing,
            pair_list=_find_pair_list(root) if pairing == "pair_list" else None,
            obj_ids=tuple(protocol.objects),
            settings=settings,
        )
        target_file = root / TARGETS_FILE
        targets = (
            None if all_targets or not target_file.is_file() else read_bop_targets(target_file)
        )
        source = BopEvalSource(
            reader,
            reference_query=protocol.include_reference_query,
            tracking=protocol.tracking,
            targets=targets,
            pair_list=pairing == "pair_list",
            mesh_dir=(
                protocol.official_vsd_mesh_dir
                if metrics_mode == "official" and protocol.official_vsd_mesh_dir
                else protocol.vsd_mesh_dir
            ),
        )
        if targets is not None:
            log.info(
                "%s: %d listed targets, %d pairs", target_file, sum(targets.values()), len(source)
            )
    return source, source.object_models()
