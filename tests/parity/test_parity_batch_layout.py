"""The official loaders' batch layout in the comparison tools (o2a_jax.parity.batch_file).

Protects: a batch laid out exactly as the official loaders give it (`roi_pcl` channels last,
(B, H, W, 3); `dis_sym` padded to 3 or to 8 slots, all-zero slots empty; CHW images) is read by
`load_batch` after an .npz round trip, and its values reach this project's pair record unchanged
(every pixel's point, colour and ROC at the same (b, y, x); the non-zero discrete symmetries
and only those in the symmetry set). The earlier channels-first point map is refused with an
error naming the field, the shapes and the fix, also where H = W = 3 would make a guess
ambiguous. The torch port's official loss, which gathers `roi_pcl[b, mask]` as the official
step does, equals a float64 numpy restatement of the loss on such a batch. The loss bound of
the train-step tool: 2e-6 at step 1, 3 x the float32 noise after it (hand values).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from o2a_jax.geometry.symmetry import symmetry_transforms
from o2a_jax.parity import train_step as ts
from o2a_jax.parity.batch_file import load_batch, to_pair_batch
from o2a_jax.parity.torch_train import official_loss

B, H, W = 2, 5, 4  # H != W: a swapped axis cannot pass


def _rigid(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pose = np.eye(4)
    pose[:3, :3] = q * np.sign(np.linalg.det(q))
    pose[:3, 3] = rng.uniform(-0.1, 0.1, 3) + [0.0, 0.0, 0.7]
    return pose


def official_layout_batch(slots: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A batch as the official loader lays it out: roi_pcl (B, H, W, 3) in the query camera, 0
    off the mask; images (B, 3, H, W); masks (B, H, W); dis_sym (B, slots, 4, 4)."""
    rng = np.random.default_rng(seed)
    mask = (rng.uniform(size=(B, H, W)) < 0.7).astype(np.float32)
    mask[:, 0, 0] = 1.0
    points = rng.uniform(-0.05, 0.05, (B, H, W, 3)) + [0.0, 0.0, 0.7]
    dis_sym = np.zeros((B, slots, 4, 4))
    dis_sym[0, 0] = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 deg about z
    dis_sym[0, slots - 1] = np.diag([1.0, -1.0, -1.0, 1.0])  # 180 deg about x, the last slot
    con_sym = np.zeros((B, 3, 6))
    con_sym[1, 1] = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    scale = np.tile(np.eye(4), (B, 1, 1))
    scale[:, :3, :3] *= 5.0
    batch = {
        "image": rng.uniform(size=(B, 3, H, W)),
        "mask": mask,
        "roi_pcl": points * mask[..., None],
        "nocs": rng.uniform(size=(B, 3, H, W)) * mask[:, None],
        "nocs_pose": np.stack([_rigid(rng) for _ in range(B)]),
        "ref_data/ref_rgb": rng.uniform(size=(B, 3, H, W)),
        "ref_data/ref_mask": (rng.uniform(size=(B, H, W)) < 0.7).astype(np.float32),
        "ref_data/ref_nocs": rng.uniform(size=(B, 3, H, W)),
        "ref_data/ref_pose": np.stack([_rigid(rng) for _ in range(B)]),
        "ref_data/ref_scale_matrix": scale,
        "dis_sym": dis_sym,
        "con_sym": con_sym,
    }
    return {k: v.astype(np.float32) for k, v in batch.items()}


@pytest.mark.parametrize("slots", [3, 8])
def test_an_official_layout_batch_reaches_the_pair_record_unchanged(tmp_path, slots):
    written = official_layout_batch(slots)
    np.savez(tmp_path / "batch.npz", **written)
    batch = load_batch(tmp_path / "batch.npz")
    assert batch["roi_pcl"].shape == (B, H, W, 3) and batch["dis_sym"].shape == (B, slots, 4, 4)
    for key, value in written.items():
        np.testing.assert_array_equal(batch[key], value, err_msg=key)
    pair = to_pair_batch(batch)
    np.testing.assert_array_equal(pair["query_points"], written["roi_pcl"])
    for b, y, x in [(0, 0, 0), (1, 4, 3), (0, 3, 1)]:
        np.testing.assert_array_equal(pair["query_rgb"][b, y, x], written["image"][b, :, y, x])
        np.testing.assert_array_equal(pair["query_roc"][b, y, x], written["nocs"][b, :, y, x])
        assert pair["query_mask"][b, y, x] == (written["mask"][b, y, x] > 0.5)
    # pair 0: identity + the two non-zero slots (first and last), the zero slots left out
    assert pair["sym_count"][0] == 3
    np.testing.assert_allclose(pair["sym_transforms"][0, 1], written["dis_sym"][0, 0])
    np.testing.assert_allclose(pair["sym_transforms"][0, 2], written["dis_sym"][0, slots - 1])
    assert pair["sym_count"][1] == 63  # one continuous axis at step 0.05: ceil(pi / 0.05)


def test_the_earlier_channels_first_point_map_is_refused_with_the_fix(tmp_path):
    batch = official_layout_batch(3)
    chw = np.moveaxis(batch["roi_pcl"], -1, 1)
    np.savez(tmp_path / "old.npz", **{**batch, "roi_pcl": chw})
    with pytest.raises(ValueError, match=r"old\.npz: roi_pcl: expected shape \(2, 5, 4, 3\) "
                       r"\(B, H, W, 3\), got \(2, 3, 5, 4\); this is the earlier o2a "
                       r"channels-first layout.*np\.moveaxis"):  # fmt: skip
        load_batch(tmp_path / "old.npz")
    np.savez(tmp_path / "seven.npz", **{**batch, "dis_sym": np.zeros((B, 7, 4, 4))})
    with pytest.raises(ValueError, match=r"seven\.npz: dis_sym: expected shape \(2, 3, 4, 4\) "
                       r"\(S = 3 or 8\), got \(2, 7, 4, 4\)"):  # fmt: skip
        load_batch(tmp_path / "seven.npz")


def test_a_three_by_three_image_is_read_as_the_official_layout(tmp_path):
    """H = W = 3: (B, 3, 3, 3) fits both layouts; the file is read as channels last."""
    rng = np.random.default_rng(3)
    batch = official_layout_batch(3)
    small = {k: v[..., :3, :3] if v.shape[-2:] == (H, W) else v for k, v in batch.items()}
    small["roi_pcl"] = rng.uniform(size=(B, 3, 3, 3)).astype(np.float32)
    np.savez(tmp_path / "small.npz", **small)
    pair = to_pair_batch(load_batch(tmp_path / "small.npz"))
    np.testing.assert_array_equal(pair["query_points"][1, 2, 0], small["roi_pcl"][1, 2, 0])


def _numpy_official_loss(pred: np.ndarray, batch: dict, beta: float) -> tuple[float, list[int]]:
    """float64: per sample the candidate (stored map, then one per symmetry) of least summed
    smooth-L1 over the masked pixels; the total over 3 x the batch's masked pixels."""

    def smooth_l1(x):
        x = np.abs(x)
        return np.where(x < beta, 0.5 * x**2 / beta, x - 0.5 * beta)

    total, count, choices = 0.0, 0, []
    for b in range(pred.shape[0]):
        m = batch["mask"][b] > 0.5
        points = batch["roi_pcl"][b][m].astype(np.float64)
        info = {
            "symmetries_discrete": [d.reshape(-1).tolist() for d in batch["dis_sym"][b] if d.any()],
            "symmetries_continuous": [
                {"axis": r[:3].tolist(), "offset": r[3:].tolist()}
                for r in batch["con_sym"][b]
                if r.any()
            ],
        }
        syms, n = symmetry_transforms(info, max_sym_disc_step=0.05, unit_scale=1.0)
        ref, rel = batch["ref_data/ref_pose"][b], batch["nocs_pose"][b]
        cands = [np.transpose(batch["nocs"][b], (1, 2, 0))[m]]
        for sym in np.asarray(syms[:n], np.float64):
            to_roc = batch["ref_data/ref_scale_matrix"][b] @ np.linalg.inv(
                rel @ ref @ sym @ np.linalg.inv(ref)
            )
            cands.append(points @ to_roc[:3, :3].T + to_roc[:3, 3] + 0.5)
        p = np.transpose(pred[b], (1, 2, 0))[m].astype(np.float64)
        per = [smooth_l1(p - c).sum() for c in cands]
        k = int(np.argmin(per))
        choices.append(k)
        total += per[k]
        count += 3 * int(m.sum())
    return total / count, choices


def test_the_torch_official_loss_gathers_the_channels_last_points_as_the_official_step():
    batch = official_layout_batch(8, seed=5)
    rng = np.random.default_rng(6)
    # near candidate 2 of pair 0 (its first discrete symmetry), so the choice is not the stored map
    pair = to_pair_batch(batch)
    s = pair["roc_scale"][0] @ np.linalg.inv(
        pair["rel_pose"][0] @ pair["ref_pose"][0] @ pair["sym_transforms"][0, 1]
        @ np.linalg.inv(pair["ref_pose"][0])
    )  # fmt: skip
    pred = rng.uniform(size=(B, 3, H, W))
    pred[0] = np.moveaxis(batch["roi_pcl"][0] @ s[:3, :3].T + s[:3, 3] + 0.5, -1, 0)
    pred = (pred + rng.normal(scale=0.01, size=pred.shape)).astype(np.float32)
    tensors = {k: torch.from_numpy(v) for k, v in batch.items()}
    loss, choices = official_loss(torch.from_numpy(pred), tensors, beta=0.1)
    want, want_choices = _numpy_official_loss(pred, batch, beta=0.1)
    assert choices == want_choices and choices[0] == 2
    assert float(loss) == pytest.approx(want, rel=1e-5)


def test_loss_bound_is_strict_at_step_one_and_float32_noise_after():
    assert ts.loss_bound(1) == 2e-6
    assert ts.loss_bound(1, noise_rel=1e-3) == 2e-6  # step 1: both sides share the weights
    assert ts.loss_bound(2) == pytest.approx(3 * 1.75e-5)  # the stated official noise
    assert ts.loss_bound(3, noise_rel=1e-5) == pytest.approx(3e-5)  # measured noise
    assert ts.loss_bound(2, noise_rel=1e-9) == 2e-6  # never below the step-1 bound
    # the measured official-vs-this differences at steps 2 and 3 fall inside
    assert 1.8e-5 <= ts.loss_bound(2) and 1.3e-5 <= ts.loss_bound(3)
    with pytest.raises(ValueError, match="step: expected >= 1"):
        ts.loss_bound(0)
    row = ts.compare_records(
        [{"loss": 1.0 + 4e-5, "lr": 1e-4}, {"loss": 1.0 + 2.5e-5, "lr": 1e-4}],
        [{"loss": 1.0, "lr": 1e-4}, {"loss": 1.0, "lr": 1e-4, "loss_float64": 1.0 + 1e-5}],
        ts.official_train_config(2, 10, 2),
    )
    assert [r["ok"] for r in row] == [False, True]
    assert row[1]["loss_bound"] == pytest.approx(3 * 1e-5 / (1 + 1e-5))  # 3 x |f32 - f64| / f64
