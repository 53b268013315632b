"""Numba kernels of the 2D inverse sensor model.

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


@njit(cache=True, inline="always")
def _ray_lines(u0, v0, u1, v1, H, W):
    """The line-by-line description of one ray (scalars only) shared by the traversals.

    The ray runs from ``(u0, v0)`` to ``(u1, v1)``, clipped where it leaves ``[0, H] x [0, W]``.
    Returns ``(inside, rows, ia0, j, ia_end, jb_end, n, forward, base, step, slope)``: whether the
    return lies in the grid; whether the major axis is the rows; the start line and minor index
    (ties resolved towards the direction of travel), the end line and minor index; the number of
    whole lines before the end line, their direction, and the minor coordinate at the far edge of
    line ``k`` (``base + k * step``); ``slope`` = d minor / d major.
    """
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
        a0, b0, a_end, b_end, na, nb = u0, v0, ue, ve, H, W
    else:
        a0, b0, a_end, b_end, na, nb = v0, u0, ve, ue, W, H
    ia0 = int(np.floor(a0))
    j = int(np.floor(b0))
    ia_end = min(max(int(np.floor(a_end)), 0), na - 1)
    jb_end = min(max(int(np.floor(b_end)), 0), nb - 1)
    if a_end < a0 and a0 == ia0 and ia0 > 0:
        ia0 -= 1
    if b_end < b0 and b0 == j and j > 0:
        j -= 1
    n = 0
    forward = True
    base = 0.0
    step = 0.0
    slope = 0.0
    if ia_end != ia0:
        slope = (b_end - b0) / (a_end - a0)
        if ia_end > ia0:
            n = ia_end - ia0
            base = b0 + ((ia0 + 1) - a0) * slope
            step = slope
        else:
            n = ia0 - ia_end
            forward = False
            base = b0 + (ia0 - a0) * slope
            step = -slope
    return inside, rows, ia0, j, ia_end, jb_end, n, forward, base, step, slope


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
        inside, rows, ia0, j, ia_end, jb_end, n, forward, base, step, _ = _ray_lines(u0, v0, u1, v1, H, W)
        flat = fr if rows else fc
        stride = sr if rows else sc
        if n > 0:
            pstep = stride if forward else -stride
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


# ---------------------------------------------------------------------------
# State-only inverse sensor model: exact occupied / free / unknown, less work
# ---------------------------------------------------------------------------
#
# The fusion needs only each cell's *state* (hit > 0; else pass > 0; else
# unknown), not the counts.  Near the sensor every cell is crossed by dozens
# of rays, so most of the full traversal's cell steps re-mark cells that are
# certainly free.  ``ism_state_kernel`` proves that cheaply and skips them,
# without changing any cell's state:
#
# 1. *Rays and hits.*  One pass over the points bins every traced ray by
#    direction (``n_bins`` uniform bins of the "diamond" pseudo-angle of
#    ``(du, dv)`` in grid coordinates, a monotonic function of the angle that
#    costs one division; see :func:`pseudo_angle`), keeps each bin's longest
#    ray, and counts the hits (exact: a hit needs no traversal).
# 2. *Resolved cells.*  A cell is *certified free* when some bin lies
#    entirely inside the cell's open pseudo-angle interval seen from the
#    sensor and that bin's longest ray is longer than the distance to the
#    cell's farthest corner: that ray then crosses the cell's interior and
#    leaves it, so the full traversal passes it.  A cell with a hit is
#    occupied whatever its passes.  Both are *resolved*.
# 3. *Safe radius.*  ``R[b]`` is the smallest distance from the sensor to an
#    unresolved cell whose closed pseudo-angle interval meets bin ``b``.
# 4. *Skip.*  Every cell a ray touches holds a point of the segment, so a ray
#    of bin ``b`` shorter than ``R[b]`` touches only resolved cells and is not
#    walked at all.  A longer ray is stepped line by line along its major
#    axis; in iteration ``k`` the cells it touches lie within ``(k + 1) *
#    sqrt(1 + slope^2)`` of the sensor, so the iterations inside ``R[b]`` are
#    skipped (the column at any line is computed directly, so the walk resumes
#    past them).  On a real nuScenes sweep 340 of 21,844 rays are walked, for
#    1,646 cell steps instead of 785,065.
# 5. *Origin cells* (nearer than ``NEAR`` to the sensor, where angles are
#    ill-conditioned) are never certified; rays are walked from their start
#    (taken in a scattered order, since sweeps come sorted by azimuth) until
#    each origin cell is passed, as only a ray's first two iterations can
#    touch them.
#
# The result: ``hits`` exact; ``passed`` is 1 exactly on the cells a ray
# passes, on every cell without a hit (a hit cell may read 1 without a pass:
# it is occupied either way).  Pseudo-angles carry a margin of ``STATE_EPS``
# and distances a relative 1e-12 (in the safe direction for each test), far
# above rounding.  Tests compare the states with the full traversal on random
# and LiDAR-like sweeps (``tests/test_ism.py``).

STATE_EPS = 1e-9
#: cells nearer than this (in cells) to the sensor are "origin cells": never certified
NEAR = 0.01


@njit(cache=True)
def pseudo_angle(du, dv):
    """Diamond pseudo-angle of ``(du, dv)`` in ``[0, 4)``: 0 along +u, 1 along +v, ...

    Monotonic in the counter-clockwise angle from +u towards +v, continuous
    except at 4 = 0; ``(0, 0)`` gives 0.
    """
    if dv >= 0.0:
        if du >= 0.0:
            s = du + dv
            return dv / s if s > 0.0 else 0.0
        return 1.0 - du / (dv - du)
    if du < 0.0:
        return 2.0 - dv / (-du - dv)
    return 3.0 + du / (du - dv)


@njit(cache=True)
def _pass_state_cells(H, W, u0, v0, n_bins, eps):
    """Per-cell tables of the state kernel (depend on the grid and the sensor only).

    Returns ``(in_lo, in_n, far2, dmin, ov_lo, ov_n)``: the first of the
    ``in_n`` bins lying inside the cell's open pseudo-angle interval (mod
    ``n_bins``), the squared distance to its farthest corner, the distance to
    its nearest point, and the first of the ``ov_n`` bins meeting its closed
    interval.  Origin cells (nearer than ``NEAR`` to the sensor) get ``in_n =
    ov_n = 0`` and ``dmin = -1`` (never certified, never bounding a radius).
    """
    n = H * W
    in_lo = np.zeros(n, np.int32)
    in_n = np.zeros(n, np.int32)
    far2 = np.zeros(n, np.float64)
    dmin = np.full(n, -1.0)
    ov_lo = np.zeros(n, np.int32)
    ov_n = np.zeros(n, np.int32)
    scale = n_bins / 4.0
    for r in range(H):
        for c in range(W):
            i = r * W + c
            ddu = max(r - u0, 0.0, u0 - (r + 1.0))
            ddv = max(c - v0, 0.0, v0 - (c + 1.0))
            d = np.sqrt(ddu * ddu + ddv * ddv)
            fu = max(abs(r - u0), abs(r + 1.0 - u0))
            fv = max(abs(c - v0), abs(c + 1.0 - v0))
            far2[i] = fu * fu + fv * fv
            if d <= NEAR:
                continue
            dmin[i] = d
            pc = pseudo_angle(r + 0.5 - u0, c + 0.5 - v0)
            lo = np.inf
            hi = -np.inf
            for k in range(4):
                dp = pseudo_angle(r + (k & 1) - u0, c + (k >> 1) - v0) - pc
                if dp > 2.0:
                    dp -= 4.0
                elif dp < -2.0:
                    dp += 4.0
                lo = min(lo, dp)
                hi = max(hi, dp)
            lo += pc
            hi += pc
            b0 = int(np.ceil((lo + eps) * scale))
            b1 = int(np.floor((hi - eps) * scale)) - 1
            if b1 >= b0:
                in_lo[i] = b0 % n_bins
                in_n[i] = b1 - b0 + 1
            o0 = int(np.floor((lo - eps) * scale))
            o1 = int(np.floor((hi + eps) * scale))
            ov_lo[i] = o0 % n_bins
            ov_n[i] = min(o1 - o0 + 1, n_bins)
    return in_lo, in_n, far2, dmin, ov_lo, ov_n


@njit(cache=True, inline="always")
def _mark(flat, pos, pstep, ms, j, base, step, k0, k1):
    """Iterations ``k0 .. k1 - 1`` of a major-axis walk over the padded ``passed`` grid (flat):
    line ``k`` starts at ``pos + k * pstep``, the minor index moves by ``ms``; marks the (one or
    two) cells of each line as in :func:`ism_kernel`. Returns ``(j, pos)``."""
    if step >= 0.0:
        for k in range(k0, k1):
            jn = int(base + k * step)
            idx = pos + j * ms
            flat[idx] = 1
            flat[idx + ms] |= np.uint8(j != jn)
            j = jn
            pos += pstep
    else:
        for k in range(k0, k1):
            jn = int(base + k * step)
            idx = pos + jn * ms
            flat[idx] = 1
            flat[idx + ms] |= np.uint8(j != jn)
            j = jn
            pos += pstep
    return j, pos


@njit(cache=True)
def ism_state_kernel(points, keep, ground, label, cell, ceiling, x_max, y_max, res, ox, oy, hits, passed, n_bins,
                     in_lo, in_n, far2, dmin, ov_lo, ov_n):
    """Exact per-cell *state* of one sweep with less traversal (see the notes above).

    Arguments as :func:`ism_kernel`, plus ``label``: when set, ``ground`` is an output (zeros in)
    that this pass fills from the radial segmentation's ``cell`` / ``ceiling`` (see
    :func:`ogmkit.kernels.ground.radial_ground_kernel`; saves that kernel's last pass over the
    points).  ``hits`` ``(H, W)`` int32 (out, exact counts), ``passed``
    ``(H + 2, W + 2)`` uint8 zeros (out: 1 on the cells passed by at least one ray, exact on every
    cell without a hit; the two spare rows / columns are scratch) and the tables of
    :func:`_pass_state_cells`.  Returns ``(rays, cell steps taken)``.
    """
    H = hits.shape[0]
    W = hits.shape[1]
    wp = passed.shape[1]
    pflat = passed.reshape(-1)
    u0 = (x_max - ox) / res
    v0 = (y_max - oy) / res
    n_pts = points.shape[0]
    scale = n_bins / 4.0
    # 1. the traced rays (compacted: point index, squared length, bin), the
    #    longest ray of each bin (doubled for circular ranges), and the hits
    ridx = np.empty(n_pts, np.int32)
    rl2 = np.empty(n_pts, np.float64)
    rbin = np.empty(n_pts, np.int32)
    best = np.zeros(2 * n_bins, np.float64)
    hflat = hits.reshape(-1)
    n_rays = 0
    for i in range(n_pts):
        if not keep[i]:
            continue
        if label:
            c = cell[i]
            gi = c >= 0 and np.float32(points[i, 2]) <= ceiling[c]
            ground[i] = gi
        else:
            gi = ground[i]
        u1 = (x_max - points[i, 0]) / res
        v1 = (y_max - points[i, 1]) / res
        du = u1 - u0
        dv = v1 - v0
        l2 = du * du + dv * dv
        if not l2 < 1e300:  # NaN or inf: not traced
            continue
        b = min(int(pseudo_angle(du, dv) * scale), n_bins - 1)
        ridx[n_rays] = i
        rl2[n_rays] = l2
        rbin[n_rays] = b
        n_rays += 1
        if l2 > best[b]:
            best[b] = l2
        if not gi and u1 >= 0.0 and u1 < H and v1 >= 0.0 and v1 < W:
            hflat[int(u1) * W + int(v1)] += 1
    for b in range(n_bins):
        best[n_bins + b] = best[b]
    # 2. certificates and safe radii
    radius = np.full(n_bins, np.inf)
    for r in range(H):
        for c in range(W):
            ci = r * W + c
            d = dmin[ci]
            if d < 0.0:
                continue
            f2 = far2[ci] * (1.0 + 1e-12) + 1e-12
            b0 = in_lo[ci]
            ok = False
            for b in range(b0, b0 + in_n[ci]):
                if best[b] > f2:
                    ok = True
                    break
            if ok:
                pflat[r * wp + c] = 1
                continue
            if hflat[ci] > 0:  # occupied whatever the passes: needs no proof
                continue
            o0 = ov_lo[ci]
            for b in range(o0, o0 + ov_n[ci]):
                bb = b - n_bins if b >= n_bins else b
                if d < radius[bb]:
                    radius[bb] = d
    # 3. origin cells (at most 4): until each is passed, rays are walked from
    #    their start (only their first two iterations can touch them); rays are
    #    taken in a scattered order (sweeps come sorted by azimuth, and each
    #    origin cell is reached from its own half of the directions)
    near = np.empty(4, np.int64)
    n_near = 0
    for ci in range(H * W):
        if dmin[ci] < 0.0 and n_near < 4:
            near[n_near] = (ci // W) * wp + ci % W
            n_near += 1
    walked = np.zeros(n_rays, np.bool_)
    prime = 7919 if n_rays % 7919 else 7907
    n_steps = 0
    for s in range(n_rays if n_near > 0 else 0):
        q = (s * prime) % n_rays
        walked[q] = True
        i = ridx[q]
        n_steps += _state_walk((x_max - points[i, 0]) / res, (y_max - points[i, 1]) / res,
                               radius[rbin[q]], False, u0, v0, H, W, pflat, wp)
        ok = True
        for t in range(n_near):
            if pflat[near[t]] == 0:
                ok = False
        if ok:
            break
    # 4. the other rays: a ray shorter than its bin's safe radius touches only
    #    resolved cells (every cell it touches holds a point of the segment,
    #    nearer than its end) and is done; the rest are walked past the radius
    radius2 = np.empty(n_bins, np.float64)
    for b in range(n_bins):
        radius2[b] = radius[b] * radius[b] * (1.0 - 1e-12) - 1e-12
    todo = np.empty(n_rays, np.int64)
    n_todo = 0
    for t in range(n_rays):
        todo[n_todo] = t
        n_todo += (rl2[t] >= radius2[rbin[t]]) & (not walked[t])
    for t in range(n_todo):
        r = todo[t]
        i = ridx[r]
        n_steps += _state_walk((x_max - points[i, 0]) / res, (y_max - points[i, 1]) / res,
                               radius[rbin[r]], True, u0, v0, H, W, pflat, wp)
    return n_rays, n_steps


@njit(cache=True, inline="always")
def _state_walk(u1, v1, rb, near_ok, u0, v0, H, W, pflat, wp):
    """Mark the cells of one ray (the traversal of :func:`ism_kernel`) in the padded ``passed``
    grid ``pflat`` (row stride ``wp``), skipping the iterations inside the safe radius ``rb``.

    Iterations ``k < 2`` always run unless ``near_ok`` (the origin cells are passed already).  A
    non-ground return's own cell is marked too: it is a hit, occupied whatever its passes.
    Returns the number of cell steps taken.
    """
    inside, rows, ia0, j, ia_end, jb_end, n, forward, base, step, slope = _ray_lines(u0, v0, u1, v1, H, W)
    # lines are rows (stride wp) with the column as minor index, or columns with the row
    lstride = wp if rows else 1
    ms = 1 if rows else wp
    steps = 0
    if n > 0:
        pstep = lstride if forward else -lstride
        # iterations [k_a, k_b) touch resolved cells only: skipped. In
        # iteration k the segment is within (k + 1) * sqrt(1 + slope^2) of
        # the sensor (k_b is one iteration short of that bound, for margin)
        k_a = 0 if near_ok else (2 if n > 2 else n)
        if rb < 2.0 * (H + W):
            k_b = max(k_a, min(n, int(rb / np.sqrt(1.0 + slope * slope) - 1.0 - 1e-9)))
        else:
            k_b = n
        j, pos = _mark(pflat, ia0 * lstride, pstep, ms, j, base, step, 0, k_a)
        if k_b > k_a:
            j = int(base + (k_b - 1) * step)
            pos += (k_b - k_a) * pstep
        j, pos = _mark(pflat, pos, pstep, ms, j, base, step, k_b, n)
        steps = k_a + n - k_b
    idx = ia_end * lstride + min(j, jb_end) * ms
    pflat[idx] = 1
    pflat[idx + ms] |= np.uint8(j != jb_end)
    return steps + 1
