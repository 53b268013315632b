"""Numba kernels of the per-frame occupancy updates and the sub-cell grid warp.

A cell's measurement of one frame is *occupied* when it holds at least one hit,
else *free* when at least one ray passed it, else *unknown*.  The update is
applied once per cell and frame (not per ray).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def ds_update_kernel(m_occ, m_free, hits, passes, p_occ, p_free, ageing):
    """Dempster-Shafer update in place.

    The prior masses are first aged (discounted): ``m_O *= ageing``, ``m_F *=
    ageing``, the rest going to the unknown mass.  They are then combined with
    the measurement masses by Dempster's rule (``(p_occ, 0, 1 - p_occ)`` for an
    occupied cell, ``(0, p_free, 1 - p_free)`` for a free one, vacuous for an
    unknown one).
    """
    H, W = m_occ.shape
    for r in range(H):
        for c in range(W):
            mo = ageing * m_occ[r, c]
            mf = ageing * m_free[r, c]
            mu = 1.0 - mo - mf
            if hits[r, c] > 0:
                zo = p_occ
                zf = 0.0
            elif passes[r, c] > 0:
                zo = 0.0
                zf = p_free
            else:
                m_occ[r, c] = mo
                m_free[r, c] = mf
                continue
            zu = 1.0 - zo - zf
            norm = 1.0 - (mo * zf + mf * zo)
            m_occ[r, c] = (mo * zo + mo * zu + mu * zo) / norm
            m_free[r, c] = (mf * zf + mf * zu + mu * zf) / norm


@njit(cache=True)
def logodds_update_kernel(logodds, hits, passes, l_occ, l_free, l_min, l_max, decay):
    """Bayesian log-odds update in place: ``L = clip(decay * L + l_meas, l_min, l_max)``."""
    H, W = logodds.shape
    for r in range(H):
        for c in range(W):
            val = decay * logodds[r, c]
            if hits[r, c] > 0:
                val += l_occ
            elif passes[r, c] > 0:
                val += l_free
            if val < l_min:
                val = l_min
            elif val > l_max:
                val = l_max
            logodds[r, c] = val


@njit(cache=True)
def pignistic_kernel(m_occ, m_free, out):
    """``P(occ) = 0.5 * m_O + 0.5 * (1 - m_F)`` (0.5 where nothing is known)."""
    H, W = m_occ.shape
    for r in range(H):
        for c in range(W):
            out[r, c] = 0.5 * m_occ[r, c] + 0.5 * (1.0 - m_free[r, c])


@njit(cache=True)
def warp_bilinear_kernel(src, src_from_dst, fill, out):
    """Resample ``src`` ``(C, H, W)`` into ``out`` ``(C, H, W)``.

    ``src_from_dst`` is a 3x3 affine map of continuous cell coordinates (cell
    centres at integers) from the destination grid to the source grid.  Values
    are bilinear in the four source cells around the sample; source cells
    outside the array count as ``fill`` (scipy's ``map_coordinates(order=1,
    mode="grid-constant", cval=fill)``).
    """
    C, H, W = src.shape
    Ho, Wo = out.shape[1], out.shape[2]
    a00 = src_from_dst[0, 0]
    a01 = src_from_dst[0, 1]
    a02 = src_from_dst[0, 2]
    a10 = src_from_dst[1, 0]
    a11 = src_from_dst[1, 1]
    a12 = src_from_dst[1, 2]
    for r in range(Ho):
        for c in range(Wo):
            sr = a00 * r + a01 * c + a02
            sc = a10 * r + a11 * c + a12
            fr0 = np.floor(sr)
            fc0 = np.floor(sc)
            wr = sr - fr0
            wc = sc - fc0
            if not (fr0 > -2.0 and fr0 < H + 1.0 and fc0 > -2.0 and fc0 < W + 1.0):
                for k in range(C):
                    out[k, r, c] = fill
                continue
            r0 = int(fr0)
            c0 = int(fc0)
            r1 = r0 + 1
            c1 = c0 + 1
            in_r0 = r0 >= 0 and r0 < H
            in_r1 = r1 >= 0 and r1 < H
            in_c0 = c0 >= 0 and c0 < W
            in_c1 = c1 >= 0 and c1 < W
            w00 = (1.0 - wr) * (1.0 - wc)
            w01 = (1.0 - wr) * wc
            w10 = wr * (1.0 - wc)
            w11 = wr * wc
            for k in range(C):
                v00 = src[k, r0, c0] if (in_r0 and in_c0) else fill
                v01 = src[k, r0, c1] if (in_r0 and in_c1) else fill
                v10 = src[k, r1, c0] if (in_r1 and in_c0) else fill
                v11 = src[k, r1, c1] if (in_r1 and in_c1) else fill
                out[k, r, c] = w00 * v00 + w01 * v01 + w10 * v10 + w11 * v11
