"""PLY export of predicted ROC maps (o2a_jax.inference.point_cloud_export, predict --export-ply).

Protects: the clouds read back by an independent parser (numpy, below) hold exactly the object
pixels' predicted ROC values (`pred_roc.ply`) or S^-1 (ROC - 0.5) in metres
(`pred_points_ref_camera.ply`, checked against a float64 hand inversion of
S = [[s I, -s c], [0, 1]]), coloured by the query RGB, with the header's vertex count, in binary
little-endian and in ASCII; an empty mask writes valid empty clouds; non-finite predictions, a
missing S, non-uint8 colours and mismatched shapes are refused with the field named.
`predict --export-ply DIR` writes both clouds with one vertex per object pixel of the crop the
model saw, coloured by that crop, the metric cloud S^-1 of the ROC cloud under the
reference's S, and lists them in pose.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers.predict_inputs import DEPTH_SCALE, predict_argv, write_files

from o2a_jax.data.readers.ply import write_ply
from o2a_jax.inference import predict
from o2a_jax.inference.estimator import Frame, PoseEstimator
from o2a_jax.inference.point_cloud_export import export_roc_clouds, roc_point_cloud

NAMES = ("x", "y", "z", "red", "green", "blue")


def read_ply(path) -> tuple[dict, np.ndarray, np.ndarray]:
    """(header facts, points (N, 3) float32, colours (N, 3) uint8) of an x y z red green blue
    vertex PLY, binary little-endian or ASCII."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode("ascii").splitlines()
    assert lines[0] == "ply"
    fmt = lines[1].split()[1]
    count = int(next(line for line in lines if line.startswith("element vertex")).split()[2])
    props = [line.split()[1:] for line in lines if line.startswith("property")]
    assert [p[1] for p in props] == list(NAMES) and [p[0] for p in props] == ["float"] * 3 + [
        "uchar"
    ] * 3
    body = data[end:]
    if fmt == "binary_little_endian":
        rows = np.frombuffer(body, np.dtype([(n, "<f4") for n in NAMES[:3]] +
                                            [(n, "u1") for n in NAMES[3:]]))  # fmt: skip
        assert len(body) == count * 15
        points = np.stack([rows[n] for n in NAMES[:3]], axis=1)
        colours = np.stack([rows[n] for n in NAMES[3:]], axis=1)
    else:
        assert fmt == "ascii"
        table = [line.split() for line in body.decode("ascii").splitlines()]
        assert len(table) == count
        points = np.array([[np.float32(v) for v in r[:3]] for r in table], np.float32)
        colours = np.array([[int(v) for v in r[3:]] for r in table], np.uint8)
    return {"format": fmt, "count": count}, points.reshape(-1, 3), colours.reshape(-1, 3)


def _prediction(seed: int = 0):
    rng = np.random.default_rng(seed)
    roc = rng.uniform(size=(6, 5, 3)).astype(np.float32)
    mask = rng.uniform(size=(6, 5)) < 0.5
    rgb = rng.integers(0, 256, (6, 5, 3), dtype=np.uint8)
    s, centre = 4.0, np.array([0.01, -0.02, 0.6])
    scale = np.eye(4)
    scale[:3, :3] *= s
    scale[:3, 3] = -s * centre
    return roc, mask, rgb, scale, s, centre


@pytest.mark.parametrize("binary", [True, False])
def test_clouds_read_back_equal_the_masked_prediction_and_colours(tmp_path, binary):
    roc, mask, rgb, scale, s, centre = _prediction()
    counts = export_roc_clouds(tmp_path, roc, mask, rgb, scale, binary=binary)
    n = int(mask.sum())
    assert counts == {"pred_roc.ply": n, "pred_points_ref_camera.ply": n} and n > 5
    header, points, colours = read_ply(tmp_path / "pred_roc.ply")
    assert header == {"format": "binary_little_endian" if binary else "ascii", "count": n}
    np.testing.assert_array_equal(points, roc[mask])
    np.testing.assert_array_equal(colours, rgb[mask])
    _, metres, colours = read_ply(tmp_path / "pred_points_ref_camera.ply")
    want = (roc[mask].astype(np.float64) - 0.5) / s + centre  # S^-1 by hand
    np.testing.assert_allclose(metres, want, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(colours, rgb[mask])


def test_float_rgb_is_scaled_to_bytes_and_an_empty_mask_is_an_empty_cloud(tmp_path):
    roc, mask, _, scale, _, _ = _prediction(1)
    rgb = np.zeros(roc.shape, np.float32)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 1.0, 0.5, 1.2  # 1.2: clipped to 255
    _, colours = roc_point_cloud(roc, mask, rgb)
    assert colours.dtype == np.uint8 and (colours == [255, 128, 255]).all()
    counts = export_roc_clouds(tmp_path, roc, np.zeros_like(mask), rgb, scale)
    assert counts == {"pred_roc.ply": 0, "pred_points_ref_camera.ply": 0}
    for name in counts:
        header, read_points, _ = read_ply(tmp_path / name)
        assert header["count"] == 0 and read_points.shape == (0, 3)


def test_bad_predictions_and_shapes_are_refused_with_the_field_named(tmp_path):
    roc, mask, rgb, _, _, _ = _prediction(2)
    bad = roc.copy()
    bad[mask] = np.nan
    with pytest.raises(ValueError, match=r"roc: \d+ of \d+ object pixels are not finite"):
        roc_point_cloud(bad, mask, rgb)
    with pytest.raises(ValueError, match=r"mask \(5, 6\) and rgb"):
        roc_point_cloud(roc, mask.T, rgb)
    with pytest.raises(ValueError, match=r"S: expected shape \(\.\.\., 4, 4\)"):
        export_roc_clouds(tmp_path / "no_S", roc, mask, rgb, None)
    assert not (tmp_path / "no_S").exists()  # nothing written before the refusal
    with pytest.raises(ValueError, match=r"colors: expected \(N, 3\) uint8"):
        write_ply(tmp_path / "c.ply", roc[mask], colors=rgb[mask].astype(np.float32))


def test_predict_export_ply_writes_the_reported_prediction(tmp_path, views, checkpoint):
    _, ref, query, _ = views
    files = write_files(tmp_path, ref, query)
    argv = predict_argv(files, tmp_path / "out", checkpoint) + [
        "--export-ply",
        str(tmp_path / "ply"),
    ]
    doc = predict.run(argv)
    saved = json.loads((tmp_path / "out" / "pose.json").read_text())
    assert saved["point_clouds"] == doc["point_clouds"]
    # the crop the model saw, from the same files (host preprocessing only, no model run)
    frames = [
        Frame(
            predict.read_rgb(str(files[f"{who}_rgb"]), who),
            predict.read_depth(str(files[f"{who}_depth"]), who, DEPTH_SCALE),
            predict.read_mask(str(files[f"{who}_mask"]), who),
            np.asarray(ref.K),
        )
        for who in ("ref", "query")
    ]
    estimator = PoseEstimator.from_checkpoint(checkpoint, crop_size=64)
    [record], _ = estimator.prepare(
        frames[0], [frames[1]], np.asarray(ref.pose), [np.asarray(query.pose)]
    )
    mask = record["query_mask"]
    counts = {Path(name).name: n for name, n in doc["point_clouds"].items()}
    assert counts == {
        "pred_roc.ply": int(mask.sum()),
        "pred_points_ref_camera.ply": int(mask.sum()),
    }
    header, points, colours = read_ply(tmp_path / "ply" / "pred_roc.ply")
    assert header["count"] == mask.sum() > 0 and np.isfinite(points).all()
    want_colours = np.round(np.clip(record["query_rgb"][mask].astype(np.float64), 0, 1) * 255)
    np.testing.assert_array_equal(colours, want_colours.astype(np.uint8))
    _, metres, _ = read_ply(tmp_path / "ply" / "pred_points_ref_camera.ply")
    S = record["roc_scale"].astype(np.float64)
    s, centre = S[0, 0], -S[:3, 3] / S[0, 0]  # S = [[s I, -s c], [0, 1]]
    np.testing.assert_allclose(metres, (points - 0.5) / s + centre, rtol=1e-6, atol=1e-7)
