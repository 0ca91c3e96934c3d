"""Train-step parity with the official step (o2a_jax.parity, `compare --train-step`).

Protects: on `parity_tiny_a`'s official weights and a batch of 2 pairs in the official loader's
layout (a discrete and a continuous symmetry, each pair's loss choosing a symmetric candidate,
not the stored map; `roi_pcl` channels last as the official loader writes it), this project's
step and the official step on the eager-torch port agree for 3 AdamW steps within the issue's
bounds: losses within 2e-6 relative (the port's float32 noise matches ours, so the tool's
looser bound after step 1, for the official code, is not needed here), the same chosen
candidates, gradients within 1e-3 of each leaf's max |g| (leaves whose true gradient is zero:
float32 noise, absolutely), BatchNorm running statistics within 1e-6, parameters within 0.1 x
the group's lr for 99.9 % of the values and 2 x for all. The reference-folder mode reads the
official code's file layout and exits 2 on a parameter moved by 5 x lr. The symmetry expansion
of the torch side equals `geometry.symmetry_transforms` (two independent codes) and its lr is
the hand-computed official poly value.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers.reference_paths import FIXTURE_DIR

from o2a_jax import compare
from o2a_jax.geometry.symmetry import symmetry_transforms
from o2a_jax.models.config import load_model_config
from o2a_jax.parity import train_step as ts
from o2a_jax.parity.batch_file import example_batch, load_batch, to_pair_batch
from o2a_jax.parity.torch_model import UNET
from o2a_jax.parity.torch_train import official_lr, symmetry_set

STEPS, DECAY = 3, 10
CONFIG = str(FIXTURE_DIR / "config.json")
WEIGHTS = str(FIXTURE_DIR / "state_dict.npz")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("parity")
    batch_path = folder / "batch.npz"
    np.savez(batch_path, **example_batch(64, seed=0))
    official = load_batch(batch_path)
    config = load_model_config(CONFIG)
    with np.load(WEIGHTS) as f:
        state_dict = {k: f[k] for k in f.files}
    train_cfg = ts.official_train_config(2, DECAY, STEPS)
    ours = ts.run_jax_steps(config, state_dict, to_pair_batch(official), train_cfg, STEPS)
    ref = ts.run_torch_steps(config, state_dict, official, train_cfg, STEPS)
    return {"ours": ours, "ref": ref, "cfg": train_cfg, "folder": folder, "batch": batch_path}


@pytest.mark.slow
def test_three_steps_agree_with_the_official_step_within_the_bounds(runs):
    rows = ts.compare_records(runs["ours"], runs["ref"], runs["cfg"])
    assert len(rows) == STEPS
    for row in rows:
        assert row["loss_rel"] <= 2e-6, row
        assert row["choices"] == row["choices_ref"], row
        assert row["param_lr_q999"] <= 0.1 and row["param_lr_max"] <= 2.0, row
        assert row["ok"], row
    first = rows[0]
    # pair 0: its 180-degree flip (candidate 2); pair 1: a rotation about the axis (> 1)
    assert first["choices"][0] == 2 and first["choices"][1] > 1, first["choices"]
    assert first["grad_worst_rel"] <= 1e-3 and first["grad_zero_leaves_err"] <= 1e-6
    assert first["grad_leaves"] > 500 and 0 < first["grad_zero_leaves"] < 50
    assert first["bn_max_abs"] <= 1e-6
    # the step really moved the weights: by about lr per value, far more than the bounds
    ref_state, ours_state = runs["ref"][0]["state"], runs["ours"][0]["state"]
    key = UNET + "input_blocks.1.0.in_layers.2.weight"
    with np.load(WEIGHTS) as f:
        moved = np.abs(ref_state[key] - f[key]).max()
    assert moved > 0.5 * runs["cfg"].max_lr * runs["cfg"].unet_lr_scale
    assert np.abs(ours_state[key] - ref_state[key]).max() < 0.1 * moved


def test_the_jax_step_and_the_choice_compile_once_for_all_steps(runs):
    """The initial state is placed as the step returns it, so steps 2 and 3 reuse step 1's
    program (a new input placement would compile the whole train step again)."""
    config = load_model_config(CONFIG)
    _, _, step, choices = ts.jax_step_fns(config, runs["cfg"])
    assert step._cache_size() == 1 and choices._cache_size() == 1


def test_losses_and_lrs_are_the_official_values(runs):
    for i, (a, b) in enumerate(zip(runs["ours"], runs["ref"], strict=True)):
        want = 1e-4 - (1e-4 - 1e-6) * ((i + 1) / DECAY) ** 0.9  # the counter starts at 1
        assert b["lr"] == pytest.approx(want, rel=1e-12)
        assert a["lr"] == pytest.approx(want, rel=1e-6)
    assert runs["ref"][0]["loss"] > runs["ref"][2]["loss"] > 0  # three descending steps
    assert official_lr(DECAY, max_lr=1e-4, min_lr=1e-6, horizon=DECAY, power=0.9) == 1e-6


def test_reference_folder_mode_passes_on_saved_figures_and_fails_on_a_moved_parameter(runs, capsys):
    folder = runs["folder"] / "reference"
    ts.write_reference(runs["ref"], folder)
    assert sorted(p.name for p in folder.iterdir()) == [
        "bn_after_step1.npz",
        "grads_step1.npz",
        "params_after_step1.npz",
        "params_after_step3.npz",
        "train_step.json",
    ]
    argv = ["--train-step", "--config", CONFIG, "--weights", WEIGHTS,
            "--batch", str(runs["batch"]), "--steps", str(STEPS),
            "--decay-steps", str(DECAY), "--reference", str(folder)]  # fmt: skip
    assert compare.main(argv) == 0
    assert "PASS" in capsys.readouterr().out
    with np.load(folder / "params_after_step1.npz") as f:
        params = {k: f[k] for k in f.files}
    key = UNET + "input_blocks.1.0.in_layers.2.weight"
    params[key] = params[key].copy()
    params[key].flat[7] += 5 * runs["cfg"].max_lr * runs["cfg"].unet_lr_scale
    np.savez(folder / "params_after_step1.npz", **params)
    assert compare.main(argv) == ts.EXIT_FAIL
    out = capsys.readouterr().out
    assert "FAIL" in out and '"param_ok": false' in out


def test_torch_symmetry_expansion_equals_the_bop_discretisation():
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    dis = np.zeros((3, 4, 4))
    dis[1] = flip
    con = np.zeros((3, 6))
    con[2] = [0.0, 1.0, 1.0, 0.01, -0.02, 0.0]
    got = symmetry_set(dis, con)
    info = {
        "symmetries_discrete": [flip.reshape(-1).tolist()],
        "symmetries_continuous": [{"axis": [0.0, 1.0, 1.0], "offset": [0.01, -0.02, 0.0]}],
    }
    want, count = symmetry_transforms(info, max_sym_disc_step=0.05, unit_scale=1.0)
    assert count == got.shape[0] == 2 * math.ceil(math.pi / 0.05) == 126
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert symmetry_set(np.zeros((3, 4, 4)), np.zeros((3, 6))).shape == (1, 4, 4)


def test_batch_file_errors_name_the_file_and_the_key(tmp_path):
    batch = example_batch(16, seed=1)
    missing = {k: v for k, v in batch.items() if k != "ref_data/ref_pose"}
    np.savez(tmp_path / "a.npz", **missing)
    with pytest.raises(ValueError, match=r"a\.npz: missing batch keys \['ref_data/ref_pose'\]"):
        load_batch(tmp_path / "a.npz")
    np.savez(tmp_path / "b.npz", **{**batch, "roi_pcl": batch["roi_pcl"][..., :2]})
    with pytest.raises(ValueError, match=r"b\.npz: roi_pcl: expected shape \(2, 16, 16, 3\)"):
        load_batch(tmp_path / "b.npz")
    np.savez(tmp_path / "c.npz", **{**batch, "mask": batch["mask"][:, None]})
    assert load_batch(tmp_path / "c.npz")["mask"].shape == (2, 16, 16)
