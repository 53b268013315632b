"""Numba kernel of the sweep pre-filter (NaN/inf, ego box, height band, range).

:func:`prefilter_code` classifies one point; :func:`prefilter_kernel` runs it
over a sweep, and :func:`ogmkit.kernels.ground.radial_ground_kernel` can run it
in its own first pass over the points (one pass less per sweep in
:func:`ogmkit.occupancy.measure_sweep`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

@njit(cache=True, inline="always")
def prefilter_code(x, y, z, pf):
    """Which filter removes the point ``(x, y, z)``: 0 none (kept), 1 not finite, 2 ego box, 3
    height band, 4 range, tested in that order.  ``pf`` = ``(use_ego, ex0, ex1, ey0, ey1, use_z,
    z_lo, z_hi, use_range, max_range ** 2, cx, cy)`` (see :func:`prefilter_kernel`)."""
    if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
        return 1
    if pf[0] and x >= pf[1] and x <= pf[2] and y >= pf[3] and y <= pf[4]:
        return 2
    if pf[5] and (z < pf[6] or z > pf[7]):
        return 3
    if pf[8]:
        dx = x - pf[10]
        dy = y - pf[11]
        if dx * dx + dy * dy > pf[9]:
            return 4
    return 0


@njit(cache=True)
def prefilter_kernel(points, pf):
    """Keep-mask of a sweep and the counts of what each filter removed.

    ``pf``: the filters as a tuple ``(use_ego, ex0, ex1, ey0, ey1, use_z, z_lo, z_hi, use_range,
    max_range ** 2, cx, cy)``: the ego box ``[ex0, ex1] x [ey0, ey1]``, the height band ``[z_lo,
    z_hi]`` and the planar range from ``(cx, cy)``, each used when its flag is set.  Returns
    ``(keep, counts)``: ``counts[k]`` the points removed by filter ``k`` of
    :func:`prefilter_code` (1 not finite, 2 ego box, 3 height band, 4 range; filters apply in
    that order and each counts only the points the earlier ones kept).
    """
    n = points.shape[0]
    keep = np.zeros(n, dtype=np.bool_)
    counts = np.zeros(5, dtype=np.int64)
    for i in range(n):
        code = prefilter_code(points[i, 0], points[i, 1], points[i, 2], pf)
        counts[code] += 1
        keep[i] = code == 0
    return keep, counts
