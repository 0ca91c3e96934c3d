"""`o2a-shards write` converting released dataset folders (EVALUATION 10.2, 10.3), written here
by hand: shard ranges side by side, resume after a kill, progress lines, refusals."""

import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import types
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest
from helpers.dataset_folders import K_BOP, box_mask, depth_png, rot, write_fp
from helpers.sources import BreaksAt

from o2a_jax.cli import shards as shards_cli
from o2a_jax.data.readers.ply import write_ply
from o2a_jax.data.shards import ShardedPairSource, shard_name, write_shards
from o2a_jax.data.shards import writer as shard_writer
from o2a_jax.data.skips import OCCLUDED, SampleSkipped

# OO3D-9D training scenes `<name>_<sub>_<frame>`: im_id -> [(obj_id, mask box y0 x0 y1 x1, R)]
OO3D_SCENES = {
    "mug_0001_0": {
        0: [(1, (5, 5, 25, 30), (0.1, 0, 0))],
        1: [(1, (6, 8, 30, 34), (0.2, 0.1, 0))],
        2: [(1, (4, 4, 24, 28), (0, 0, 0.3))],
        3: [(1, (5, 5, 25, 30), (0, 0.2, 0)), (2, (30, 40, 45, 60), (0, 0, 0))],  # two objects
        4: [(1, (5, 5, 12, 30), (0.1, 0.1, 0))],  # visible box 7 px high: under min_bbox_visib
    },
    "mug_0001_1": {
        0: [(1, (8, 8, 30, 36), (0.3, 0, 0.1))],
        1: [(1, (10, 6, 32, 30), (0.2, 0.2, 0))],
    },
    "bottle_0002_0": {
        0: [(2, (10, 10, 40, 50), (0.3, 0, 0.1))],
        1: [(2, (12, 12, 40, 52), (0.2, 0, 0.1))],
        2: [(2, (14, 8, 38, 44), (0.1, 0.1, 0.1))],
    },
}
OO3D_INFO = {
    "1": {"diameter": 120.0},
    "2": {"diameter": 80.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
}
RECORD_SETS = ["crop_size=16", "max_symmetries=64", "roc_rule=clip", "min_query_pixels=10"]
LAYOUTS = {  # layout -> (source, CLI arguments); OO3D filters as official, the box scaled down
    "oo3d": ("bop", ["--split", "train", "--set", "pairing=random_in_scene", "--set",
                     "single_object_only=true", "--set", "min_bbox_visib=12"]),
    "foundationpose": ("foundationpose", []),
}  # fmt: skip
NUM_SHARDS = 4


def _write_bop_scene(sdir, frames):
    """A BOP scene folder (EVALUATION 10.1): camera, GT, GT info, meta, RGB, depth, masks;
    each translation's depth is the median depth PNG value (mm) in its mask box."""
    for sub in ("rgb", "depth", "mask_visib"):
        (sdir / sub).mkdir(parents=True)
    cams, gts, infos, depth = {}, {}, {}, depth_png(700)
    for im, objs in frames.items():
        cams[str(im)] = {"cam_K": K_BOP, "depth_scale": 1.0}
        gts[str(im)] = [
            {"obj_id": o, "cam_R_m2c": rot(*r).reshape(-1).tolist(),
             "cam_t_m2c": [0.0, 0.0, float(np.median(depth[b[0]:b[2], b[1]:b[3]]))]}
            for o, b, r in objs
        ]  # fmt: skip
        infos[str(im)] = [
            {"bbox_visib": [b[1], b[0], b[3] - b[1], b[2] - b[0]], "visib_fract": 0.9}
            for _, b, _ in objs
        ]
        rgb = np.random.default_rng(im).integers(0, 255, (*depth.shape, 3), np.uint8)
        cv2.imwrite(str(sdir / "rgb" / f"{im:06d}.png"), rgb)
        cv2.imwrite(str(sdir / "depth" / f"{im:06d}.png"), depth)
        for k, (_, box, _) in enumerate(objs):
            cv2.imwrite(str(sdir / "mask_visib" / f"{im:06d}_{k:06d}.png"), box_mask(*box))
    for name, value in (("scene_camera", cams), ("scene_gt", gts), ("scene_gt_info", infos),
                        ("scene_meta", {})):  # fmt: skip
        (sdir / f"{name}.json").write_text(json.dumps(value))


def _write_oo3d(root):
    """An OO3D-9D (OV9D release, EVALUATION 10.3) training folder: object tables and models at
    the top (symmetries in models_info_with_symmetry.json), one BOP scene per `train/` folder."""
    root.mkdir(parents=True)
    tables = {
        "models_info.json": {k: {"diameter": v["diameter"]} for k, v in OO3D_INFO.items()},
        "models_info_with_symmetry.json": OO3D_INFO,
        "class_list.json": ["mug", "bottle"],
        "name2oid.json": {"mug_0001": 1, "bottle_0002": 2},
        "oid2cid.json": {"1": 0, "2": 1},
        "cid2oid.json": {"0": [1], "1": [2]},
    }
    for name, table in tables.items():
        (root / name).write_text(json.dumps(table))
    for models in ("models", "models_eval"):
        (root / models).mkdir()
        write_ply(root / models / "obj_000001.ply", np.diag([40.0, 50.0, 60.0]))
        write_ply(root / models / "obj_000002.ply", np.array([[25.0, 25, 25], [-25, -25, -25]]))
    for folder, frames in OO3D_SCENES.items():
        _write_bop_scene(root / "train" / folder, frames)
    return root


def _write_foundationpose(root):
    """FoundationPose renders (EVALUATION 10.2): 2 GSO scenes x 2 sub-scenes x 2 frames x 2
    objects, the box occluded in each frame's reference view."""
    write_fp(root)
    gso = root / "gso"
    shutil.copytree(gso / "scene_0" / "0" / "000000", gso / "scene_0" / "0" / "000001")
    shutil.copytree(gso / "scene_0" / "0", gso / "scene_0" / "1")
    shutil.copytree(gso / "scene_0", gso / "scene_1")
    return root


def _argv(layout, root, out, *extra, num_shards=NUM_SHARDS):
    source, args = LAYOUTS[layout]
    argv = ["write", "--source", source, "--root", str(root), "--out", str(out)]
    argv += ["--num-shards", str(num_shards), *args]
    return argv + [a for s in RECORD_SETS for a in ("--set", s)] + list(extra)


def _output(out):
    """{file name: bytes} of the shards and the manifest (what training reads)."""
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """{layout: (dataset folder, one uninterrupted process's output)}."""
    base = tmp_path_factory.mktemp("released")
    roots = {
        "oo3d": _write_oo3d(base / "ov9d"),
        "foundationpose": _write_foundationpose(base / "fp"),
    }
    out = {}
    for layout, root in roots.items():
        assert shards_cli.main(_argv(layout, root, base / f"out_{layout}")) == 0
        out[layout] = (root, _output(base / f"out_{layout}"))
    return out


def _manifest(output):
    return json.loads(next(v for k, v in output.items() if k.endswith(".manifest.json")))


def test_the_one_process_outputs_hold_the_filtered_pairs(folders, tmp_path):
    oo3d, fp = _manifest(folders["oo3d"][1]), _manifest(folders["foundationpose"][1])
    # OO3D: 11 instances, less the frame with two objects (2) and the 7 px box (1)
    assert oo3d["pairs_requested"] == 8 and oo3d["records"] == 8 and oo3d["skips"] == {}
    assert fp["pairs_requested"] == 16 and fp["records"] == 8 and fp["skips"] == {OCCLUDED: 8}
    for layout, (_, output) in folders.items():
        names = [shard_name(s, NUM_SHARDS, _manifest(output)["prefix"]) for s in range(4)]
        assert sorted(output) == sorted([*names, f"{_manifest(output)['prefix']}.manifest.json"])
        for name, data in output.items():
            (tmp_path / layout).mkdir(exist_ok=True)
            (tmp_path / layout / name).write_bytes(data)
        assert len(ShardedPairSource(tmp_path / layout)) == _manifest(output)["records"]


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_two_ranges_side_by_side_equal_one_process_bitwise(folders, tmp_path, layout):
    root, reference = folders[layout]
    argvs = [_argv(layout, root, tmp_path, "--shards", r) for r in ("0:2", "2:4")]
    with ThreadPoolExecutor(2) as pool:
        assert list(pool.map(shards_cli.main, argvs)) == [0, 0]
    assert _output(tmp_path) == reference


def _fail(i):
    raise RuntimeError(f"injected failure at pair {i}")


_KILL_SCRIPT = """
import sys
from o2a_jax.cli import shards as shards_cli
from helpers.sources import BreaksAt, sigkill

open_source = shards_cli.open_source
shards_cli.open_source = lambda cfg: BreaksAt(open_source(cfg), int(sys.argv[1]), sigkill)
sys.exit(shards_cli.main(sys.argv[2:]))
"""


def test_a_conversion_killed_mid_shard_resumes_to_the_uninterrupted_result(folders, tmp_path):
    root, reference = folders["oo3d"]
    prefix = _manifest(reference)["prefix"]
    out = tmp_path / "out"
    kill_at = 8 * 2 // NUM_SHARDS + 1  # the second pair of shard 2 (of 8 pairs)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    killed = subprocess.run(
        [sys.executable, "-c", _KILL_SCRIPT, str(kill_at), *_argv("oo3d", root, out)],
        env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    kept = [out / shard_name(s, NUM_SHARDS, prefix) for s in (0, 1)]
    assert sorted(_output(out)) == sorted(p.name for p in kept)  # no shard 2, no manifest
    assert (out / f"{prefix}.parts" / f"{shard_name(2, NUM_SHARDS, prefix)}.partial").stat().st_size
    stats = [(p.stat().st_ino, p.stat().st_mtime_ns) for p in kept]
    assert shards_cli.main(_argv("oo3d", root, out)) == 0
    assert _output(out) == reference
    assert [(p.stat().st_ino, p.stat().st_mtime_ns) for p in kept] == stats  # never rewritten
    assert not list((out / f"{prefix}.parts").glob("*.partial"))


def test_a_failure_in_one_range_resumes_with_the_other_range_untouched(
    folders, tmp_path, monkeypatch
):
    root, reference = folders["foundationpose"]
    real = shards_cli.open_source
    monkeypatch.setattr(shards_cli, "open_source", lambda cfg: BreaksAt(real(cfg), 13, _fail))
    with pytest.raises(RuntimeError, match="injected failure at pair 13"):
        shards_cli.main(_argv("foundationpose", root, tmp_path, "--shards", "2:4"))
    monkeypatch.undo()
    assert len(_output(tmp_path)) == 1  # shard 2 (pairs 8-11); shard 3 failed at its second
    assert shards_cli.main(_argv("foundationpose", root, tmp_path, "--shards", "0:2")) == 0
    assert not any(name.endswith(".manifest.json") for name in _output(tmp_path))
    assert shards_cli.main(_argv("foundationpose", root, tmp_path, "--shards", "2:4")) == 0
    assert _output(tmp_path) == reference


_PROGRESS = r"shards 0:4 of 4: (\d+)/(\d+) pairs \((\d+)%\), [\d.]+ pairs/s, ETA \S+"


def test_progress_lines_count_the_pairs_on_stderr(folders, tmp_path, capsys):
    root, _ = folders["foundationpose"]
    assert shards_cli.main(_argv("foundationpose", root, tmp_path, "--progress-seconds", "0")) == 0
    lines = re.findall(_PROGRESS, capsys.readouterr().err)
    assert [(int(d), int(t)) for d, t, _ in lines] == [(d, 16) for d in [*range(1, 17), 16]]
    assert lines[7][2] == "50"


class _ClockSource:
    """`count` pairs, each skipped, each taking one second of the fake clock `now`."""

    def __init__(self, count, now):
        self.count, self.now = count, now

    def __len__(self):
        return self.count

    def __getitem__(self, i):
        self.now[0] += 1.0
        raise SampleSkipped(OCCLUDED, f"pair {i}")


def test_progress_is_logged_at_most_every_interval_with_rate_and_eta(tmp_path, monkeypatch, caplog):
    now = [0.0]
    clock = types.SimpleNamespace(monotonic=lambda: now[0], perf_counter=lambda: now[0])
    monkeypatch.setattr(shard_writer, "time", clock)
    caplog.set_level(logging.INFO, logger=shard_writer.__name__)
    write_shards(
        _ClockSource(10, now), tmp_path, 2, crop_size=16, max_symmetries=4, progress_every_s=3.0
    )
    lines = [r.getMessage() for r in caplog.records if "pairs/s" in r.getMessage()]
    assert lines == [
        f"pairs shards 0:2 of 2: {d}/10 pairs ({10 * d}%), 1.0 pairs/s, ETA {eta}"
        for d, eta in ((3, "0:00:07"), (6, "0:00:04"), (9, "0:00:01"), (10, "0:00:00"))
    ]


@pytest.mark.parametrize("shards", ["3:5", "2:2", "4:5"])
def test_a_range_outside_num_shards_is_refused_before_anything_is_written(
    folders, tmp_path, capsys, shards
):
    root, _ = folders["foundationpose"]
    assert shards_cli.main(_argv("foundationpose", root, tmp_path / "out", "--shards", shards)) == 2
    err = capsys.readouterr().err
    assert (
        f"shard range {shards}: expected START:STOP with 0 <= START < STOP <= num_shards (4)" in err
    )
    assert not (tmp_path / "out").exists()


def test_a_malformed_range_is_a_usage_error(folders, tmp_path, capsys):
    root, _ = folders["foundationpose"]
    with pytest.raises(SystemExit) as exit_:
        shards_cli.main(_argv("foundationpose", root, tmp_path, "--shards", "0-4"))
    assert exit_.value.code == 2
    assert "expected START:STOP (two integers), got '0-4'" in capsys.readouterr().err


def test_arguments_that_differ_from_the_partial_run_are_refused(folders, tmp_path, capsys):
    root, reference = folders["foundationpose"]
    other_root, _ = folders["oo3d"]
    assert shards_cli.main(_argv("foundationpose", root, tmp_path, "--shards", "0:1")) == 0
    first = _output(tmp_path)
    prefix = ["--prefix", _manifest(reference)["prefix"]]
    refused = {
        "num_shards: 4 (partial run) vs 3 (this call)": (
            _argv("foundationpose", root, tmp_path, "--shards", "1:2", num_shards=3)
        ),
        "metadata.data_config.source: 'foundationpose' (partial run) vs 'bop' (this call)": (
            _argv("oo3d", other_root, tmp_path, "--shards", "1:2", *prefix)
        ),
        "metadata.data_config.min_query_pixels: 10 (partial run) vs 20 (this call)": (
            _argv(
                "foundationpose", root, tmp_path, "--shards", "1:2", "--set", "min_query_pixels=20"
            )
        ),
    }
    capsys.readouterr()
    for why, argv in refused.items():
        assert shards_cli.main(argv) == 2, why
        err = capsys.readouterr().err
        assert "a partial conversion with prefix 'foundationpose-fp' was started with other" in err
        assert why in err
        assert _output(tmp_path) == first  # nothing written, the finished shard untouched
    assert shards_cli.main(_argv("foundationpose", root, tmp_path, "--shards", "1:4")) == 0
    assert _output(tmp_path) == reference


def test_a_complete_output_is_never_overwritten_and_a_lost_manifest_is_rewritten(
    folders, tmp_path, capsys
):
    root, reference = folders["foundationpose"]
    prefix = _manifest(reference)["prefix"]
    argv = _argv("foundationpose", root, tmp_path)
    assert shards_cli.main(argv) == 0
    capsys.readouterr()
    assert shards_cli.main(argv) == 2
    assert f"shards with prefix '{prefix}' exist already" in capsys.readouterr().err
    assert _output(tmp_path) == reference
    (tmp_path / f"{prefix}.manifest.json").unlink()  # a crash after the last shard's rename
    assert shards_cli.main(_argv("foundationpose", root, tmp_path, "--shards", "3:4")) == 0
    assert _output(tmp_path) == reference
    (tmp_path / f"{prefix}.manifest.json").unlink()
    shutil.rmtree(tmp_path / f"{prefix}.parts")  # shards with no run to resume
    assert shards_cli.main(argv) == 2
    err = capsys.readouterr().err
    assert f"exist already (['{shard_name(0, NUM_SHARDS, prefix)}'" in err
    assert f"no {prefix}.parts/run.json to resume" in err
