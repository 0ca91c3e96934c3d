"""Symmetry-aware masked smooth-L1 ROC loss (evaluation.md §8.5) against float64 numpy by hand."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.fake_model import random_batch

from o2a_jax.train.losses import roc_loss, roc_loss_terms, smooth_l1, symmetric_roc_transforms


def _np_smooth_l1(x, beta=0.1):
    x = np.asarray(x, np.float64)
    return np.where(np.abs(x) < beta, 0.5 * x**2 / beta, np.abs(x) - 0.5 * beta)


def _np_candidate_roc(b, k):
    """float64 ROC of symmetry k for sample b, written from the definition in evaluation.md §8.5."""
    f = {n: np.asarray(v, np.float64) for n, v in b.items()}
    out = []
    for i in range(f["query_points"].shape[0]):
        T_k = f["rel_pose"][i] @ f["ref_pose"][i] @ f["sym_transforms"][i, k]
        T_k = T_k @ np.linalg.inv(f["ref_pose"][i])
        M = f["roc_scale"][i] @ np.linalg.inv(T_k)
        out.append(f["query_points"][i] @ M[:3, :3].T + M[:3, 3] + 0.5)
    return np.stack(out)


def test_smooth_l1_matches_hand_formula_on_both_branches():
    x = np.array([-0.5, -0.1, -0.05, 0.0, 0.02, 0.0999, 0.1, 0.3], np.float32)
    want = np.array(
        [
            0.45,
            0.05,
            0.5 * 0.05**2 / 0.1,
            0.0,
            0.5 * 0.02**2 / 0.1,
            0.5 * 0.0999**2 / 0.1,
            0.05,
            0.25,
        ]
    )
    np.testing.assert_allclose(np.asarray(smooth_l1(jnp.asarray(x))), want, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(smooth_l1(jnp.asarray(x))), _np_smooth_l1(x), rtol=1e-5)


def test_loss_value_is_masked_sum_over_pixels_and_channels_divided_by_count():
    b = random_batch(0, batch=3, size=8, max_symmetries=1)  # identity only: target = stored
    pred = np.random.default_rng(1).uniform(size=b["query_roc"].shape).astype(np.float32)
    m = b["query_mask"][..., None].astype(np.float64)
    want = np.sum(m * _np_smooth_l1(pred - b["query_roc"])) / (3 * m.sum())
    got = roc_loss(jnp.asarray(pred), {k: jnp.asarray(v) for k, v in b.items()})
    np.testing.assert_allclose(float(got), want, rtol=1e-5)
    # masked pixels only: changing predictions off the mask changes nothing
    pred2 = np.where(b["query_mask"][..., None], pred, 123.0).astype(np.float32)
    got2 = roc_loss(jnp.asarray(pred2), {k: jnp.asarray(v) for k, v in b.items()})
    assert float(got2) == pytest.approx(float(got), rel=1e-6)


def test_symmetry_candidates_match_float64_definition():
    b = random_batch(2, batch=4, size=8, max_symmetries=4)
    maps = symmetric_roc_transforms(
        *(jnp.asarray(b[k]) for k in ("roc_scale", "rel_pose", "ref_pose", "sym_transforms"))
    )
    pts = b["query_points"]
    checked = 0
    for k in range(4):
        got = np.einsum("bij,bhwj->bhwi", np.asarray(maps[:, k, :3, :3]), pts)
        got = got + np.asarray(maps[:, k, None, None, :3, 3]) + 0.5
        valid = k < b["sym_count"]  # padded entries are garbage, not rigid
        np.testing.assert_allclose(got[valid], _np_candidate_roc(b, k)[valid], atol=2e-5)
        checked += int(valid.sum())
    assert checked == int(b["sym_count"].sum())


def test_symmetric_flip_gives_zero_loss_where_plain_loss_is_large():
    b = random_batch(3, batch=2, size=8, max_symmetries=2)  # sample 1: identity + 180 deg about z
    flipped = _np_candidate_roc(b, 1)
    pred = np.where(b["query_mask"][..., None], flipped, 0.0).astype(np.float32)
    jb = {k: jnp.asarray(v) for k, v in b.items()}
    loss_sum, count, choice = roc_loss_terms(
        jnp.asarray(pred[1:]), {k: v[1:] for k, v in jb.items()}
    )
    assert int(choice[0]) == 2  # candidate 0 = stored, 1 = identity, 2 = the flip
    assert float(loss_sum / count) < 1e-6
    no_sym = {**{k: v[1:] for k, v in jb.items()}, "sym_count": jnp.ones((1,), jnp.int32)}
    plain = roc_loss(jnp.asarray(pred[1:]), no_sym)
    assert float(plain) > 0.02


def test_padded_symmetries_beyond_count_are_ignored():
    b = random_batch(4, batch=2, size=8, max_symmetries=3)
    b["sym_count"] = np.array([1, 2], np.int32)
    quarter = np.eye(4, dtype=np.float32)
    quarter[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    b["sym_transforms"][:, 2] = quarter  # a rigid entry, but padding (index >= count)
    # a prediction equal to the padded entry 2 must not select it
    pred = _np_candidate_roc(b, 2).astype(np.float32)
    jb = {k: jnp.asarray(v) for k, v in b.items()}
    _, _, choice = roc_loss_terms(jnp.asarray(pred), jb)
    assert int(choice[0]) <= 1 and int(choice[1]) <= 2
    b_all = {**jb, "sym_count": jnp.array([3, 3], jnp.int32)}
    _, _, choice_all = roc_loss_terms(jnp.asarray(pred), b_all)
    assert int(choice_all[0]) == 3  # once valid, the same entry is picked


def test_stored_map_wins_ties_and_gradient_flows_only_through_pred():
    b = random_batch(5, batch=2, size=8, max_symmetries=1)
    jb = {k: jnp.asarray(v) for k, v in b.items()}
    _, _, choice = roc_loss_terms(jnp.asarray(b["query_roc"]), jb)
    np.testing.assert_array_equal(np.asarray(choice), [0, 0])
    pred = jnp.asarray(b["query_roc"]) + 0.3
    g = jax.grad(lambda p: roc_loss(p, jb))(pred)
    m = b["query_mask"][..., None]
    want = np.where(m, 1.0, 0.0) / (3 * m.sum())  # |x| > beta: derivative sign(x) = 1
    np.testing.assert_allclose(np.asarray(g), np.broadcast_to(want, g.shape), rtol=1e-5)


def test_no_python_loop_per_sample_or_symmetry():
    def n_eqns(batch, syms):
        b = random_batch(6, batch=batch, size=8, max_symmetries=syms)
        jb = {k: jnp.asarray(v) for k, v in b.items()}
        jaxpr = jax.make_jaxpr(lambda p, bb: roc_loss_terms(p, bb))(jb["query_roc"], jb)
        return len(jaxpr.eqns), jaxpr

    small, _ = n_eqns(2, 4)
    large, jaxpr = n_eqns(8, 64)
    assert small == large  # the program does not grow with B or S
    shapes = [tuple(v.aval.shape) for e in jaxpr.eqns for v in e.outvars]
    assert (8, 64) in shapes  # per-sample per-candidate losses computed as one array


def _scaled(pose, scale):
    out = np.array(pose, np.float64)
    out[:3, :3] *= scale
    return out


def test_candidates_use_a_general_inverse_for_poses_that_carry_a_scale():
    # FoundationPose-layout poses: the 3x3 block is s R. The symmetric-equivalent pose and its
    # inverse must be general inverses (float64 numpy definition); a rigid inverse is wrong here.
    b = random_batch(4, batch=2, size=8, max_symmetries=2)
    ref = np.stack([_scaled(p, 1.7) for p in b["ref_pose"]]).astype(np.float32)
    query = np.stack(
        [_scaled(q @ np.linalg.inv(r) @ p, 1.0) for q, r, p in zip(
            b["rel_pose"].astype(np.float64), b["ref_pose"].astype(np.float64), ref,
            strict=True)]
    )  # fmt: skip
    rel = (query @ np.linalg.inv(ref.astype(np.float64))).astype(np.float32)
    flip = np.stack([np.eye(4), np.diag([-1.0, -1.0, 1.0, 1.0])]).astype(np.float32)
    batch = {**b, "ref_pose": ref, "rel_pose": rel, "sym_transforms": np.stack([flip, flip]),
             "sym_count": np.array([2, 2], np.int32)}  # fmt: skip
    maps = symmetric_roc_transforms(
        *(jnp.asarray(batch[k]) for k in ("roc_scale", "rel_pose", "ref_pose", "sym_transforms"))
    )
    for k in range(2):
        got = np.einsum("bij,bhwj->bhwi", np.asarray(maps[:, k, :3, :3]), b["query_points"])
        got = got + np.asarray(maps[:, k, None, None, :3, 3]) + 0.5
        np.testing.assert_allclose(got, _np_candidate_roc(batch, k), atol=5e-5)


def test_a_126_candidate_set_is_scored_in_bounded_memory_as_the_float64_definition():
    # T-LESS objects 1-4: one discrete and one continuous symmetry = 126 transforms.
    from o2a_jax.geometry.symmetry import symmetry_transforms

    info = {
        "symmetries_discrete": [np.diag([-1.0, -1.0, 1.0, 1.0]).reshape(-1).tolist()],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    }
    syms, count = symmetry_transforms(info, max_sym_disc_step=0.05, max_count=130)
    assert count == 126
    b = random_batch(8, batch=2, size=8, max_symmetries=2)
    batch = {**b, "sym_transforms": np.stack([syms, syms]),
             "sym_count": np.array([126, 70], np.int32)}  # fmt: skip
    pred = np.clip(b["query_roc"] + RNG_PRED.normal(0, 0.05, b["query_roc"].shape), 0, 1)
    jb = {k: jnp.asarray(v) for k, v in batch.items()}
    loss_sum, count_px, choice = roc_loss_terms(jnp.asarray(pred, jnp.float32), jb)
    mask = b["query_mask"].astype(np.float64)[..., None]
    want_sum, want_choice = 0.0, []
    for i in range(2):
        cands = [b["query_roc"][i].astype(np.float64)]
        cands += [_np_candidate_roc(batch, k)[i] for k in range(batch["sym_count"][i])]
        per = [np.sum(mask[i] * _np_smooth_l1(pred[i] - c)) for c in cands]
        want_choice.append(int(np.argmin(per)))
        want_sum += per[want_choice[-1]]
    assert [int(c) for c in choice] == want_choice
    np.testing.assert_allclose(float(loss_sum), want_sum, rtol=1e-5)
    jaxpr = jax.make_jaxpr(lambda p, bb: roc_loss_terms(p, bb))(jnp.asarray(pred), jb)
    sizes = [int(np.prod(v.aval.shape)) for e in jaxpr.jaxpr.eqns for v in e.outvars]
    assert max(sizes) <= 2 * 16 * 8 * 8 * 3  # one chunk of candidate maps, never all 130


RNG_PRED = np.random.default_rng(17)
