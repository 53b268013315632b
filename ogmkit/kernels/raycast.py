"""Numba kernels of the pre-filter and the 2D inverse sensor model.

Coordinates are the grid's *corner* coordinates (see :mod:`ogmkit.grid`):
``u = (x_max - x) / res`` (rows), ``v = (y_max - y) / res`` (cols); the grid is
``[0, H) x [0, W)`` and a point lies in cell ``(floor(u), floor(v))``.

Traversal
---------
Each ray runs from the sensor origin ``(u0, v0)`` (inside the grid) to its
return ``(u1, v1)``; a ray whose return lies outside the grid is clipped where
it leaves the box ``[0, H] x [0, W]``.  The cells visited are those of
Amanatides & Woo's traversal: every cell whose interior the segment crosses,
plus the return's own cell.  The kernel steps along the ray's *major* axis
(rows when ``|du| >= |dv|``, else columns): inside one line ``[k, k+1)`` of
that axis the segment covers one or two cells, the one where it enters the
line and the one where it leaves it, found from the line equation at the
line's edge (computed directly, not accumulated).  Both get an increment
without a branch (the second adds 0 when they coincide); rays stepped by rows
count into a row-major counter and rays stepped by columns into a transposed
one, so consecutive cells of a line are adjacent in memory; the two are summed
at the end.

Ties (measure zero, but the nuScenes sensor sits exactly on the middle column
line of a centred grid): a ray starting on a grid line belongs to the cell it
moves into; a ray through a lattice corner also counts one side cell, as
Amanatides-Woo does (the crossing-sort reference in :mod:`ogmkit.reference`
counts only the diagonal cells there).

Counting rule (per ray): every visited cell gets a *pass*, except the cell of
a return inside the grid that is not ground, which gets a *hit* instead.
Ground returns thus mark free up to and including their cell.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ogmkit.kernels.ground import sector_of


@njit(cache=True)
def prefilter_kernel(
    points,
    use_ego,
    ex0,
    ex1,
    ey0,
    ey1,
    use_z,
    z_lo,
    z_hi,
    use_range,
    max_range,
    cx,
    cy,
):
    """Keep-mask of a sweep and the counts of what each filter removed.

    Returns ``(keep, n_nonfinite, n_ego, n_height, n_range)``; filters apply in
    that order and each count holds only the points the earlier filters kept.
    """
    n = points.shape[0]
    keep = np.zeros(n, dtype=np.bool_)
    n_bad = 0
    n_ego = 0
    n_z = 0
    n_r = 0
    r2max = max_range * max_range
    for i in range(n):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            n_bad += 1
            continue
        if use_ego and x >= ex0 and x <= ex1 and y >= ey0 and y <= ey1:
            n_ego += 1
            continue
        if use_z and (z < z_lo or z > z_hi):
            n_z += 1
            continue
        if use_range:
            dx = x - cx
            dy = y - cy
            if dx * dx + dy * dy > r2max:
                n_r += 1
                continue
        keep[i] = True
    return keep, n_bad, n_ego, n_z, n_r


@njit(cache=True)
def ism_kernel(points, keep, ground, x_max, y_max, res, ox, oy, hits, pass_rows, pass_cols):
    """Accumulate hit / pass counts of one sweep.

    ``points`` ``(N, >=2)`` ego frame; ``keep``/``ground`` ``(N,)`` bool;
    ``(ox, oy)`` sensor origin in the ego frame (inside the grid).  Counters
    are incremented in place: ``hits`` ``(H, W)``; ``pass_rows`` ``(H, W + 2)``
    for rays stepped row by row and ``pass_cols`` ``(W, H + 2)`` for rays
    stepped column by column; passes are ``pass_rows[:, :W] + pass_cols[:,
    :H].T`` (the two spare columns are scratch).  Returns the number of rays
    traced.

    Each ray is stepped along its major axis ``a`` (rows when ``|du| >=
    |dv|``, else columns), so it covers one or two cells of each line ``a in
    [k, k+1)``: the cell where it enters the line and the one where it leaves
    it.  Both get ``+1`` / ``+(different)`` without a branch; the spare cells
    at the end of each line absorb the ``+0`` and rounding at the far border.
    A start exactly on a grid line belongs to the cell the ray moves into.
    """
    H = hits.shape[0]
    W = hits.shape[1]
    sr = pass_rows.shape[1]
    sc = pass_cols.shape[1]
    fr = pass_rows.reshape(-1)
    fc = pass_cols.reshape(-1)
    u0 = (x_max - ox) / res
    v0 = (y_max - oy) / res
    n_pts = points.shape[0]
    n_rays = 0
    for i in range(n_pts):
        if not keep[i]:
            continue
        u1 = (x_max - points[i, 0]) / res
        v1 = (y_max - points[i, 1]) / res
        if not (np.isfinite(u1) and np.isfinite(v1)):
            continue
        n_rays += 1
        du = u1 - u0
        dv = v1 - v0
        inside = u1 >= 0.0 and u1 < H and v1 >= 0.0 and v1 < W
        if inside:
            ue = u1
            ve = v1
        else:  # clip where the ray leaves the box [0, H] x [0, W]
            t = 1.0
            if du > 0.0:
                t = min(t, (H - u0) / du)
            elif du < 0.0:
                t = min(t, -u0 / du)
            if dv > 0.0:
                t = min(t, (W - v0) / dv)
            elif dv < 0.0:
                t = min(t, -v0 / dv)
            ue = u0 + t * du
            ve = v0 + t * dv
        rows = abs(du) >= abs(dv)
        if rows:
            a0 = u0
            b0 = v0
            a_end = ue
            b_end = ve
            na = H
            nb = W
            flat = fr
            stride = sr
        else:
            a0 = v0
            b0 = u0
            a_end = ve
            b_end = ue
            na = W
            nb = H
            flat = fc
            stride = sc
        ia0 = int(np.floor(a0))
        j = int(np.floor(b0))
        ia_end = min(max(int(np.floor(a_end)), 0), na - 1)
        jb_end = min(max(int(np.floor(b_end)), 0), nb - 1)
        if a_end < a0 and a0 == ia0 and ia0 > 0:
            ia0 -= 1
        if b_end < b0 and b0 == j and j > 0:
            j -= 1
        if ia_end != ia0:
            slope = (b_end - b0) / (a_end - a0)
            if ia_end > ia0:
                n = ia_end - ia0
                pstep = stride
                base = b0 + ((ia0 + 1) - a0) * slope
                step = slope
            else:
                n = ia0 - ia_end
                pstep = -stride
                base = b0 + (ia0 - a0) * slope
                step = -slope
            pos = ia0 * stride
            # b stays in [0, nb] up to rounding, where int() (towards 0) is floor
            if step >= 0.0:
                for k in range(n):
                    jn = int(base + k * step)
                    idx = np.uint64(pos + j)
                    flat[idx] += 1
                    flat[idx + np.uint64(1)] += j != jn
                    j = jn
                    pos += pstep
            else:
                for k in range(n):
                    jn = int(base + k * step)
                    idx = np.uint64(pos + jn)
                    flat[idx] += 1
                    flat[idx + np.uint64(1)] += j != jn
                    j = jn
                    pos += pstep
        lo = min(j, jb_end)
        idx = np.uint64(ia_end * stride + lo)
        flat[idx] += 1
        flat[idx + np.uint64(1)] += j != jb_end
        # an in-grid non-ground return trades its cell's pass for a hit
        if inside and not ground[i]:
            flat[np.uint64(ia_end * stride + jb_end)] -= 1
            if rows:
                hits[ia_end, jb_end] += 1
            else:
                hits[jb_end, ia_end] += 1
    return n_rays


@njit(cache=True)
def azimuth_occupancy_kernel(points, valid, ox, oy, n_bins, tan_edges, lut):
    """Number of returns in each of ``n_bins`` azimuth bins around ``(ox, oy)``."""
    m = n_bins // 4
    counts = np.zeros(n_bins, dtype=np.int64)
    for i in range(points.shape[0]):
        if valid[i]:
            counts[sector_of(points[i, 0] - ox, points[i, 1] - oy, m, tan_edges, lut)] += 1
    return counts
