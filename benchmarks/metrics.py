"""Throughput of the Image Similarity metric (and SSIM / MSE) on one core.

    python benchmarks/metrics.py [--pairs 2048] [--size 128] [--repeats 5] [--json]

Numba and torch are pinned to one thread; the IS kernel is single-threaded by construction. Prints
IS pairs per second at size x size, the ratio to the all-pairs brute force and to a pure-Python
two-pass distance transform (both timed on a few pairs, and checked to give the same values), and
SSIM / MSE pairs per second. The issue's target: >= 5000 IS pairs/s per core at 128 x 128.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import time

import numba
import numpy as np
import torch
from scipy.ndimage import gaussian_filter

from lopr_models import metrics as M


from _common import cpu_name  # noqa: E402  (benchmarks/ is on sys.path when a script runs)

def ogm_like(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
    """Grids with all three classes in blobs (the kernel's cost does not depend on content)."""
    x = gaussian_filter(rng.random((n, size, size)), sigma=(0, 2, 2))
    x = (x - x.mean()) / x.std()
    return np.clip(0.5 + 0.35 * x, 0, 1).astype(np.float32)


def _time(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--pairs", type=int, default=2048)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--python-pairs", type=int, default=3)
    p.add_argument("--bruteforce-pairs", type=int, default=2)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    numba.set_num_threads(1)
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    pred = ogm_like(rng, a.pairs, a.size)
    target = ogm_like(rng, a.pairs, a.size)

    M.image_similarity(pred[:2], target[:2])  # compile (or load the Numba cache) outside the timing
    times = _time(lambda: M.image_similarity(pred, target), a.repeats)
    fast = M.image_similarity(pred, target)
    is_rate = a.pairs / statistics.median(times)

    k = min(a.python_pairs, a.pairs)
    t0 = time.perf_counter()
    py = [M.image_similarity_python(pred[i], target[i]) for i in range(k)]
    py_rate = k / (time.perf_counter() - t0)
    kb = min(a.bruteforce_pairs, a.pairs)
    t0 = time.perf_counter()
    bf = [M.image_similarity_bruteforce(pred[i], target[i]) for i in range(kb)]
    bf_rate = kb / (time.perf_counter() - t0)
    np.testing.assert_allclose(fast[:k], py, rtol=1e-12)
    np.testing.assert_allclose(fast[:kb], bf, rtol=1e-12)

    n_small = min(a.pairs, 512)
    M.ssim(pred[:2], target[:2])
    ssim_rate = n_small / statistics.median(_time(lambda: M.ssim(pred[:n_small], target[:n_small]), 3))
    mse_rate = n_small / statistics.median(_time(lambda: M.mse(pred[:n_small], target[:n_small]), 3))

    res = dict(
        date=datetime.date.today().isoformat(),
        cpu=cpu_name(), cpu_count=os.cpu_count(),
        grid=f"{a.size}x{a.size}", dtype="float32", pairs=a.pairs, threads=1,
        is_pairs_per_s=round(is_rate, 1),
        is_us_per_pair=round(1e6 / is_rate, 2),
        is_pairs_per_s_best=round(a.pairs / min(times), 1),
        python_pairs_per_s=round(py_rate, 3),
        bruteforce_pairs_per_s=round(bf_rate, 4),
        speedup_vs_python=round(is_rate / py_rate, 1),
        speedup_vs_bruteforce=round(is_rate / bf_rate, 1),
        ssim_pairs_per_s=round(ssim_rate, 1),
        mse_pairs_per_s=round(mse_rate, 1),
        target_is_pairs_per_s=5000,
        meets_target=bool(is_rate >= 5000),
        numba=numba.__version__, numpy=np.__version__,
    )
    if a.json:
        print(json.dumps(res))
    else:
        for key, v in res.items():
            print(f"{key:24s} {v}")


if __name__ == "__main__":
    main()
