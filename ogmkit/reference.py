"""Plain NumPy references of every kernel in :mod:`ogmkit.kernels`.

Slow and written to be obviously right; the tests compare the kernels with them.
They share only the *definitions* with the kernels (the grid convention, the
azimuth table of :func:`ogmkit.kernels.ground.sector_tables`, the parameters),
not the algorithms:

* sectors: ``np.searchsorted`` in the tangent table instead of a guided scan;
* radial ground: ``np.minimum.at`` binning and a ring loop vectorised over sectors;
* ray traversal: every crossing of a grid line along each ray is computed,
  the crossings are sorted, and each piece between two crossings is assigned to
  the cell holding its midpoint -- the definition of "the cells the segment
  passes through" -- instead of walking row spans;
* warp: :func:`scipy.ndimage.map_coordinates` (``order=1``, ``grid-constant``).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ogmkit.grid import GridSpec
from ogmkit.kernels.ground import sector_tables

__all__ = [
    "sectors",
    "prefilter",
    "radial_ground",
    "ism_counts",
    "azimuth_counts",
    "ds_update",
    "logodds_update",
    "pignistic",
    "warp_bilinear",
]


# --------------------------------------------------------------------- polar
def sectors(dx: np.ndarray, dy: np.ndarray, n_sectors: int) -> np.ndarray:
    """Azimuth sector of each planar vector ``(dx, dy)`` (ccw from +x)."""
    dx = np.asarray(dx, dtype=np.float64)
    dy = np.asarray(dy, dtype=np.float64)
    m = n_sectors // 4
    tan_edges, _ = sector_tables(n_sectors)
    inner = tan_edges[1:m]
    q0 = (dx > 0) & (dy >= 0)
    q1 = (dx <= 0) & (dy > 0)
    q2 = (dx < 0) & (dy <= 0)
    q3 = (dx >= 0) & (dy < 0)
    quad = np.select([q0, q1, q2, q3], [0, 1, 2, 3], default=-1)
    a = np.select([q0, q1, q2, q3], [dx, dy, -dx, -dy], default=1.0)
    b = np.select([q0, q1, q2, q3], [dy, -dx, -dy, dx], default=0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        low = b <= a
        s_low = np.searchsorted(inner, np.where(low, b / a, 0.0), side="right")
        s_high = (m - 1) - np.searchsorted(inner, np.where(low, 0.5, a / b), side="left")
    s = np.where(low, s_low, s_high)
    out = quad * m + s
    out[quad < 0] = 0
    return out.astype(np.int64)


# ---------------------------------------------------------------- prefilter
def prefilter(points, ego_box=None, z_range=None, max_range=None, centre=(0.0, 0.0)):
    """Reference of :func:`ogmkit.kernels.prefilter.prefilter_kernel`."""
    p = np.asarray(points)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    left = finite.copy()
    n_ego = n_z = n_r = 0
    if ego_box is not None:
        ex0, ex1, ey0, ey1 = ego_box
        with np.errstate(invalid="ignore"):
            ego = (x >= ex0) & (x <= ex1) & (y >= ey0) & (y <= ey1) & left
        n_ego = int(ego.sum())
        left &= ~ego
    if z_range is not None:
        with np.errstate(invalid="ignore"):
            bad = ((z < z_range[0]) | (z > z_range[1])) & left
        n_z = int(bad.sum())
        left &= ~bad
    if max_range is not None:
        with np.errstate(invalid="ignore"):
            far = ((x - centre[0]) ** 2 + (y - centre[1]) ** 2 > max_range**2) & left
        n_r = int(far.sum())
        left &= ~far
    return left, int((~finite).sum()), n_ego, n_z, n_r


# ------------------------------------------------------------- radial ground
def radial_ground(
    points,
    keep,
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
):
    """Reference of :func:`ogmkit.kernels.ground.radial_ground_kernel`."""
    p = np.asarray(points)
    n = p.shape[0]
    dx = p[:, 0].astype(np.float64) - cx
    dy = p[:, 1].astype(np.float64) - cy
    z64 = p[:, 2].astype(np.float64)
    z32 = p[:, 2].astype(np.float32)
    n_rings = max(int(np.ceil(max_range_m / ring_m)), 1)
    r2 = dx * dx + dy * dy
    with np.errstate(invalid="ignore"):
        valid = np.asarray(keep, dtype=bool) & (r2 < max_range_m * max_range_m) & np.isfinite(z64)
    ring = np.zeros(n, dtype=np.int64)
    ring[valid] = np.floor(np.sqrt(r2[valid]) * (1.0 / ring_m)).astype(np.int64)
    valid &= ring < n_rings
    cell = np.full(n, -1, dtype=np.int64)
    cell[valid] = ring[valid] * n_sectors + sectors(dx[valid], dy[valid], n_sectors)

    zmin = np.full(n_rings * n_sectors, np.inf, dtype=np.float32)
    zmax = np.full(n_rings * n_sectors, -np.inf, dtype=np.float32)
    np.minimum.at(zmin, cell[valid], z32[valid])
    np.maximum.at(zmax, cell[valid], z32[valid])
    zmin = zmin.reshape(n_rings, n_sectors)
    zmax = zmax.reshape(n_rings, n_sectors)

    ceiling = np.full((n_rings, n_sectors), -np.inf, dtype=np.float32)
    ground_h = np.full((n_rings, n_sectors), np.nan, dtype=np.float32)
    ref_h = np.full(n_sectors, float(z0))
    ref_r = np.zeros(n_sectors)
    for i in range(n_rings):
        rc = (i + 0.5) * ring_m
        # inner neighbours j-1 and j+1 (circular); own sector wins ties, then j-1
        h_m, r_m = np.roll(ref_h, 1), np.roll(ref_r, 1)
        h_p, r_p = np.roll(ref_h, -1), np.roll(ref_r, -1)
        take_m = r_m > ref_r
        h = np.where(take_m, h_m, ref_h)
        r = np.where(take_m, r_m, ref_r)
        take_p = r_p > r
        h = np.where(take_p, h_p, h)
        r = np.where(take_p, r_p, r)
        lo = zmin[i]
        hi = zmax[i]
        nonempty = lo != np.inf
        tol = max_step + max_slope * (rc - r)
        acc = nonempty & (lo.astype(np.float64) <= h + tol)
        with np.errstate(invalid="ignore"):
            flat = (hi - lo) <= max_spread
        ceil_i = np.where(flat, hi, (lo.astype(np.float64) + point_tol).astype(np.float32))
        ceiling[i] = np.where(acc, ceil_i, np.float32(-np.inf))
        ground_h[i] = np.where(acc, lo, np.float32(np.nan))
        ref_h = np.where(acc, lo.astype(np.float64), h)
        ref_r = np.where(acc, rc, r)

    ground = np.zeros(n, dtype=bool)
    flat_ceiling = ceiling.reshape(-1)
    ground[valid] = z32[valid] <= flat_ceiling[cell[valid]]
    return ground, ground_h


# ------------------------------------------------------------------------ ISM
def _ray_cells(u0, v0, u1, v1, t_end, H, W):
    """Cells (flat indices) and ray ids of the pieces of a batch of rays.

    Rays run from ``(u0, v0)`` to ``(u0, v0) + t_end * (du, dv)`` in corner
    coordinates.  Returns ``(ray, flat_cell)`` for every piece between two
    consecutive grid-line crossings (zero-length pieces dropped).
    """
    du = u1 - u0
    dv = v1 - v0
    nr = du.shape[0]
    ku = np.arange(H + 1, dtype=np.float64)
    kv = np.arange(W + 1, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        tu = (ku[None, :] - u0) / du[:, None]
        tv = (kv[None, :] - v0) / dv[:, None]
    te = t_end[:, None]
    tu = np.where((tu > 0) & (tu < te), tu, np.inf)
    tv = np.where((tv > 0) & (tv < te), tv, np.inf)
    t = np.concatenate([np.zeros((nr, 1)), tu, tv, te], axis=1)
    t.sort(axis=1)
    a = t[:, :-1]
    b = t[:, 1:]
    piece = np.isfinite(b) & (b > a)
    with np.errstate(invalid="ignore"):  # inf * 0 on the unused (masked) slots
        mid = 0.5 * (a + b)
        rr = np.floor(u0 + mid * du[:, None])
        cc = np.floor(v0 + mid * dv[:, None])
    ray = np.broadcast_to(np.arange(nr)[:, None], piece.shape)[piece]
    rr = rr[piece].astype(np.int64)
    cc = cc[piece].astype(np.int64)
    return ray, rr * W + cc


def ism_counts(points, keep, ground, grid: GridSpec, origin_xy, batch: int = 2048):
    """Reference of the inverse sensor model: ``(hits, passes)`` int64 ``(H, W)``.

    Per ray: the cells the segment passes through (clipped to the grid) get a
    pass, except the cell of an in-grid non-ground return, which gets a hit.
    """
    H, W = grid.shape
    res = grid.resolution_m
    p = np.asarray(points)
    u0 = (grid.x_max - float(origin_xy[0])) / res
    v0 = (grid.y_max - float(origin_xy[1])) / res
    if not (0.0 <= u0 < H and 0.0 <= v0 < W):
        raise ValueError("the sensor origin must lie inside the grid")
    u1 = (grid.x_max - p[:, 0].astype(np.float64)) / res
    v1 = (grid.y_max - p[:, 1].astype(np.float64)) / res
    sel = np.asarray(keep, dtype=bool) & np.isfinite(u1) & np.isfinite(v1)
    u1, v1 = u1[sel], v1[sel]
    hit = ~np.asarray(ground, dtype=bool)[sel]
    du, dv = u1 - u0, v1 - v0
    inside = (u1 >= 0) & (u1 < H) & (v1 >= 0) & (v1 < W)
    # parameter where the ray leaves the box [0, H] x [0, W]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(du > 0, (H - u0) / du, np.where(du < 0, -u0 / du, np.inf))
        ty = np.where(dv > 0, (W - v0) / dv, np.where(dv < 0, -v0 / dv, np.inf))
    t_end = np.where(inside, 1.0, np.minimum(np.minimum(tx, ty), 1.0))
    end_cell = np.floor(u1).astype(np.int64) * W + np.floor(v1).astype(np.int64)

    hits = np.zeros(H * W, dtype=np.int64)
    passes = np.zeros(H * W, dtype=np.int64)
    for s in range(0, u1.shape[0], batch):
        e = s + batch
        ray, cells = _ray_cells(u0, v0, u1[s:e], v1[s:e], t_end[s:e], H, W)
        # the cell of an in-grid return always belongs to its ray (it matters
        # only when the return lies exactly on a grid line)
        ins = np.flatnonzero(inside[s:e])
        ray = np.concatenate([ray, ins])
        cells = np.concatenate([cells, end_cell[s:e][ins]])
        key = np.unique(ray * (H * W) + cells)
        ray, cells = key // (H * W), key % (H * W)
        ends = (inside & hit)[s:e]
        is_hit_end = ends[ray] & (cells == end_cell[s:e][ray])
        passes += np.bincount(cells[~is_hit_end], minlength=H * W)
        hits += np.bincount(end_cell[s:e][ends], minlength=H * W)
    return hits.reshape(H, W), passes.reshape(H, W)


def azimuth_counts(points, valid, origin_xy, n_bins):
    """Number of returns per azimuth bin around ``origin_xy``."""
    p = np.asarray(points)
    v = np.asarray(valid, dtype=bool)
    dx = p[v, 0].astype(np.float64) - origin_xy[0]
    dy = p[v, 1].astype(np.float64) - origin_xy[1]
    return np.bincount(sectors(dx, dy, n_bins), minlength=n_bins)


# --------------------------------------------------------------------- fusion
def _measurement(hits, passes):
    occ = np.asarray(hits) > 0
    free = ~occ & (np.asarray(passes) > 0)
    return occ, free


def ds_update(m_occ, m_free, hits, passes, p_occ, p_free, ageing):
    """Reference Dempster-Shafer update; returns new ``(m_occ, m_free)``."""
    occ, free = _measurement(hits, passes)
    mo = ageing * np.asarray(m_occ, dtype=np.float64)
    mf = ageing * np.asarray(m_free, dtype=np.float64)
    mu = 1.0 - mo - mf
    zo = np.where(occ, p_occ, 0.0)
    zf = np.where(free, p_free, 0.0)
    zu = 1.0 - zo - zf
    conflict = mo * zf + mf * zo
    new_o = (mo * zo + mo * zu + mu * zo) / (1.0 - conflict)
    new_f = (mf * zf + mf * zu + mu * zf) / (1.0 - conflict)
    return new_o, new_f


def logodds_update(logodds, hits, passes, l_occ, l_free, l_min, l_max, decay=1.0):
    """Reference log-odds update; returns the new log-odds."""
    occ, free = _measurement(hits, passes)
    val = decay * np.asarray(logodds, dtype=np.float64) + np.where(occ, l_occ, np.where(free, l_free, 0.0))
    return np.clip(val, l_min, l_max)


def pignistic(m_occ, m_free):
    return 0.5 * np.asarray(m_occ) + 0.5 * (1.0 - np.asarray(m_free))


def warp_bilinear(src, src_from_dst, fill=0.0, out_shape=None):
    """Reference of :func:`ogmkit.kernels.fusion.warp_bilinear_kernel` via scipy."""
    src = np.asarray(src, dtype=np.float64)
    C, H, W = src.shape
    Ho, Wo = out_shape if out_shape is not None else (H, W)
    rr, cc = np.meshgrid(np.arange(Ho, dtype=np.float64), np.arange(Wo, dtype=np.float64), indexing="ij")
    m = np.asarray(src_from_dst, dtype=np.float64)
    sr = m[0, 0] * rr + m[0, 1] * cc + m[0, 2]
    sc = m[1, 0] * rr + m[1, 1] * cc + m[1, 2]
    out = np.empty((C, Ho, Wo))
    for k in range(C):
        out[k] = ndimage.map_coordinates(src[k], [sr, sc], order=1, mode="grid-constant", cval=fill)
    return out
