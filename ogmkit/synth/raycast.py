"""Exact ray casting against the synthetic world (Numba): oriented boxes and a height-field ground.

Used by both simulated sensors (LiDAR and cameras). For speed, boxes are culled per ray by azimuth:
every box is registered in the azimuth bins (seen from the ray origin) that its footprint spans, so a
ray only tests the boxes of its own bin. This culling is exact: a ray from origin O can only meet a
box whose 2-D footprint meets the ray's 2-D half-line, which lies at the ray's azimuth.

The ground is ``h(x, y) = bilinear(height raster) + curb * [surface is not road]``. Rays march with
steps that are safe for a height field of bounded slope (the ray cannot dip under the ground within a
step) and the crossing is refined by bisection to 1 mm.
"""
from __future__ import annotations

import numpy as np
from numba import njit

HIT_NONE = -1
HIT_GROUND = -2


@njit(cache=True)
def _wrap(a):
    while a > np.pi:
        a -= 2 * np.pi
    while a < -np.pi:
        a += 2 * np.pi
    return a


@njit(cache=True)
def build_buckets(ox, oy, params, max_range, nbins):
    """CSR lists of the boxes (indices into ``params``) per azimuth bin seen from (ox, oy)."""
    n = params.shape[0]
    lo = np.empty(n, np.int64)
    hi = np.empty(n, np.int64)
    width = 2 * np.pi / nbins
    counts = np.zeros(nbins + 1, np.int64)
    for i in range(n):
        cx, cy = params[i, 0], params[i, 1]
        hl, hw, c, s = params[i, 4], params[i, 5], params[i, 6], params[i, 7]
        dx, dy = cx - ox, cy - oy
        rad = np.sqrt(hl * hl + hw * hw)
        dist = np.sqrt(dx * dx + dy * dy)
        if dist - rad > max_range:
            lo[i] = 1
            hi[i] = 0
            continue
        # Origin inside the footprint: every bin.
        lx = c * (ox - cx) + s * (oy - cy)
        ly = -s * (ox - cx) + c * (oy - cy)
        if abs(lx) <= hl + 1e-9 and abs(ly) <= hw + 1e-9:
            lo[i] = 0
            hi[i] = nbins - 1
        else:
            a0 = np.arctan2(dy, dx)
            amin, amax = 0.0, 0.0
            for k in range(4):
                sx = hl if k < 2 else -hl
                sy = hw if (k % 2) == 0 else -hw
                px = cx + c * sx - s * sy - ox
                py = cy + s * sx + c * sy - oy
                d = _wrap(np.arctan2(py, px) - a0)
                amin = min(amin, d)
                amax = max(amax, d)
            b0 = int(np.floor((a0 + amin + np.pi) / width)) - 1
            b1 = int(np.floor((a0 + amax + np.pi) / width)) + 1
            if b1 - b0 >= nbins:
                b0, b1 = 0, nbins - 1
            lo[i] = b0
            hi[i] = b1
        for b in range(lo[i], hi[i] + 1):
            counts[(b % nbins) + 1] += 1
    for b in range(nbins):
        counts[b + 1] += counts[b]
    items = np.empty(counts[nbins], np.int64)
    fill = counts[:-1].copy()
    for i in range(n):
        for b in range(lo[i], hi[i] + 1):
            bb = b % nbins
            items[fill[bb]] = i
            fill[bb] += 1
    return counts, items


@njit(cache=True)
def _height(x, y, H, hres, surf, sres, curb):
    fx = x / hres
    fy = y / hres
    j0 = int(np.floor(fx))
    i0 = int(np.floor(fy))
    if j0 < 0:
        j0 = 0
    if i0 < 0:
        i0 = 0
    if j0 > H.shape[1] - 2:
        j0 = H.shape[1] - 2
    if i0 > H.shape[0] - 2:
        i0 = H.shape[0] - 2
    ax = min(max(fx - j0, 0.0), 1.0)
    ay = min(max(fy - i0, 0.0), 1.0)
    h = ((1 - ay) * ((1 - ax) * H[i0, j0] + ax * H[i0, j0 + 1])
         + ay * ((1 - ax) * H[i0 + 1, j0] + ax * H[i0 + 1, j0 + 1]))
    si = int(y / sres)
    sj = int(x / sres)
    if si < 0:
        si = 0
    if sj < 0:
        sj = 0
    if si > surf.shape[0] - 1:
        si = surf.shape[0] - 1
    if sj > surf.shape[1] - 1:
        sj = surf.shape[1] - 1
    if surf[si, sj] != 1:
        h += curb
    return h


@njit(cache=True)
def cast_rays(origin, dirs, max_range, params, counts, items, nbins,
              H, hres, surf, sres, curb, max_slope, max_height):
    """Cast rays ``origin + t * dirs[k]`` (unit directions, world frame).

    Returns ``t`` (range in metres, inf for no hit), ``hit`` (box index, HIT_GROUND or HIT_NONE) and
    ``face`` (0-5: box face +x, -x, +y, -y, +z, -z in the box frame; 6 for the ground).
    """
    n = dirs.shape[0]
    t_out = np.full(n, np.inf)
    hit = np.full(n, HIT_NONE, np.int64)
    face = np.zeros(n, np.int8)
    ox, oy, oz = origin[0], origin[1], origin[2]
    width = 2 * np.pi / nbins
    for r in range(n):
        dx, dy, dz = dirs[r, 0], dirs[r, 1], dirs[r, 2]
        best = max_range
        besti = -1
        bestf = 0
        b = int(np.floor((np.arctan2(dy, dx) + np.pi) / width))
        if b >= nbins:
            b = nbins - 1
        for q in range(counts[b], counts[b + 1]):
            i = items[q]
            cx, cy, z0, z1 = params[i, 0], params[i, 1], params[i, 2], params[i, 3]
            hl, hw, c, s = params[i, 4], params[i, 5], params[i, 6], params[i, 7]
            px = c * (ox - cx) + s * (oy - cy)
            py = -s * (ox - cx) + c * (oy - cy)
            vx = c * dx + s * dy
            vy = -s * dx + c * dy
            tmin = -1e30
            tmax = 1e30
            fmin = 0
            # x slab
            if abs(vx) < 1e-12:
                if abs(px) > hl:
                    continue
            else:
                t1 = (-hl - px) / vx
                t2 = (hl - px) / vx
                f1 = 1
                if t1 > t2:
                    t1, t2 = t2, t1
                    f1 = 0
                if t1 > tmin:
                    tmin = t1
                    fmin = f1
                tmax = min(tmax, t2)
            if abs(vy) < 1e-12:
                if abs(py) > hw:
                    continue
            else:
                t1 = (-hw - py) / vy
                t2 = (hw - py) / vy
                f1 = 3
                if t1 > t2:
                    t1, t2 = t2, t1
                    f1 = 2
                if t1 > tmin:
                    tmin = t1
                    fmin = f1
                tmax = min(tmax, t2)
            if abs(dz) < 1e-12:
                if oz < z0 or oz > z1:
                    continue
            else:
                t1 = (z0 - oz) / dz
                t2 = (z1 - oz) / dz
                f1 = 5
                if t1 > t2:
                    t1, t2 = t2, t1
                    f1 = 4
                if t1 > tmin:
                    tmin = t1
                    fmin = f1
                tmax = min(tmax, t2)
            if tmax >= tmin and tmin > 1e-6 and tmin < best:
                best = tmin
                besti = i
                bestf = fmin
        # Ground: safe-step march, then bisection.
        horiz = np.sqrt(dx * dx + dy * dy)
        tg = -1.0
        if not (dz >= 0 and oz > max_height):
            t = 0.0
            gap = oz - _height(ox, oy, H, hres, surf, sres, curb)
            if gap > 0:
                denom = max_slope * horiz + max(-dz, 0.0) + 1e-9
                while t < best:
                    step = (gap - curb) / denom
                    if step < 0.2:
                        step = 0.2
                    tn = t + step
                    if tn > best:
                        tn = best
                    zn = oz + tn * dz
                    gn = zn - _height(ox + tn * dx, oy + tn * dy, H, hres, surf, sres, curb)
                    if gn <= 0:
                        a, bb = t, tn
                        for _ in range(40):
                            m = 0.5 * (a + bb)
                            gm = oz + m * dz - _height(ox + m * dx, oy + m * dy, H, hres, surf, sres, curb)
                            if gm > 0:
                                a = m
                            else:
                                bb = m
                            if bb - a < 1e-3:
                                break
                        tg = 0.5 * (a + bb)
                        break
                    t = tn
                    gap = gn
                    if dz >= 0 and zn > max_height:
                        break
        if tg > 0 and tg < best:
            t_out[r] = tg
            hit[r] = HIT_GROUND
            face[r] = 6
        elif besti >= 0:
            t_out[r] = best
            hit[r] = besti
            face[r] = bestf
    return t_out, hit, face
