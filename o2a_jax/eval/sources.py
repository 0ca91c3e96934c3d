"""Evaluation pair sources per protocol: the data readers wrapped as `ViewEvalSource`s.

`open_dataset_source(protocol, data_root, ...)` returns `(source, models)`: a random-access
source of `runner.EvalPair` (ids, pair record, full query view for VSD) and `scoring.ObjectModel`
per object id (model points, diameter, models_info, mesh). The readers are built with the
protocol's preprocessing settings, which cut their records. `DATASET_OPENERS` maps each
`EvalProtocol.layout` to the function that opens such a folder (one entry per layout).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.readers import BopReader, Real275Reader
from ..data.readers.base import DroppedTarget
from ..data.readers.obj import read_obj
from ..data.readers.ply import read_ply
from ..data.readers.real275 import DEFAULT_LIST_NAME, DEFAULT_SPLIT
from ..data.readers.validate import check_model_extent
from ..data.record_settings import RecordSettings
from ..data.skips import SkipCounter
from ..metrics.degree_cm import nocs_symmetry
from ..render.mesh import Mesh
from .bop_targets import (
    TARGETS_FILE,
    VISIB_MIN,
    Candidate,
    choose_instances,
    read_bop_targets,
)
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

MISSING_TARGET = "listed_target_without_pair"
OUTSIDE_PROTOCOL = "target_outside_protocol"
"""Index-skip reason of listed targets whose object is not one of the protocol's: counted and
reported, never rows of its table."""

__all__ = [
    "MISSING_TARGET",
    "OUTSIDE_PROTOCOL",
    "TARGETS_FILE",
    "DATASET_OPENERS",
    "BopEvalSource",
    "DatasetOpener",
    "DatasetOptions",
    "Real275EvalSource",
    "open_dataset_source",
    "read_bop_targets",
    "register_dataset_opener",
]


@dataclass(frozen=True)
class DatasetOptions:
    """How a dataset folder is opened (the eval.py dataset flags, docs/evaluation.md §7.6).

    all_targets: every annotated instance, ignoring the root's BOP target list.
    targets_file: a BOP target list to apply (also opts a pair-list protocol, TYO-L, in).
    pair_list: the Oryon instance_list.txt of a pair-list protocol; needed when the folder
      holds several.
    Both paths are absolute, else relative to the working directory, else to the data root
    (`resolve_flag_path`).
    allow_missing_models_info: Real275 without models_info.json: extreme-vertex diameters and no
      symmetries, written into the report as a deviation.
    accept_unit_mismatch: a failed unit plausibility check is logged, not an error.
    """

    all_targets: bool = False
    targets_file: str | None = None
    pair_list: str | None = None
    allow_missing_models_info: bool = False
    accept_unit_mismatch: bool = False


def _failed_target(dropped: DroppedTarget) -> FailedTarget:
    """The failure row of a target the reader dropped while indexing."""
    meta = PairMeta(
        scene_id=_scene_number(Path(dropped.scene)), im_id=dropped.im_id, obj_id=dropped.obj_id
    )
    return FailedTarget(meta, INDEX_PREFIX + dropped.reason, dropped.detail)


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
    `targets` ((scene, image, object) -> inst_count, read from `targets_path`) restricts the
    queries (docs/evaluation.md §7.6); those of objects outside `objects` are counted apart.
    `object_models` checks each model's extent against its diameter (the reader's
    `accept_unit_mismatch`).
    """

    def __init__(
        self,
        reader: BopReader,
        *,
        reference_query: bool,
        tracking: bool,
        targets: Mapping[tuple[int, int, int], int] | None = None,
        targets_path: Path = Path(TARGETS_FILE),
        objects: Collection[int] = (),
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
        self._dropped = reader.dropped_pairs if pair_list else reader.dropped
        self.failed_targets = [_failed_target(d) for d in self._dropped]
        if targets is not None:
            targets = self._outside_protocol(targets, objects, targets_path)
            self.indices = self._restrict(targets, targets_path)

    def _outside_protocol(self, targets, objects: Collection[int], path: Path) -> dict:
        """`targets` without those of objects outside `objects` (empty = every object), which
        are counted in `skips` under OUTSIDE_PROTOCOL (never failure rows of the table)."""
        if not objects:
            return dict(targets)
        outside = {k: n for k, n in targets.items() if k[2] not in objects}
        if outside:
            ids = sorted({k[2] for k in outside})
            self.skips.add(
                OUTSIDE_PROTOCOL,
                f"{path}: {sum(outside.values())} listed instance(s) of objects {ids}, not "
                "objects of this protocol (left out of its table)",
                count=sum(outside.values()),
            )
        return {k: n for k, n in targets.items() if k not in outside}

    def _restrict(self, targets: Mapping[tuple[int, int, int], int], path: Path) -> list[int]:
        """The pairs whose query is one of the chosen instances of a listed target ((scene,
        image, object) -> inst_count; `bop_targets.choose_instances`: visib_fract >= 0.1, best
        visible first); each listed instance without a pair is a failed target, with the
        reader's reason when it dropped such an instance (visib_fract >= VISIB_MIN or unknown,
        best visible first), else `MISSING_TARGET` (also counted in `skips`)."""
        candidates: dict[tuple[int, int, int], list[Candidate]] = {}
        for i in self.indices:
            q = self.reader.pair_instances(i)[1]
            key = (_scene_number(q.scene_dir), q.im_id, q.obj_id)
            if key in targets:
                candidates.setdefault(key, []).append(Candidate(i, q))
        kept, used = [], {}
        for key, count in targets.items():
            chosen = choose_instances(key, count, candidates.get(key, []), path)
            kept.extend(c.index for c in chosen)
            used[key] = len({c.instance for c in chosen})
        kept.sort()
        dropped = self._dropped_candidates()
        failed = []
        for key, n in used.items():
            known = dropped.get(key, [])
            for j in range(targets[key] - n):
                if j < len(known):
                    failed.append(_failed_target(known[j]))
                    continue
                meta = PairMeta(scene_id=key[0], im_id=key[1], obj_id=key[2])
                detail = (
                    f"listed in {path}, no usable annotated instance with visib_fract >= "
                    f"{VISIB_MIN}"
                )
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

    def _dropped_candidates(self) -> dict[tuple[int, int, int], list[DroppedTarget]]:
        """The reader's dropped instances that would have been target candidates (visib_fract
        >= VISIB_MIN, or unknown), by (scene, image, object), best visible first, unknown last."""
        dropped: dict[tuple[int, int, int], list[DroppedTarget]] = {}
        for d in self._dropped:
            if d.visib_fract is None or d.visib_fract >= VISIB_MIN:
                dropped.setdefault((_scene_number(Path(d.scene)), d.im_id, d.obj_id), []).append(d)
        for known in dropped.values():
            known.sort(key=lambda d: 1.0 if d.visib_fract is None else -d.visib_fract)
        return dropped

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
            points = np.asarray(self.reader.model_points(obj_id), np.float64)
            check_model_extent(
                points,
                info.diameter_m,
                f"{self.reader.models_dir / f'obj_{obj_id:06d}.ply'} (object {obj_id})",
                accept=self.reader.accept_unit_mismatch,
            )
            out[obj_id] = ObjectModel(
                obj_id=obj_id,
                points=points,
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
    computed without VSD). `skips` and `failed_targets`: the pair-list lines the reader could
    not use (each a failure row with its query's ids where readable); `deviations`: the
    reader's departures from the protocol (a missing models_info.json under its flag)."""

    def __init__(self, reader: Real275Reader) -> None:
        super().__init__(reader, reader.settings)
        self.reader = reader
        self.skips = SkipCounter({**reader.skips.as_dict()})
        self.deviations = tuple(reader.deviations)
        self.failed_targets = [_failed_target(d) for d in reader.dropped_pairs]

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
            points = np.asarray(self.reader.model_points(info.obj_id), np.float64)
            check_model_extent(
                points,
                info.diameter_m,
                f"{self.reader.model_dir / f'{name}_vertices.txt'} (models_info.json {name!r})",
                accept=self.reader.accept_unit_mismatch,
            )
            out[info.obj_id] = ObjectModel(
                obj_id=info.obj_id,
                points=points,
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


def resolve_flag_path(flag: str, value: str, root: Path) -> Path:
    """The file a path flag names: `value` if absolute, else relative to the working
    directory, else relative to the data root `root`; FileNotFoundError naming the flag and
    both paths tried."""
    path = Path(value)
    if path.is_absolute():
        if not path.is_file():
            raise FileNotFoundError(f"{flag}: {path} is not a file")
        return path
    for candidate in (path, root / path):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(
        f"{flag}: {value} is not a file (tried {path.absolute()} and {root / path})"
    )


def find_pair_list(root: Path, explicit: str | None, default: str | None = None) -> Path:
    """The Oryon pair list of a dataset folder: `explicit` (`--pair-list`, `resolve_flag_path`),
    else `root/default` when it exists (Real275: the paper's cross-scene split), else the one
    `instance_list.txt` under `root`. FileNotFoundError when there is none, ValueError listing
    them when there are several (no first-in-sorted-order guess)."""
    if explicit:
        return resolve_flag_path("--pair-list", explicit, root)
    if default and (root / default).is_file():
        return root / default
    found = sorted(root.glob(f"**/{DEFAULT_LIST_NAME}"))
    if not found:
        raise FileNotFoundError(
            f"data root {root}: no Oryon pair list (fixed_split/<split>/{DEFAULT_LIST_NAME})"
        )
    if len(found) > 1:
        listed = ", ".join(str(f.relative_to(root)) for f in found)
        raise ValueError(
            f"data root {root}: several pair lists ({listed}); choose one with --pair-list"
        )
    return found[0]


def _targets_path(protocol: EvalProtocol, root: Path, options: DatasetOptions) -> Path | None:
    """The BOP target list that applies (docs/evaluation.md §7.6): `--targets FILE` (any BOP
    protocol, opting a pair-list one in; `resolve_flag_path`), else the root's
    `test_targets_bop19.json` when the protocol follows BOP targets and `--all-targets` is off,
    else None. `--all-targets` on a protocol without BOP targets is refused (it would do
    nothing)."""
    if options.targets_file:
        if options.all_targets:
            raise ValueError("--targets and --all-targets: choose one")
        return resolve_flag_path("--targets", options.targets_file, root)
    if options.all_targets and not protocol.bop_targets:
        raise ValueError(
            f"--all-targets: {protocol.name} follows its pair list, not a BOP target list "
            "(nothing to turn off)"
        )
    root_file = root / TARGETS_FILE
    if not root_file.is_file() or options.all_targets:
        return None
    if not protocol.bop_targets:
        log.info(
            "%s: not applied; %s follows its pair list (--targets FILE applies a target list)",
            root_file,
            protocol.name,
        )
        return None
    return root_file


def open_dataset_source(
    protocol: EvalProtocol,
    data_root: str | Path,
    *,
    settings: RecordSettings,
    options: DatasetOptions = DatasetOptions(),
    metrics_mode: str = "default",
):
    """(source, object models) of a dataset protocol under `data_root`, its records cut with
    `settings` (`EvalProtocol.record_settings`), opened as `options` say.

    BOP layouts: the queries are the targets of the BOP target list that applies
    (`_targets_path`), else every annotated instance (pair-list protocols: the listed pairs).
    Every annotation is checked once here (`data.readers.validate`), and the units are probed
    on the first readable query of each scene. `--pair-list` on a protocol without a pair list
    and `--all-targets` on one without BOP targets are refused. VSD meshes come from `models/`,
    in official mode from the protocol's `official_vsd_mesh_dir` if set. Raises
    FileNotFoundError / `DatasetLayoutError` (a ValueError) naming what is missing or wrong.
    """
    if protocol.layout not in DATASET_OPENERS:
        raise ValueError(
            f"dataset {protocol.name!r}: layout {protocol.layout!r} has no opener; known "
            f"layouts: {', '.join(DATASET_OPENERS)} (eval.sources.DATASET_OPENERS)"
        )
    root = Path(data_root)
    if not root.is_dir():
        raise FileNotFoundError(f"--data-root: {root} is not a directory ({protocol.title})")
    return DATASET_OPENERS[protocol.layout](protocol, root, settings, options, metrics_mode)


def _open_real275(
    protocol: EvalProtocol,
    root: Path,
    settings: RecordSettings,
    options: DatasetOptions,
    metrics_mode: str,
):
    """(source, object models) of the Real275 pair list under `root` (the protocol and the
    metrics mode change nothing here)."""
    if options.targets_file or options.all_targets:
        raise ValueError("--targets / --all-targets: Real275 has no BOP targets (pair list)")
    default = f"fixed_split/{DEFAULT_SPLIT}/{DEFAULT_LIST_NAME}"
    reader = Real275Reader(
        root,
        pair_list=find_pair_list(root, options.pair_list, default),
        allow_missing_models_info=options.allow_missing_models_info,
        accept_unit_mismatch=options.accept_unit_mismatch,
        settings=settings,
    )
    source = Real275EvalSource(reader)
    models = source.object_models()
    reader.probe_units()
    return source, models


def _open_bop(
    protocol: EvalProtocol,
    root: Path,
    settings: RecordSettings,
    options: DatasetOptions,
    metrics_mode: str,
):
    """(source, object models) of a BOP-layout protocol under `root`."""
    if options.allow_missing_models_info:
        raise ValueError("--allow-missing-models-info: only for real275 (BOP needs models_info)")
    pairing = "pair_list" if protocol.reference_rule == "pair_list" else "first_view"
    if options.pair_list and pairing != "pair_list":
        raise ValueError(
            f"--pair-list: {protocol.name} pairs by its {protocol.reference_rule!r} rule, not a "
            "pair list"
        )
    reader = BopReader(
        root,
        protocol.split,
        pairing=pairing,
        pair_list=find_pair_list(root, options.pair_list) if pairing == "pair_list" else None,
        obj_ids=tuple(protocol.objects),
        accept_unit_mismatch=options.accept_unit_mismatch,
        settings=settings,
    )
    target_file = _targets_path(protocol, root, options)
    source = BopEvalSource(
        reader,
        reference_query=protocol.include_reference_query,
        tracking=protocol.tracking,
        targets=None if target_file is None else read_bop_targets(target_file),
        targets_path=target_file or Path(TARGETS_FILE),
        objects=tuple(protocol.objects),
        pair_list=pairing == "pair_list",
        mesh_dir=(
            protocol.official_vsd_mesh_dir
            if metrics_mode == "official" and protocol.official_vsd_mesh_dir
            else protocol.vsd_mesh_dir
        ),
    )
    if target_file is not None:
        log.info("%s: %d pairs of listed targets", target_file, len(source))
    models = source.object_models()
    queries = [reader.pair_instances(i)[1] for i in source.indices]
    reader.probe_units(queries)
    return source, models


DatasetOpener = Callable[
    [EvalProtocol, Path, RecordSettings, DatasetOptions, str], tuple[ViewEvalSource, dict]
]
"""`opener(protocol, root, settings, options, metrics_mode) -> (source, object models)`: a
dataset folder (an existing directory) as an evaluation source, its records cut with
`settings`; raises FileNotFoundError / ValueError naming what is missing or wrong."""

DATASET_OPENERS: dict[str, DatasetOpener] = {"bop": _open_bop, "real275": _open_real275}
"""`EvalProtocol.layout` -> the function that opens such a dataset folder."""


def register_dataset_opener(layout: str, opener: DatasetOpener) -> None:
    """Add the opener of dataset folders of `layout`; a taken layout is refused."""
    if layout in DATASET_OPENERS or layout == "synthetic":
        raise ValueError(f"dataset layout {layout!r}: the name is taken")
    DATASET_OPENERS[layout] = opener
