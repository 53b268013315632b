"""lopr_models.metrics: IS against brute force and hand-computed values, SSIM, MSE, F1, best-of-K."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.ndimage import distance_transform_cdt

from lopr_models import metrics as M

# Values on and around both thresholds (0.2 and 0.85 are inclusive lower bounds) plus NaN (free).
VALUES = [0.0, 0.1, 0.19999, 0.2, 0.5, 0.84999, 0.85, 0.9, 1.0, float("nan")]


@st.composite
def grid_pairs(draw):
    h = draw(st.integers(1, 9))
    w = draw(st.integers(1, 9))
    # A per-map palette: often only one or two classes, so absent classes are common.
    def one():
        palette = draw(st.lists(st.sampled_from(VALUES), min_size=1, max_size=4))
        return draw(hnp.arrays(np.float64, (h, w), elements=st.sampled_from(palette)))
    return one(), one()


def scipy_is(p, t, both_absent="penalty"):
    """Third, independent implementation: SciPy's exact taxicab transform."""
    la, lb = M.discretize(p), M.discretize(t)
    h, w = la.shape
    total = 0.0
    for c in range(3):
        a, b = la == c, lb == c
        if a.any() and b.any():
            total += distance_transform_cdt(~b, metric="taxicab")[a].mean()
            total += distance_transform_cdt(~a, metric="taxicab")[b].mean()
        elif a.any() or b.any() or both_absent == "penalty":
            total += 2 * (h + w)
    return total


# ------------------------------------------------------------------------------------------------
# Image Similarity
# ------------------------------------------------------------------------------------------------

@settings(max_examples=150, deadline=None)
@given(grid_pairs(), st.sampled_from(["penalty", "zero"]))
def test_is_matches_bruteforce(pair, both_absent):
    p, t = pair
    fast = M.image_similarity(p, t, per_class=True, both_absent=both_absent)
    brute = M.image_similarity_bruteforce(p, t, per_class=True, both_absent=both_absent)
    np.testing.assert_allclose(fast, brute, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(M.image_similarity_python(p, t, per_class=True, both_absent=both_absent),
                               brute, rtol=1e-12, atol=1e-12)
    assert M.image_similarity(p, t, both_absent=both_absent) == pytest.approx(brute.sum(), abs=1e-9)
    # symmetric, and the float32 path agrees with float64 (the thresholds are exact in float32)
    assert M.image_similarity(t, p, both_absent=both_absent) == pytest.approx(brute.sum(), abs=1e-9)
    assert M.image_similarity(p.astype(np.float32), t.astype(np.float32),
                              both_absent=both_absent) == pytest.approx(brute.sum(), abs=1e-9)


def test_is_random_128_against_scipy_and_bruteforce():
    rng = np.random.default_rng(3)
    p = rng.random((3, 128, 128))
    t = np.clip(p + rng.normal(0, 0.3, p.shape), 0, 1)
    fast = M.image_similarity(p, t)
    for i in range(3):
        assert fast[i] == pytest.approx(scipy_is(p[i], t[i]), rel=1e-12)
    assert fast[0] == pytest.approx(M.image_similarity_bruteforce(p[0], t[0]), rel=1e-12)
    # the SciPy fallback used for huge grids gives the same terms
    out = np.empty((3, 3))
    idx = np.arange(3)
    M._image_similarity_scipy(p, idx, t, idx, 0.85, 0.2, False, out)
    np.testing.assert_allclose(out, M.image_similarity(p, t, per_class=True), rtol=1e-12)


def test_is_identical_maps_is_zero():
    rng = np.random.default_rng(0)
    p = rng.random((4, 32, 40))
    assert np.all(M.image_similarity(p, p) == 0.0)


@pytest.mark.parametrize("dy,dx", [(0, 0), (1, 0), (0, -3), (2, 5), (-6, -8), (9, 11)])
def test_is_single_occupied_cell_shifted(dy, dx):
    h, w = 16, 20
    a = np.zeros((h, w))
    b = np.zeros((h, w))
    a[6, 8] = 1.0
    b[6 + dy, 8 + dx] = 1.0
    shift = abs(dx) + abs(dy)
    # occupied: |dx|+|dy| each way; free: one free cell per map is 1 away from the other's free set
    # when the cells differ; occluded: absent from both maps.
    free = 2.0 / (h * w - 1) if shift else 0.0
    got = M.image_similarity(a, b, per_class=True, both_absent="zero")
    np.testing.assert_allclose(got, [2 * shift, 0.0, free], rtol=1e-14)
    got = M.image_similarity(a, b, per_class=True)  # the LOPR convention: absent in both costs too
    np.testing.assert_allclose(got, [2 * shift, 2 * (h + w), free], rtol=1e-14)
    assert M.image_similarity(a, b) == pytest.approx(2 * shift + 2 * (h + w) + free)


def test_is_class_absent_from_one_map():
    h, w = 8, 10
    a = np.full((h, w), 0.5)
    a[:, :5] = 0.0   # occluded + free
    b = a.copy()
    b[2, 7] = 0.9    # b also has one occupied cell; a has none
    terms = M.image_similarity(a, b, per_class=True)
    assert terms[M.OCCUPIED] == 2 * (h + w)
    # b's occluded set lost the cell (2, 7), which is 1 from b's nearest occluded cell: 1 / 40 from
    # a to b, 0 from b to a; the free halves are identical
    assert terms[M.OCCLUDED] == pytest.approx(1 / 40) and terms[M.FREE] == 0.0
    # a map with no occupied cell against itself: penalty by default, 0 with both_absent="zero"
    assert M.image_similarity(a, a) == 2 * (h + w)
    assert M.image_similarity(a, a, both_absent="zero") == 0.0


def test_is_thresholds():
    lab = M.discretize(np.array([0.0, 0.19999, 0.2, 0.5, 0.84999, 0.85, 1.0, np.nan]))
    assert lab.tolist() == [2, 2, 1, 1, 1, 0, 0, 2]
    assert M.CLASS_NAMES[M.OCCUPIED] == "occupied" and M.CLASS_NAMES[M.FREE] == "free"


def test_is_batch_shapes_broadcasting_and_types():
    rng = np.random.default_rng(1)
    pred = rng.random((2, 3, 4, 24, 24))   # (B, K, T, H, W)
    target = rng.random((2, 1, 4, 24, 24))  # (B, 1, T, H, W): broadcast over samples
    res = M.image_similarity(pred, target)
    assert res.shape == (2, 3, 4) and res.dtype == np.float64
    for b, k, t in [(0, 0, 0), (1, 2, 3), (0, 1, 2)]:
        assert res[b, k, t] == pytest.approx(M.image_similarity_bruteforce(pred[b, k, t], target[b, 0, t]))
    assert M.image_similarity(pred, target, per_class=True).shape == (2, 3, 4, 3)
    np.testing.assert_array_equal(M.image_similarity(pred, target, num_threads=2), res)
    # 2-D pair -> 0-d array; torch in -> torch float64 out, same values
    assert M.image_similarity(pred[0, 0, 0], target[0, 0, 0]).shape == ()
    tr = M.image_similarity(torch.from_numpy(pred).float(), torch.from_numpy(target).float())
    assert isinstance(tr, torch.Tensor) and tr.dtype == torch.float64 and tuple(tr.shape) == (2, 3, 4)
    np.testing.assert_allclose(tr.numpy(), M.image_similarity(pred.astype(np.float32),
                                                              target.astype(np.float32)))
    # mixed numpy / torch and integer grids
    mixed = M.image_similarity(pred[0, 0], torch.from_numpy(target[0, 0]))
    assert isinstance(mixed, torch.Tensor)
    ints = (pred[0, 0] > 0.5).astype(np.int64)
    assert M.image_similarity(ints, ints, both_absent="zero").tolist() == [0.0] * 4
    # empty batch
    assert M.image_similarity(np.zeros((0, 8, 8)), np.zeros((0, 8, 8))).shape == (0,)


def test_is_errors():
    with pytest.raises(ValueError, match="grid sizes differ"):
        M.image_similarity(np.zeros((4, 4)), np.zeros((4, 5)))
    with pytest.raises(ValueError, match="broadcast"):
        M.image_similarity(np.zeros((2, 4, 4)), np.zeros((3, 4, 4)))
    with pytest.raises(ValueError, match="both_absent"):
        M.image_similarity(np.zeros((4, 4)), np.zeros((4, 4)), both_absent="ignore")


def test_python_distance_transform():
    rng = np.random.default_rng(5)
    mask = rng.random((13, 17)) < 0.05
    mask[0, 0] = True
    d = np.array(M.l1_distance_transform_python(mask))
    np.testing.assert_array_equal(d, distance_transform_cdt(~mask, metric="taxicab"))
    assert np.all(np.array(M.l1_distance_transform_python(np.zeros((3, 4), bool))) == 7)


# ------------------------------------------------------------------------------------------------
# MSE, SSIM, precision / recall / F1
# ------------------------------------------------------------------------------------------------

def test_mse():
    a = np.zeros((2, 4, 4))
    b = np.zeros((2, 4, 4))
    b[1, 0, :2] = 1.0
    np.testing.assert_allclose(M.mse(a, b), [0.0, 2 / 16])
    assert isinstance(M.mse(torch.zeros(3, 3), torch.ones(3, 3)), torch.Tensor)


def _ssim_slow(x, y, size=11, sigma=1.5, c1=0.01 ** 2, c2=0.03 ** 2):
    g = np.exp(-((np.arange(size) - size // 2) ** 2) / (2 * sigma ** 2))
    win = np.outer(g, g)
    win /= win.sum()
    vals = []
    for i in range(x.shape[0] - size + 1):
        for j in range(x.shape[1] - size + 1):
            px, py = x[i:i + size, j:j + size], y[i:i + size, j:j + size]
            mx, my = (win * px).sum(), (win * py).sum()
            vx = (win * (px - mx) ** 2).sum()
            vy = (win * (py - my) ** 2).sum()
            cxy = (win * (px - mx) * (py - my)).sum()
            vals.append((2 * mx * my + c1) * (2 * cxy + c2) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2)))
    return float(np.mean(vals))


def test_ssim():
    rng = np.random.default_rng(2)
    x = rng.random((3, 20, 18))
    y = np.clip(x + rng.normal(0, 0.2, x.shape), 0, 1)
    np.testing.assert_allclose(M.ssim(x, x), 1.0, rtol=1e-12)
    np.testing.assert_allclose(M.ssim(np.full((16, 16), 0.5), np.full((16, 16), 0.5)), 1.0)
    s = M.ssim(x, y)
    assert s.shape == (3,) and np.all(s < 1)
    for i in range(3):
        assert s[i] == pytest.approx(_ssim_slow(x[i], y[i]), rel=1e-10)
    np.testing.assert_allclose(M.ssim(y, x), s, rtol=1e-12)
    ts = M.ssim(torch.from_numpy(x), torch.from_numpy(y))
    assert isinstance(ts, torch.Tensor) and torch.allclose(ts, torch.from_numpy(s))
    with pytest.raises(ValueError, match="smaller than"):
        M.ssim(np.zeros((8, 8)), np.zeros((8, 8)))


def test_precision_recall_f1_hand_example():
    pred = np.zeros((5, 5))
    target = np.zeros((5, 5))
    pred[0, 0] = pred[1, 1] = pred[2, 2] = 0.9     # 3 predicted occupied
    target[1, 1] = target[2, 2] = 0.85              # 2 hits (0.85 counts as occupied)
    target[3, 3] = target[4, 4] = 1.0               # 2 misses
    target[0, 0] = 0.84                             # not occupied -> pred[0, 0] is a false positive
    r = M.precision_recall_f1(pred, target)
    assert (int(r["tp"]), int(r["fp"]), int(r["fn"])) == (2, 1, 2)
    assert r["precision"] == pytest.approx(2 / 3)
    assert r["recall"] == pytest.approx(1 / 2)
    assert r["f1"] == pytest.approx(4 / 7)
    # per frame vs micro average, and the zero-division convention
    both = np.stack([pred, np.zeros((5, 5))])
    tgt = np.stack([target, np.zeros((5, 5))])
    fr = M.precision_recall_f1(both, tgt)
    assert fr["f1"][0] == pytest.approx(4 / 7) and math.isnan(fr["f1"][1])
    assert M.precision_recall_f1(both, tgt, zero_division=1.0)["f1"][1] == 1.0
    mi = M.precision_recall_f1(both, tgt, average="micro")
    assert mi["f1"] == pytest.approx(4 / 7) and mi["f1"].shape == ()
    tr = M.precision_recall_f1(torch.from_numpy(pred), torch.from_numpy(target))
    assert isinstance(tr["f1"], torch.Tensor) and float(tr["f1"]) == pytest.approx(4 / 7)


# ------------------------------------------------------------------------------------------------
# Best of K and summaries
# ------------------------------------------------------------------------------------------------

def test_best_of_k():
    v = np.array([
        [[3.0, 3.0], [1.0, 4.0], [2.0, 2.0]],   # means 3.0, 2.5, 2.0 -> sample 2
        [[1.0, 1.0], [0.0, 2.0], [5.0, 5.0]],   # means 1.0, 1.0 (tie -> first), 5.0
    ])
    best, idx = M.best_of_k(v)
    assert idx.tolist() == [2, 0] and best.tolist() == [[2.0, 2.0], [1.0, 1.0]]
    best, idx = M.best_of_k(v, lower_is_better=False)
    assert idx.tolist() == [0, 2] and best.tolist() == [[3.0, 3.0], [5.0, 5.0]]
    _, idx = M.best_of_k(torch.from_numpy(v))
    assert idx.tolist() == [2, 0]
    with pytest.raises(ValueError):
        M.best_of_k(np.zeros((2, 3)))


def test_summarize():
    mean, sem = M.summarize([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5 and sem == pytest.approx(np.std([1, 2, 3, 4], ddof=1) / 2)
    m1, s1 = M.summarize([7.0])
    assert m1 == 7.0 and math.isnan(s1)
    means, sems = M.summarize(np.array([[1.0, 10.0], [3.0, 20.0]]), axis=0)
    np.testing.assert_allclose(means, [2.0, 15.0])
    np.testing.assert_allclose(sems, [1.0, 5.0])
    with pytest.raises(ValueError):
        M.summarize([])


def test_best_of_k_pipeline_on_is():
    """pred (B, K, T, H, W) vs target (B, T, H, W): IS per sample per frame -> best of K -> summary."""
    rng = np.random.default_rng(4)
    target = rng.random((3, 2, 16, 16))
    pred = np.stack([target, rng.random((3, 2, 16, 16)), 1 - target], axis=1)  # sample 0 is perfect
    is_bkt = M.image_similarity(pred, target[:, None])
    best, idx = M.best_of_k(is_bkt)
    assert idx.tolist() == [0, 0, 0] and np.all(best == 0)
    mean, sem = M.summarize(best.mean(axis=1))
    assert mean == 0.0 and sem == 0.0
