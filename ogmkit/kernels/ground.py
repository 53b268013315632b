"""Numba kernels of the radial (polar-grid) ground segmentation.

Polar bins
----------
Azimuth sectors are exact uniform angular bins of ``2*pi/n_sectors`` counted
counter-clockwise from ego +x (so sector 0 starts straight ahead and sector
``n/4`` starts at the left), computed without ``atan2``: the quadrant is found
from the signs, the angle inside it from ``t = min/max`` of the rotated
coordinates compared with a table of ``tan(k * delta)``
(see :func:`sector_tables`).  ``n_sectors`` must be a multiple of 4.  Rings are
``floor(r / ring_m)`` with ``r`` the planar distance to the polar centre.

Growth
------
Per cell the kernel keeps ``z_min`` and ``z_max``.  Rings are then visited from
the centre outwards.  Every sector carries a ground reference ``(h, r)``: the
last accepted ground height and the ring radius where it was seen, initially
``(z0, 0)``.  For the cell of ring ``i`` in sector ``j`` the reference is taken
from the inner neighbours -- sectors ``j-1, j, j+1`` after ring ``i-1`` -- as
the one seen at the largest radius (own sector on ties, then ``j-1``).  With
``tol = max_step + max_slope * (r_i - r_ref)`` the cell

* holds no ground when ``z_min > h + tol`` (a step up: obstacle);
* is a ground cell when ``z_max - z_min <= max_spread``: all its points are
  ground;
* else is a mixed cell: ground at ``z_min``; its points up to
  ``z_min + point_tol`` are ground.

Ground and mixed cells set the sector's reference to ``(z_min, r_i)``; other
sectors take the freshest inner-neighbour reference, so an estimate runs round
occluders (shadows) instead of going stale.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numba import njit

from ogmkit.kernels.prefilter import prefilter_code

LUT_SIZE = 4096


@lru_cache(maxsize=16)
def sector_tables(n_sectors: int) -> tuple[np.ndarray, np.ndarray]:
    """``(tan_edges, lut)`` for ``n_sectors`` azimuth sectors (multiple of 4).

    ``tan_edges[k] = tan(k * 2*pi / n_sectors)`` for ``k = 0 .. m`` with ``m =
    n_sectors / 4`` (``tan_edges[m] = inf``).  ``lut[q]`` is the number of
    ``k in 1 .. m-1`` with ``tan_edges[k] <= q / LUT_SIZE``: a starting guess
    for the table search.  The arrays are read-only and shared.
    """
    n = int(n_sectors)
    if n < 4 or n % 4:
        raise ValueError(f"n_sectors must be a positive multiple of 4, got {n_sectors}")
    if 2.0 * np.pi / n <= 2.0 / LUT_SIZE:
        raise ValueError(f"n_sectors={n} is too fine for the lookup table")
    m = n // 4
    delta = 2.0 * np.pi / n
    tan_edges = np.tan(np.arange(m + 1, dtype=np.float64) * delta)
    tan_edges[0] = 0.0
    tan_edges[m] = np.inf
    q = np.arange(LUT_SIZE + 1, dtype=np.float64) / LUT_SIZE
    lut = np.searchsorted(tan_edges[1:m], q, side="right").astype(np.int64)
    tan_edges.setflags(write=False)
    lut.setflags(write=False)
    return tan_edges, lut


@njit(cache=True)
def sector_of(x, y, m, tan_edges, lut):
    """Azimuth sector of the planar vector ``(x, y)``; ``m`` sectors per quadrant.

    Inside a quadrant, with ``t = b / a <= 1`` the sector is the number of
    ``k in 1..m-1`` with ``tan_edges[k] <= t``; with ``t = a / b < 1`` it is ``m
    - 1`` minus the number with ``tan_edges[k] < t``.  ``LUT_SIZE`` is a power of
    two, so ``idx / LUT_SIZE <= t`` exactly, and the edges lie more than
    ``1 / LUT_SIZE`` apart: the table guess is off by at most one edge.
    """
    if x > 0.0 and y >= 0.0:
        a = x
        b = y
        q = 0
    elif x <= 0.0 and y > 0.0:
        a = y
        b = -x
        q = 1
    elif x < 0.0 and y <= 0.0:
        a = -x
        b = -y
        q = 2
    elif x >= 0.0 and y < 0.0:
        a = -y
        b = x
        q = 3
    else:  # the centre itself (or NaN)
        return 0
    if b <= a:
        t = b / a
        c = lut[int(t * LUT_SIZE)]
        if tan_edges[c + 1] <= t:
            c += 1
        s = c
    else:
        t = a / b
        c = lut[int(t * LUT_SIZE)]
        # (branch-free: a short-circuit `and` here made the kernel 5x slower)
        c += np.int64(tan_edges[c + 1] < t)
        c -= np.int64(tan_edges[c] >= t) * np.int64(c >= 1)
        s = (m - 1) - c
    return q * m + s


@njit(cache=True)
def sectors_kernel(xy, cx, cy, n_sectors, tan_edges, lut):
    """Sector of every row of ``xy`` (``(N, >=2)``) seen from ``(cx, cy)``."""
    n = xy.shape[0]
    m = n_sectors // 4
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        out[i] = sector_of(xy[i, 0] - cx, xy[i, 1] - cy, m, tan_edges, lut)
    return out


@njit(cache=True)
def radial_ground_kernel(
    points,
    keep,
    pf,
    do_prefilter,
    label,
    cx,
    cy,
    n_sectors,
    ring_m,
    max_range_m,
    z0,
    max_step,
    max_spread,
    max_slope,
    point_tol,
    tan_edges,
    lut,
):
    """Radial ground segmentation (see module docstring).

    ``points``: ``(N, >=3)`` ego-frame points (any float dtype); ``keep``:
    ``(N,)`` bool, points to use (others are never ground).  With
    ``do_prefilter`` the pre-filter ``pf`` (see
    :func:`ogmkit.kernels.prefilter.prefilter_kernel`) runs in the same pass and
    *writes* ``keep``.  Returns ``(ground (N,) bool, ground_height (n_rings,
    n_sectors) float32, NaN where no ground, pre-filter counts (5,), cell (N,)
    int32, ceiling (n_cells,) float32)``: point ``i`` is ground iff ``cell[i] >=
    0`` and its height (float32) is at most ``ceiling[cell[i]]``.  Without
    ``label`` that last pass is left to the caller (``ground`` is all False):
    :func:`ogmkit.kernels.raycast.ism_state_kernel` does it in its own pass.
    """
    n = points.shape[0]
    m = n_sectors // 4
    n_rings = int(np.ceil(max_range_m / ring_m))
    if n_rings < 1:
        n_rings = 1
    n_cells = n_rings * n_sectors
    zmin = np.full(n_cells, np.inf, dtype=np.float32)
    zmax = np.full(n_cells, -np.inf, dtype=np.float32)
    cell = np.empty(n, dtype=np.int32)
    inv_ring = 1.0 / ring_m
    r2max = max_range_m * max_range_m

    # ---- pass 1: (pre-filter,) bin points, per-cell min / max height
    counts = np.zeros(5, dtype=np.int64)
    for i in range(n):
        cell[i] = -1
        if do_prefilter:
            code = prefilter_code(points[i, 0], points[i, 1], points[i, 2], pf)
            counts[code] += 1
            keep[i] = code == 0
        if not keep[i]:
            continue
        dx = points[i, 0] - cx
        dy = points[i, 1] - cy
        z = points[i, 2]
        r2 = dx * dx + dy * dy
        if not (r2 < r2max) or not (np.abs(z) < np.inf):  # also rejects NaN / inf
            continue
        ring = int(np.sqrt(r2) * inv_ring)
        if ring >= n_rings:
            continue
        c = ring * n_sectors + sector_of(dx, dy, m, tan_edges, lut)
        cell[i] = c
        zf = np.float32(z)
        zmin[c] = min(zmin[c], zf)
        zmax[c] = max(zmax[c], zf)

    # ---- pass 2: grow outwards ring by ring (branch-free per cell; an empty
    # cell has z_min = inf and is never accepted)
    ceiling = np.empty(n_cells, dtype=np.float32)
    ground_h = np.empty(n_cells, dtype=np.float32)
    # references of the previous ring, padded by one sector on each side for the wrap
    ref_h = np.full(n_sectors + 2, z0, dtype=np.float64)
    ref_r = np.zeros(n_sectors + 2, dtype=np.float64)
    new_h = np.empty(n_sectors + 2, dtype=np.float64)
    new_r = np.empty(n_sectors + 2, dtype=np.float64)
    neg_inf = np.float32(-np.inf)
    nan32 = np.float32(np.nan)
    for ring in range(n_rings):
        rc = (ring + 0.5) * ring_m
        base = ring * n_sectors
        for j in range(n_sectors):
            # inner neighbours j-1, j, j+1 live at j, j+1, j+2 of the padded arrays
            h = ref_h[j + 1]
            r = ref_r[j + 1]
            hm = ref_h[j]
            rm = ref_r[j]
            hp = ref_h[j + 2]
            rp = ref_r[j + 2]
            take = rm > r
            h = hm if take else h
            r = rm if take else r
            take = rp > r
            h = hp if take else h
            r = rp if take else r
            c = base + j
            lo = zmin[c]
            hi = zmax[c]
            acc = lo <= h + (max_step + max_slope * (rc - r))
            flat = hi - lo <= max_spread
            ceil = hi if flat else np.float32(lo + point_tol)
            ceiling[c] = ceil if acc else neg_inf
            ground_h[c] = lo if acc else nan32
            new_h[j + 1] = lo if acc else h
            new_r[j + 1] = rc if acc else r
        new_h[0] = new_h[n_sectors]
        new_r[0] = new_r[n_sectors]
        new_h[n_sectors + 1] = new_h[1]
        new_r[n_sectors + 1] = new_r[1]
        ref_h, new_h = new_h, ref_h
        ref_r, new_r = new_r, ref_r

    # ---- pass 3: label points
    ground = np.zeros(n, dtype=np.bool_)
    if label:
        for i in range(n):
            c = cell[i]
            if c >= 0 and np.float32(points[i, 2]) <= ceiling[c]:
                ground[i] = True
    return ground, ground_h.reshape((n_rings, n_sectors)), counts, cell, ceiling
