"""Metrics for L-OGM forecasts: Image Similarity (IS), MSE, SSIM, occupied-cell precision/recall/F1.

All metrics take probability-of-occupancy grids of shape ``(..., H, W)`` (NumPy arrays or torch
tensors; 0.5 = unknown) and reduce only the last two axes, so ``pred`` of shape ``(B, K, T, H, W)``
against ``target[:, None]`` of shape ``(B, 1, T, H, W)`` gives one value per sequence, sample and
frame. Leading axes broadcast against each other (NumPy rules); ``H`` and ``W`` must match.

Return type: NumPy ``float64`` arrays of the broadcast leading shape for NumPy inputs; when either
input is a torch tensor, a ``torch.float64`` tensor on the device of the first tensor argument (the
computation itself runs on the CPU). A 2-D input pair gives a 0-d result.

See ``docs/metrics.md`` for the definitions, the exact rule for absent classes and the benchmark.

Image Similarity follows Birk & Carpin (2006) exactly as in the LOPR group's evaluation code
(``BenQLange/Occupancy-Grid-Metrics``): cells are discretised into occupied (``p >= 0.85``),
occluded (``0.2 <= p < 0.85``) and free (``p < 0.2``; NaN also lands here, as in that code); for
each class the mean city-block (Manhattan) distance from the cells of that class in one map to the
nearest cell of the same class in the other map is taken in both directions, and the six terms are
summed. A directional term whose source or destination set is empty is ``H + W`` (so a class absent
from one map costs ``2 (H + W)``; absent from both maps it also costs ``2 (H + W)`` by default, as in
the reference code, or 0 with ``both_absent="zero"``). Lower is better; identical maps in which every
class is present score 0.
"""
from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np
from numba import njit

__all__ = [
    "OCCUPIED", "OCCLUDED", "FREE", "CLASS_NAMES", "OCCUPIED_THRESHOLD", "FREE_THRESHOLD",
    "discretize", "image_similarity", "mse", "ssim", "occupied_confusion", "precision_recall_f1",
    "best_of_k", "summarize",
    "l1_distance_transform_python", "image_similarity_bruteforce", "image_similarity_python",
]

OCCUPIED, OCCLUDED, FREE = 0, 1, 2
CLASS_NAMES = ("occupied", "occluded", "free")
OCCUPIED_THRESHOLD = 0.85  # p >= 0.85 -> occupied
FREE_THRESHOLD = 0.20      # p < 0.2 -> free; otherwise occluded

_BOTH_ABSENT = ("penalty", "zero")


# --------------------------------------------------------------------------------------------------
# Array plumbing: NumPy or torch in, NumPy float64 or torch.float64 out
# --------------------------------------------------------------------------------------------------

def _is_torch(x: Any) -> bool:
    torch = sys.modules.get("torch")  # never import torch just to find out
    return torch is not None and isinstance(x, torch.Tensor)


def _to_numpy(x: Any) -> np.ndarray:
    if _is_torch(x):
        import torch

        x = x.detach()
        if x.dtype in (torch.bfloat16, torch.float16):
            x = x.float()
        return x.cpu().numpy()
    return np.asarray(x)


def _torch_like(*args: Any):
    for a in args:
        if _is_torch(a):
            return a
    return None


def _wrap(result: np.ndarray, like: Any):
    result = np.asarray(result, dtype=np.float64)
    if like is None:
        return result
    import torch

    return torch.from_numpy(np.ascontiguousarray(result)).to(like.device)


def _pair(pred: Any, target: Any) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    p, t = _to_numpy(pred), _to_numpy(target)
    if p.ndim < 2 or t.ndim < 2:
        raise ValueError(f"expected grids of shape (..., H, W), got {p.shape} and {t.shape}")
    if p.shape[-2:] != t.shape[-2:]:
        raise ValueError(f"grid sizes differ: pred {p.shape[-2:]} vs target {t.shape[-2:]}")
    try:
        lead = np.broadcast_shapes(p.shape[:-2], t.shape[:-2])
    except ValueError:
        raise ValueError(f"leading shapes do not broadcast: {p.shape[:-2]} vs {t.shape[:-2]}") from None
    return p, t, tuple(lead)


def discretize(p: Any) -> np.ndarray:
    """Class labels (``uint8``, same shape) of probability grids: 0 occupied, 1 occluded, 2 free."""
    p = _to_numpy(p)
    lab = np.full(p.shape, FREE, dtype=np.uint8)
    lab[p >= FREE_THRESHOLD] = OCCLUDED
    lab[p >= OCCUPIED_THRESHOLD] = OCCUPIED
    return lab


# --------------------------------------------------------------------------------------------------
# Image Similarity: Numba kernel (exact separable two-pass city-block distance transform)
# --------------------------------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _labels(x, lab, cnt, t_occ, t_free):
    """Discretise one probability grid into ``lab`` (H, W) and count the classes. ``not (v >= t)``
    sends NaN to free, as the reference code does."""
    h, w = lab.shape
    n0 = 0
    n2 = 0
    for i in range(h):
        r0 = np.int32(0)
        r2 = np.int32(0)
        for j in range(w):
            v = x[i, j]
            a = np.uint8(not (v >= t_occ))
            b = np.uint8(not (v >= t_free))
            lab[i, j] = a + b
            r0 += np.int32(1 - a)
            r2 += np.int32(b)
        n0 += r0
        n2 += r2
    cnt[0] = n0
    cnt[1] = h * w - n0 - n2
    cnt[2] = n2


@njit(cache=True, nogil=True)
def _transpose(x, out):
    n, m = x.shape
    for j in range(m):
        for i in range(n):
            out[j, i] = x[i, j]


@njit(cache=True, nogil=True)
def _two_pass(x):
    """Exact 1-D city-block transform along axis 0 (forward then backward; inner loop contiguous)."""
    n, m = x.shape
    for r in range(1, n):
        for q in range(m):
            x[r, q] = min(x[r, q], np.int16(x[r - 1, q] + np.int16(1)))
    for r in range(n - 2, -1, -1):
        for q in range(m):
            x[r, q] = min(x[r, q], np.int16(x[r + 1, q] + np.int16(1)))


@njit(cache=True, nogil=True)
def _dt_sum(dst, c, src, first, second, inf):
    """Sum over the cells of class ``c`` in ``src`` of the city-block distance to the nearest cell
    of class ``c`` in ``dst``, where ``src`` is laid out transposed relative to ``dst``.

    The L1 distance transform is separable: an exact 1-D two-pass transform along axis 0 of
    ``dst``'s layout (contiguous inner loop), one transpose into ``second``, then the same along
    axis 0 again, which is the other image axis. ``first`` / ``second`` are int16 scratch of the
    ``dst`` / ``src`` layouts."""
    n, m = dst.shape
    for r in range(n):
        for q in range(m):
            first[r, q] = inf & (np.int16(0) - np.int16(dst[r, q] != c))
    _two_pass(first)
    _transpose(first, second)
    _two_pass(second)
    s = 0
    for q in range(m):
        acc = np.int32(0)
        for r in range(n):
            acc += np.int32(second[q, r] & (np.int16(0) - np.int16(src[q, r] == c)))
        s += acc
    return s


@njit(cache=True, nogil=True)
def _image_similarity_kernel(xa, ia, xb, ib, t_occ, t_free, both_absent_zero, out):
    """IS class terms of the pairs ``(xa[ia[p]], xb[ib[p]])`` into ``out[p, :]``.

    Map A is kept transposed (W, H) and map B in place (H, W), so that each of the six distance
    transforms of a pair starts in its destination's layout and ends in its source's."""
    h, w = xa.shape[1], xa.shape[2]
    inf = np.int16(h + w)  # larger than any in-grid L1 distance (at most H + W - 2)
    s_hw = np.empty((h, w), np.int16)
    s_wh = np.empty((w, h), np.int16)
    la = np.empty((h, w), np.uint8)
    ta = np.empty((w, h), np.uint8)
    lb = np.empty((h, w), np.uint8)
    ca = np.zeros(3, np.int64)
    cb = np.zeros(3, np.int64)
    for p in range(ia.shape[0]):
        _labels(xa[ia[p]], la, ca, t_occ, t_free)
        _transpose(la, ta)
        _labels(xb[ib[p]], lb, cb, t_occ, t_free)
        for k in range(3):
            c = np.uint8(k)
            na = ca[k]
            nb = cb[k]
            if na > 0 and nb > 0:
                a_to_b = _dt_sum(lb, c, ta, s_hw, s_wh, inf) / na
                b_to_a = _dt_sum(ta, c, lb, s_wh, s_hw, inf) / nb
                out[p, k] = a_to_b + b_to_a
            elif na == 0 and nb == 0 and both_absent_zero:
                out[p, k] = 0.0
            else:
                out[p, k] = 2.0 * (h + w)


_MAX_SIDE_SUM = 32000  # int16 distances: H + W must stay below this


def _image_similarity_scipy(xa, ia, xb, ib, t_occ, t_free, both_absent_zero, out):
    """Fallback for very large grids (H + W >= 32000): SciPy's exact taxicab transform."""
    from scipy.ndimage import distance_transform_cdt

    h, w = xa.shape[1:]
    for p in range(len(ia)):
        la, lb = discretize(xa[ia[p]]), discretize(xb[ib[p]])
        for k in range(3):
            ma, mb = la == k, lb == k
            na, nb = int(ma.sum()), int(mb.sum())
            if na and nb:
                da = distance_transform_cdt(~mb, metric="taxicab")
                db = distance_transform_cdt(~ma, metric="taxicab")
                out[p, k] = da[ma].sum() / na + db[mb].sum() / nb
            elif not na and not nb and both_absent_zero:
                out[p, k] = 0.0
            else:
                out[p, k] = 2.0 * (h + w)


def _as_float_grid(x: np.ndarray) -> np.ndarray:
    if x.dtype not in (np.float32, np.float64):
        x = x.astype(np.float64)
    return np.ascontiguousarray(x)


def image_similarity(pred: Any, target: Any, *, per_class: bool = False, both_absent: str = "penalty",
                     num_threads: int = 1):
    """Image Similarity (Birk & Carpin 2006, LOPR convention) between probability grids.

    Args:
        pred, target: occupancy probabilities, shape ``(..., H, W)``; leading axes broadcast
            (without copying the grids).
        per_class: return the three class terms (each already summed over both directions) in a
            last axis ordered ``(occupied, occluded, free)`` instead of their sum.
        both_absent: ``"penalty"`` (default, as in the LOPR reference code): a class absent from
            both maps costs ``2 (H + W)``, like a class absent from one of them; ``"zero"``: 0.
        num_threads: split the pairs over this many threads (the kernel releases the GIL).

    Returns:
        IS of shape ``(...)`` (or ``(..., 3)``), float64; NumPy for NumPy inputs, a torch tensor on
        the input's device for torch inputs. Lower is better. A directional term whose source or
        destination class set is empty is ``H + W``.
    """
    if both_absent not in _BOTH_ABSENT:
        raise ValueError(f"both_absent must be one of {_BOTH_ABSENT}, got {both_absent!r}")
    like = _torch_like(pred, target)
    p, t, lead = _pair(pred, target)
    h, w = p.shape[-2:]
    if h == 0 or w == 0:
        raise ValueError("empty grids")
    xa = _as_float_grid(p).reshape(-1, h, w)
    xb = _as_float_grid(t).reshape(-1, h, w)
    ia = np.broadcast_to(np.arange(xa.shape[0]).reshape(p.shape[:-2]), lead).ravel()
    ib = np.broadcast_to(np.arange(xb.shape[0]).reshape(t.shape[:-2]), lead).ravel()
    n = ia.shape[0]
    out = np.empty((n, 3), np.float64)
    kernel = _image_similarity_kernel if h + w < _MAX_SIDE_SUM else _image_similarity_scipy
    if xb.dtype != xa.dtype:
        xa, xb = xa.astype(np.float64), xb.astype(np.float64)
    thr = (xa.dtype.type(OCCUPIED_THRESHOLD), xa.dtype.type(FREE_THRESHOLD))
    zero = both_absent == "zero"
    threads = max(1, min(int(num_threads), n))
    if threads == 1:
        kernel(xa, ia, xb, ib, *thr, zero, out)
    else:
        from concurrent.futures import ThreadPoolExecutor

        bounds = np.linspace(0, n, threads + 1).astype(np.int64)
        with ThreadPoolExecutor(threads) as ex:
            futs = [ex.submit(kernel, xa, ia[s:e], xb, ib[s:e], *thr, zero, out[s:e])
                    for s, e in zip(bounds[:-1], bounds[1:]) if e > s]
            for f in futs:
                f.result()
    res = out.reshape(lead + (3,)) if per_class else out.sum(axis=-1).reshape(lead)
    return _wrap(res, like)


# --------------------------------------------------------------------------------------------------
# Reference implementations (slow, obviously right): used by the tests and the benchmark
# --------------------------------------------------------------------------------------------------

def _reference_terms(la: np.ndarray, lb: np.ndarray, mean_dist, both_absent: str) -> np.ndarray:
    h, w = la.shape
    out = np.zeros(3)
    for c in range(3):
        a, b = la == c, lb == c
        if a.any() and b.any():
            out[c] = mean_dist(a, b) + mean_dist(b, a)
        elif not a.any() and not b.any() and both_absent == "zero":
            out[c] = 0.0
        else:
            out[c] = 2.0 * (h + w)
    return out


def _bruteforce_mean_dist(src: np.ndarray, dst: np.ndarray, chunk: int = 1024) -> float:
    """Mean over ``src`` cells of the L1 distance to the nearest ``dst`` cell, by all pairs."""
    s = np.argwhere(src).astype(np.int64)
    d = np.argwhere(dst).astype(np.int64)
    total = 0
    for k in range(0, len(s), chunk):
        blk = s[k:k + chunk]
        dist = np.abs(blk[:, None, 0] - d[None, :, 0]) + np.abs(blk[:, None, 1] - d[None, :, 1])
        total += int(dist.min(axis=1).sum())
    return total / len(s)


def image_similarity_bruteforce(pred: Any, target: Any, *, per_class: bool = False,
                                both_absent: str = "penalty") -> np.ndarray:
    """All-pairs reference of :func:`image_similarity` for a single ``(H, W)`` pair (NumPy out)."""
    la, lb = discretize(pred), discretize(target)
    if la.ndim != 2 or la.shape != lb.shape:
        raise ValueError("the reference takes one (H, W) pair")
    terms = _reference_terms(la, lb, _bruteforce_mean_dist, both_absent)
    return terms if per_class else np.float64(terms.sum())


def l1_distance_transform_python(mask) -> list[list[int]]:
    """Pure-Python two-pass (Rosenfeld-Pfaltz) city-block distance transform of a 2-D boolean mask:
    distance of every cell to the nearest True cell; ``H + W`` everywhere if the mask is empty."""
    rows = [[bool(v) for v in r] for r in mask]
    h, w = len(rows), len(rows[0]) if rows else 0
    inf = h + w
    d = [[0 if rows[i][j] else inf for j in range(w)] for i in range(h)]
    for i in range(h):
        di, up = d[i], d[i - 1] if i else None
        for j in range(w):
            v = di[j]
            if up is not None and up[j] + 1 < v:
                v = up[j] + 1
            if j and di[j - 1] + 1 < v:
                v = di[j - 1] + 1
            di[j] = v
    for i in range(h - 1, -1, -1):
        di, down = d[i], d[i + 1] if i < h - 1 else None
        for j in range(w - 1, -1, -1):
            v = di[j]
            if down is not None and down[j] + 1 < v:
                v = down[j] + 1
            if j < w - 1 and di[j + 1] + 1 < v:
                v = di[j + 1] + 1
            di[j] = min(v, inf)
    return d


def _python_mean_dist(src: np.ndarray, dst: np.ndarray) -> float:
    d = l1_distance_transform_python(dst.tolist())
    s = src.tolist()
    total = n = 0
    for i, row in enumerate(s):
        for j, v in enumerate(row):
            if v:
                total += d[i][j]
                n += 1
    return total / n


def image_similarity_python(pred: Any, target: Any, *, per_class: bool = False,
                            both_absent: str = "penalty") -> np.ndarray:
    """:func:`image_similarity` for one ``(H, W)`` pair with the pure-Python two-pass transform."""
    la, lb = discretize(pred), discretize(target)
    if la.ndim != 2 or la.shape != lb.shape:
        raise ValueError("the reference takes one (H, W) pair")
    terms = _reference_terms(la, lb, _python_mean_dist, both_absent)
    return terms if per_class else np.float64(terms.sum())


# --------------------------------------------------------------------------------------------------
# MSE, SSIM, occupied-cell precision / recall / F1
# --------------------------------------------------------------------------------------------------

def mse(pred: Any, target: Any):
    """Mean squared error over the last two axes: shape ``(...)``, float64."""
    like = _torch_like(pred, target)
    p, t, _ = _pair(pred, target)
    d = p.astype(np.float64) - t.astype(np.float64)
    return _wrap(np.mean(d * d, axis=(-2, -1)), like)


def _gaussian_window(size: int, sigma: float) -> np.ndarray:
    x = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    g = np.exp(-(x * x) / (2.0 * sigma * sigma))
    return g / g.sum()


@njit(cache=True, nogil=True)
def _ssim_kernel(xa, ia, xb, ib, g, c1, c2, out):
    """Mean SSIM of the pairs ``(xa[ia[p]], xb[ib[p]])`` over the valid windows, in float64:
    separable Gaussian filtering of x, y, x^2, y^2, xy along the rows, then the columns."""
    h, w = xa.shape[1], xa.shape[2]
    r = g.shape[0]
    ho = h - r + 1
    wo = w - r + 1
    rows = np.empty((5, h, wo))
    col = np.empty((5, wo))
    for p in range(ia.shape[0]):
        x = xa[ia[p]]
        y = xb[ib[p]]
        rows[:] = 0.0
        for i in range(h):
            for k in range(r):
                gk = g[k]
                for j in range(wo):
                    xv = np.float64(x[i, j + k])
                    yv = np.float64(y[i, j + k])
                    rows[0, i, j] += gk * xv
                    rows[1, i, j] += gk * yv
                    rows[2, i, j] += gk * xv * xv
                    rows[3, i, j] += gk * yv * yv
                    rows[4, i, j] += gk * xv * yv
        total = 0.0
        for i in range(ho):
            col[:] = 0.0
            for k in range(r):
                gk = g[k]
                for q in range(5):
                    for j in range(wo):
                        col[q, j] += gk * rows[q, i + k, j]
            acc = 0.0
            for j in range(wo):
                mx = col[0, j]
                my = col[1, j]
                sxx = col[2, j] - mx * mx
                syy = col[3, j] - my * my
                sxy = col[4, j] - mx * my
                acc += ((2.0 * mx * my + c1) * (2.0 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
            total += acc
        out[p] = total / (ho * wo)


def ssim(pred: Any, target: Any, *, data_range: float = 1.0, window_size: int = 11, sigma: float = 1.5,
         k1: float = 0.01, k2: float = 0.03):
    """Mean SSIM (Wang et al. 2004) over the last two axes: shape ``(...)``, float64.

    Gaussian window ``window_size`` x ``window_size`` (separable, normalised, sigma 1.5), population
    (weighted) statistics, ``C1 = (k1 L)^2``, ``C2 = (k2 L)^2`` with ``L = data_range`` (1 for
    probabilities), averaged over the windows that lie fully inside the grid ("valid" region, as in
    the reference MATLAB code and scikit-image with ``gaussian_weights=True,
    use_sample_covariance=False``). The data range is fixed, not taken from each target frame.
    Higher is better; identical grids give 1.
    """
    if window_size % 2 != 1 or window_size < 1:
        raise ValueError("window_size must be a positive odd integer")
    like = _torch_like(pred, target)
    p, t, lead = _pair(pred, target)
    h, w = p.shape[-2:]
    if h < window_size or w < window_size:
        raise ValueError(f"grid {h}x{w} smaller than the {window_size}x{window_size} SSIM window")
    xa = _as_float_grid(p).reshape(-1, h, w)
    xb = _as_float_grid(t).reshape(-1, h, w)
    if xa.dtype != xb.dtype:
        xa, xb = xa.astype(np.float64), xb.astype(np.float64)
    ia = np.broadcast_to(np.arange(xa.shape[0]).reshape(p.shape[:-2]), lead).ravel()
    ib = np.broadcast_to(np.arange(xb.shape[0]).reshape(t.shape[:-2]), lead).ravel()
    out = np.empty(ia.shape[0], np.float64)
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    _ssim_kernel(xa, ia, xb, ib, _gaussian_window(window_size, sigma), float(c1), float(c2), out)
    return _wrap(out.reshape(lead), like)


def occupied_confusion(pred: Any, target: Any, *, threshold: float = OCCUPIED_THRESHOLD):
    """Counts of occupied cells (``p >= threshold``) per frame: ``(tp, fp, fn)``, int64 arrays ``(...)``."""
    p, t, lead = _pair(pred, target)
    po = np.broadcast_to(p >= threshold, lead + p.shape[-2:])
    to = np.broadcast_to(t >= threshold, lead + p.shape[-2:])
    tp = np.count_nonzero(po & to, axis=(-2, -1))
    fp = np.count_nonzero(po & ~to, axis=(-2, -1))
    fn = np.count_nonzero(~po & to, axis=(-2, -1))
    return (np.asarray(tp, np.int64), np.asarray(fp, np.int64), np.asarray(fn, np.int64))


def _ratio(num: np.ndarray, den: np.ndarray, zero_division: float) -> np.ndarray:
    num = np.asarray(num, np.float64)
    den = np.asarray(den, np.float64)
    out = np.full(np.broadcast(num, den).shape, zero_division, np.float64)
    np.divide(num, den, out=out, where=den > 0)
    return out


def precision_recall_f1(pred: Any, target: Any, *, threshold: float = OCCUPIED_THRESHOLD,
                        average: str = "frame", zero_division: float = float("nan")) -> dict:
    """Occupied-cell precision, recall and F1 (occupied = ``p >= threshold`` in both maps).

    ``average="frame"``: one value per frame, arrays of shape ``(...)``; ``"micro"``: counts summed
    over all frames first, scalars. ``precision = tp / (tp + fp)``, ``recall = tp / (tp + fn)``,
    ``f1 = 2 tp / (2 tp + fp + fn)``; a zero denominator gives ``zero_division`` (NaN by default, so
    ``np.nanmean`` skips frames without occupied cells). Returns a dict with keys precision, recall,
    f1, tp, fp, fn (float64 / int64; torch tensors for torch inputs).
    """
    if average not in ("frame", "micro"):
        raise ValueError("average must be 'frame' or 'micro'")
    like = _torch_like(pred, target)
    tp, fp, fn = occupied_confusion(pred, target, threshold=threshold)
    if average == "micro":
        tp, fp, fn = tp.sum(), fp.sum(), fn.sum()
    res = {
        "precision": _ratio(tp, tp + fp, zero_division),
        "recall": _ratio(tp, tp + fn, zero_division),
        "f1": _ratio(2 * tp, 2 * tp + fp + fn, zero_division),
    }
    out = {k: _wrap(v, like) for k, v in res.items()}
    for k, v in (("tp", tp), ("fp", fp), ("fn", fn)):
        v = np.asarray(v, np.int64)
        if like is None:
            out[k] = v
        else:
            import torch

            out[k] = torch.from_numpy(np.ascontiguousarray(v)).to(like.device)
    return out


# --------------------------------------------------------------------------------------------------
# Stochastic models: best of K, and mean +- standard error
# --------------------------------------------------------------------------------------------------

def best_of_k(values: Any, *, lower_is_better: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Best of K samples per sequence, chosen by the mean over the horizon.

    Args:
        values: per-sample, per-frame metric of shape ``(B, K, T)`` (e.g. IS).
        lower_is_better: True for IS / MSE (argmin), False for SSIM / F1 (argmax).

    Returns:
        ``(best, index)``: ``best`` of shape ``(B, T)`` is the chosen sample's per-frame values,
        ``index`` of shape ``(B,)`` (int64) the chosen sample. Ties go to the lowest index.
    """
    v = np.asarray(_to_numpy(values), dtype=np.float64)
    if v.ndim != 3:
        raise ValueError(f"expected values of shape (B, K, T), got {v.shape}")
    if v.shape[1] == 0 or v.shape[2] == 0:
        raise ValueError("need at least one sample and one frame")
    score = v.mean(axis=2)
    idx = np.argmin(score, axis=1) if lower_is_better else np.argmax(score, axis=1)
    best = np.take_along_axis(v, idx[:, None, None], axis=1)[:, 0, :]
    return best, idx.astype(np.int64)


def summarize(values: Any, axis: int | None = None):
    """Mean and standard error of the mean (``std(ddof=1) / sqrt(n)``).

    ``axis=None`` flattens and returns two floats; otherwise arrays reduced along ``axis`` (e.g.
    ``axis=0`` on ``(B, T)`` gives a per-frame curve over sequences). With a single value the
    standard error is NaN.
    """
    v = np.asarray(_to_numpy(values), dtype=np.float64)
    if axis is None:
        v = v.reshape(-1)
        axis = 0
    n = v.shape[axis]
    if n == 0:
        raise ValueError("summarize needs at least one value")
    mean = v.mean(axis=axis)
    if n > 1:
        sem = v.std(axis=axis, ddof=1) / math.sqrt(n)
    else:
        sem = np.full(np.shape(mean), np.nan)
    if np.ndim(mean) == 0:
        return float(mean), float(sem)
    return mean, sem
