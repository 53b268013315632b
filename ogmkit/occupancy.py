"""Inverse sensor model and temporal fusion: LiDAR sweeps -> occupancy grids.

Pipeline of one frame (all in the current ego frame, grid convention of
:mod:`ogmkit.grid`)::

    points (ego frame) --prefilter--> keep --segment_ground--> ground
        --inverse_sensor_model--> Measurement(hits, passes)
        --OccupancyFusion.update(measurement, prev_from_curr)--> P(occ)

:func:`measure_sweep` runs the first three steps.  The fusion keeps either
Dempster-Shafer masses (default, as in the LOPR group's pipeline) or Bayesian
log-odds; the previous state is warped into the current ego frame with the
relative ego pose (bilinear, sub-cell) before each update.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Iterable, Mapping

import numpy as np

from ogmkit.grid import DEFAULT_GRID, GridSpec
from ogmkit.ground import (
    NUSCENES_EGO_BOX,
    EgoBox,
    PrefilterResult,
    _prefilter_radial,
    prefilter,
    prefilter_radial,
    segment_ground,
)
from ogmkit.kernels.fusion import (
    ds_update_kernel,
    logodds_update_kernel,
    pignistic_kernel,
    warp_bilinear_kernel,
)
from ogmkit.kernels.ground import sector_tables
from ogmkit.kernels.raycast import (
    STATE_EPS,
    _pass_state_cells,
    azimuth_occupancy_kernel,
    ism_kernel,
    ism_state_kernel,
)

__all__ = [
    "Measurement",
    "SweepMeasurement",
    "inverse_sensor_model",
    "missing_ray_azimuths",
    "measure_sweep",
    "ego_footprint_mask",
    "warp_grid",
    "OccupancyFusion",
    "logit",
]

#: default number of azimuth bins used to infer rays without a return (1/3 degree)
N_AZIMUTH_BINS = 1080
#: azimuth bins of the state-only traversal's free-space certificate (about 0.35 degree on average)
N_STATE_BINS = 1024


def logit(p: float) -> float:
    return float(np.log(p / (1.0 - p)))


@dataclass(frozen=True)
class Measurement:
    """Hit and pass counts of one sweep on a grid (``(H, W)`` int32 each).

    ``hits``: non-ground returns in the cell; ``passes``: rays that crossed the
    cell (ground returns included, up to their own cell).  The per-frame cell
    state is occupied if ``hits > 0``, else free if ``passes > 0``, else unknown.

    With ``counts=False`` (the state-only traversal, the default of
    :func:`inverse_sensor_model`) ``passes`` is 1 where at least one ray
    passed and 0 elsewhere, exactly so on every cell without a hit (an
    occupied cell is occupied whatever its passes, and its passes are not
    traced); ``hits`` are always counts.  ``cell_steps`` is the
    number of cell steps the traversal took (for benchmarks).
    """

    hits: np.ndarray
    passes: np.ndarray
    n_rays: int = 0
    n_virtual_rays: int = 0
    counts: bool = True
    cell_steps: int = -1

    @property
    def state(self) -> np.ndarray:
        """int8 ``(H, W)``: 1 occupied, -1 free, 0 unknown."""
        s = np.zeros(self.hits.shape, dtype=np.int8)
        s[self.passes > 0] = -1
        s[self.hits > 0] = 1
        return s

    @property
    def observed(self) -> np.ndarray:
        return (self.hits > 0) | (self.passes > 0)


def _check_origin(grid: GridSpec, origin_xy) -> tuple[float, float]:
    ox, oy = float(origin_xy[0]), float(origin_xy[1])
    u0 = (grid.x_max - ox) / grid.resolution_m
    v0 = (grid.y_max - oy) / grid.resolution_m
    if not (0.0 <= u0 < grid.shape[0] and 0.0 <= v0 < grid.shape[1]):
        raise ValueError(f"sensor origin {origin_xy} lies outside the grid")
    return ox, oy


def ego_footprint_mask(grid: GridSpec = DEFAULT_GRID, ego_box: EgoBox = NUSCENES_EGO_BOX) -> np.ndarray:
    """``(H, W)`` bool: cells whose centre lies inside the ego box."""
    c = grid.cell_centres()
    x, y = c[..., 0], c[..., 1]
    return (x >= ego_box.x_min) & (x <= ego_box.x_max) & (y >= ego_box.y_min) & (y <= ego_box.y_max)


def missing_ray_azimuths(
    points: np.ndarray,
    returns: np.ndarray,
    origin_xy,
    n_bins: int = N_AZIMUTH_BINS,
) -> np.ndarray:
    """Azimuths (radians, ccw from ego +x) of the bins around the sensor with no return.

    nuScenes sweeps drop the rays that returned nothing; a bin of ``2*pi/n_bins``
    without a single return (any beam) is taken as such a ray, cast at the
    bin's centre.  ``returns`` marks the points that count as returns.
    """
    tan_edges, lut = sector_tables(int(n_bins))
    counts = azimuth_occupancy_kernel(
        np.asarray(points), np.asarray(returns, dtype=bool), float(origin_xy[0]), float(origin_xy[1]),
        int(n_bins), tan_edges, lut,
    )
    empty = np.flatnonzero(counts == 0)
    return (empty + 0.5) * (2.0 * np.pi / n_bins)


def _float_points(points) -> np.ndarray:
    """``points`` as a float32 / float64 ``(N, >=2)`` array (others converted to float64)."""
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 2:
        raise ValueError(f"points must be (N, >=2), got shape {p.shape}")
    return p if p.dtype in (np.float32, np.float64) else p.astype(np.float64)


def inverse_sensor_model(
    points: np.ndarray,
    ground: np.ndarray,
    origin_xy,
    grid: GridSpec = DEFAULT_GRID,
    *,
    keep: np.ndarray | None = None,
    free_missing: bool = False,
    missing_azimuths: np.ndarray | None = None,
    returns: np.ndarray | None = None,
    n_azimuth_bins: int = N_AZIMUTH_BINS,
    mark_ego: bool = False,
    ego_box: EgoBox = NUSCENES_EGO_BOX,
    counts: bool = False,
) -> Measurement:
    """2D inverse sensor model: exact ray traversal from the sensor to every return.

    Parameters
    ----------
    points:
        ``(N, >=2)`` ego-frame points (x, y used).
    ground:
        ``(N,)`` bool, ground returns: they mark free up to and including their
        cell; other returns mark free up to their cell, which becomes a hit.
    origin_xy:
        Sensor position in the ego frame; must lie inside the grid.
    keep:
        Points to trace (default all finite points).
    free_missing:
        Also cast a free ray to the grid border in every direction without a
        return.  The directions are ``missing_azimuths`` (radians, ccw from ego
        +x) when given (e.g. from a range image), else inferred: the azimuth
        bins (``n_azimuth_bins``) around the sensor holding none of the
        ``returns`` points (default: ``keep``).
    mark_ego:
        Count the cells of the ego footprint as hit.
    counts:
        ``True``: exact pass counts (every cell step of every ray).  ``False``
        (default): the state-only traversal (:func:`~ogmkit.kernels.raycast.
        ism_state_kernel`), which proves most cells near the sensor free
        without stepping through them; every cell's state (occupied / free /
        unknown) and the hit counts are exactly those of ``counts=True``, the
        passes are 0 / 1 (see :class:`Measurement`).
    """
    p = _float_points(points)
    n = p.shape[0]
    ox, oy = _check_origin(grid, origin_xy)
    g = np.asarray(ground, dtype=bool)
    if g.shape != (n,):
        raise ValueError(f"ground must have shape ({n},), got {g.shape}")
    if keep is None:
        k = np.isfinite(p[:, :2]).all(axis=1)
    else:
        k = np.asarray(keep, dtype=bool)
        if k.shape != (n,):
            raise ValueError(f"keep must have shape ({n},), got {k.shape}")
    H, W = grid.shape
    res = grid.resolution_m
    n_real = int(n)
    if free_missing:
        if missing_azimuths is None:
            ret = k if returns is None else np.asarray(returns, dtype=bool)
            missing_azimuths = missing_ray_azimuths(p, ret, (ox, oy), n_azimuth_bins)
        az = np.asarray(missing_azimuths, dtype=np.float64).reshape(-1)
        if az.size:
            reach = 2.0 * (H + W) * res  # well beyond the grid: rays are clipped at the border
            virt = np.stack([ox + reach * np.cos(az), oy + reach * np.sin(az)], axis=1)
            p = np.concatenate([p[:, :2].astype(np.float64), virt])
            k = np.concatenate([k, np.ones(az.size, dtype=bool)])
            g = np.concatenate([g, np.ones(az.size, dtype=bool)])
    return _run_ism(p, k, g, grid, ox, oy, counts=counts, labels=None, n_real=n_real, mark_ego=mark_ego,
                    ego_box=ego_box)


def _run_ism(p: np.ndarray, k: np.ndarray, g: np.ndarray, grid: GridSpec, ox: float, oy: float, *, counts: bool,
             labels: tuple[np.ndarray, np.ndarray] | None, n_real: int, mark_ego: bool,
             ego_box: EgoBox) -> Measurement:
    """The kernels behind :func:`inverse_sensor_model` and :func:`measure_sweep` on checked inputs:
    ``p`` ``(M, >=2)`` float points (rows from ``n_real`` on: virtual free rays), ``k`` / ``g`` ``(M,)``
    bool trace / ground masks. ``labels`` (state-only traversal only): the radial ground binning's
    ``(cell, ceiling)`` per point, in which case the kernel labels the ground itself during its first
    pass and writes the mask into ``g``."""
    H, W = grid.shape
    res = grid.resolution_m
    hits = np.zeros((H, W), dtype=np.int32)
    if counts:
        if labels is not None:
            raise ValueError("ground labelling inside the ISM needs the state-only traversal (counts=False)")
        pass_rows = np.zeros((H, W + 2), dtype=np.int32)  # spare columns: see kernels.raycast.ism_kernel
        pass_cols = np.zeros((W, H + 2), dtype=np.int32)
        n_traced = ism_kernel(p, k, g, grid.x_max, grid.y_max, res, ox, oy, hits, pass_rows, pass_cols)
        steps = -1
        passes = pass_rows[:, :W] + pass_cols[:, :H].T
    else:
        tables = _state_tables(H, W, (grid.x_max - ox) / res, (grid.y_max - oy) / res, N_STATE_BINS)
        passed = np.zeros((H + 2, W + 2), dtype=np.uint8)  # spare rows / columns: see ism_state_kernel
        cell, ceiling = labels if labels is not None else (_NO_CELLS, _NO_CEILING)
        n_traced, steps = ism_state_kernel(
            p, k, g, labels is not None, cell, ceiling, grid.x_max, grid.y_max, res, ox, oy, hits, passed,
            N_STATE_BINS, *tables,
        )
        passes = passed[:H, :W]
    n_virtual = int(k[n_real:].sum()) if p.shape[0] > n_real else 0
    if mark_ego:
        ego = ego_footprint_mask(grid, ego_box)
        hits[ego] = np.maximum(hits[ego], 1)
    return Measurement(hits, passes, int(n_traced) - n_virtual, n_virtual, counts=bool(counts), cell_steps=int(steps))


_NO_CELLS = np.zeros(0, dtype=np.int32)
_NO_CEILING = np.zeros(0, dtype=np.float32)


@lru_cache(maxsize=32)
def _state_tables(H: int, W: int, u0: float, v0: float, n_bins: int) -> tuple[np.ndarray, ...]:
    """Per-cell tables of the state-only traversal for one grid and sensor position (cached)."""
    in_lo, in_n, far2, dmin, ov_lo, ov_n = _pass_state_cells(int(H), int(W), float(u0), float(v0), int(n_bins),
                                                             STATE_EPS)
    # compact (the kernel reads them for every cell of every sweep): int16 bins, float32 distances
    # rounded outwards (far corners up, nearest points down), which only makes the tests stricter
    f32 = far2.astype(np.float32)
    f32 = np.where(f32.astype(np.float64) < far2, np.nextafter(f32, np.float32(np.inf)), f32)
    d32 = dmin.astype(np.float32)
    d32 = np.where((d32.astype(np.float64) > dmin) & (dmin >= 0), np.nextafter(d32, np.float32(-np.inf)), d32)
    small = np.int16 if n_bins < 2**15 else np.int32
    out = (in_lo.astype(small), in_n.astype(small), f32, d32, ov_lo.astype(small), ov_n.astype(small))
    for a in out:
        a.setflags(write=False)
    return out


@dataclass(frozen=True)
class SweepMeasurement:
    """What :func:`measure_sweep` returns."""

    measurement: Measurement
    ground: np.ndarray  #: (N,) bool ground mask
    prefilter: PrefilterResult


def measure_sweep(
    points: np.ndarray,
    origin_xy,
    grid: GridSpec = DEFAULT_GRID,
    *,
    ground_method: str = "radial",
    ground_params: Mapping[str, Any] | None = None,
    ego_box: EgoBox | None = NUSCENES_EGO_BOX,
    z_range: tuple[float, float] | None = (-3.0, 4.0),
    max_range_m: float | None = None,
    free_missing: bool = False,
    missing_azimuths: np.ndarray | None = None,
    n_azimuth_bins: int = N_AZIMUTH_BINS,
    mark_ego: bool = False,
    counts: bool = False,
) -> SweepMeasurement:
    """Pre-filter, segment the ground and run the inverse sensor model on one sweep.

    ``points`` ``(N, >=3)`` in the ego frame; ``origin_xy`` the sensor's
    position in the ego frame.  For the missing-ray inference every finite
    point outside the ego box counts as a return (also those the height band
    removed: something was hit in that direction).  ``counts``: exact pass
    counts instead of the (faster, state-exact) 0 / 1 passes, see
    :func:`inverse_sensor_model`.
    """
    # the ego footprint drawn by ``mark_ego``: the given box, or the nuScenes one when the
    # pre-filter's ego box is switched off (None)
    mark_box = ego_box if ego_box is not None else NUSCENES_EGO_BOX
    if ground_method == "radial" and not counts and not free_missing:
        # fused: pre-filter + radial binning in one pass, the labels in the ISM's first pass (same
        # results as the separate calls below; tests/test_ism.py)
        pf, out = _prefilter_radial(points, ego_box, z_range, max_range_m, origin_xy, dict(ground_params or {}),
                                    label=False)
        ground = out[0]   # filled by the ISM kernel from the labels
        p = _float_points(points)
        ox, oy = _check_origin(grid, origin_xy)
        m = _run_ism(p, pf.keep, ground, grid, ox, oy, counts=False, labels=(out[3], out[4]), n_real=p.shape[0],
                     mark_ego=mark_ego, ego_box=mark_box)
        return SweepMeasurement(m, ground, pf)
    if ground_method == "radial":  # pre-filter and binning in one pass over the points
        pf, ground = prefilter_radial(points, ego_box=ego_box, z_range=z_range, max_range_m=max_range_m,
                                      origin_xy=origin_xy, **dict(ground_params or {}))
    else:
        pf = prefilter(points, ego_box=ego_box, z_range=z_range, max_range_m=max_range_m, centre_xy=origin_xy)
        ground = segment_ground(points, ground_method, keep=pf.keep, origin_xy=origin_xy, **dict(ground_params or {}))
    returns = None
    if free_missing and missing_azimuths is None and (z_range is not None or max_range_m is not None):
        returns = prefilter(points, ego_box=ego_box, z_range=None, max_range_m=None).keep
    m = inverse_sensor_model(
        points, ground, origin_xy, grid,
        keep=pf.keep, free_missing=free_missing, missing_azimuths=missing_azimuths,
        returns=returns, n_azimuth_bins=n_azimuth_bins, mark_ego=mark_ego,
        ego_box=mark_box, counts=counts,
    )
    return SweepMeasurement(m, ground, pf)


def warp_grid(
    arrays: np.ndarray,
    prev_from_curr: np.ndarray,
    grid: GridSpec = DEFAULT_GRID,
    fill: float = 0.0,
) -> np.ndarray:
    """Warp grid layers defined in the previous ego frame into the current one.

    ``arrays``: ``(H, W)`` or ``(C, H, W)``; ``prev_from_curr``: 3x3 planar
    transform taking current-ego ``(x, y, 1)`` to previous-ego coordinates (see
    :func:`ogmkit.geometry.relative_se2`).  Bilinear (sub-cell) resampling; what
    comes from outside the previous grid is ``fill``.
    """
    a = np.asarray(arrays, dtype=np.float64)
    squeeze = a.ndim == 2
    if squeeze:
        a = a[None]
    if a.shape[1:] != grid.shape:
        raise ValueError(f"arrays of shape {a.shape[1:]} do not match the grid {grid.shape}")
    m = grid.cell_from_ego @ np.asarray(prev_from_curr, dtype=np.float64) @ grid.ego_from_cell
    out = np.empty_like(a)
    warp_bilinear_kernel(np.ascontiguousarray(a), m, float(fill), out)
    return out[0] if squeeze else out


@dataclass
class OccupancyFusion:
    """Temporal fusion of per-frame measurements into an occupancy grid.

    ``model="ds"``: Dempster-Shafer masses (occupied, free, unknown).  Each frame
    the previous masses are aged (``m *= ageing``), then combined by Dempster's
    rule with the measurement masses (``p_occ`` on occupied cells, ``p_free`` on
    free cells).  Output: the pignistic probability ``P(occ) = 0.5 m_O + 0.5
    (1 - m_F)``.

    ``model="logodds"``: ``L = clip(decay * L + l, l_min, l_max)`` with ``l =
    logit(p_hit)`` on occupied and ``logit(p_miss)`` on free cells; ``P(occ) =
    sigmoid(L)``.

    Unknown is 0.5 in both.  Before each update the state is warped into the
    current ego frame with ``prev_from_curr`` (omit it for a still ego).
    """

    grid: GridSpec = DEFAULT_GRID
    model: str = "ds"
    p_occ: float = 0.95
    p_free: float = 0.95
    ageing: float = 0.9
    p_hit: float = 0.7
    p_miss: float = 0.4
    p_min: float = 0.12
    p_max: float = 0.97
    decay: float = 1.0
    _state: np.ndarray | None = field(default=None, init=False, repr=False)
    _last: Measurement | None = field(default=None, init=False, repr=False)
    n_updates: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if self.model not in ("ds", "logodds"):
            raise ValueError(f"unknown fusion model {self.model!r}; use 'ds' or 'logodds'")
        for name in ("p_occ", "p_free", "ageing"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {v}")
        if self.p_occ >= 1.0 and self.p_free >= 1.0:
            raise ValueError("p_occ and p_free cannot both be 1 (total conflict)")
        for name in ("p_hit", "p_miss", "p_min", "p_max"):
            v = getattr(self, name)
            if not 0.0 < v < 1.0:
                raise ValueError(f"{name} must lie in (0, 1), got {v}")
        self.reset()

    # ---------------------------------------------------------------- state
    def reset(self) -> None:
        H, W = self.grid.shape
        self._state = np.zeros((2 if self.model == "ds" else 1, H, W), dtype=np.float64)
        self._last = None
        self.n_updates = 0

    def update(self, measurement: Measurement | tuple[np.ndarray, np.ndarray], prev_from_curr: np.ndarray | None = None) -> np.ndarray:
        """Warp the state by ``prev_from_curr`` (if given), fuse one frame, return ``P(occ)``."""
        if isinstance(measurement, Measurement):
            hits, passes = measurement.hits, measurement.passes
            meas = measurement
        else:
            hits, passes = (np.asarray(a) for a in measurement)
            meas = Measurement(hits, passes)
        if hits.shape != self.grid.shape or passes.shape != self.grid.shape:
            raise ValueError(f"measurement shape {hits.shape} does not match the grid {self.grid.shape}")
        assert self._state is not None
        if prev_from_curr is not None and self.n_updates > 0:
            t = np.asarray(prev_from_curr, dtype=np.float64)
            if not np.array_equal(t, np.eye(3)):
                self._state = warp_grid(self._state, t, self.grid, fill=0.0)
        if self.model == "ds":
            ds_update_kernel(self._state[0], self._state[1], hits, passes, float(self.p_occ), float(self.p_free), float(self.ageing))
        else:
            logodds_update_kernel(
                self._state[0], hits, passes, logit(self.p_hit), logit(self.p_miss),
                logit(self.p_min), logit(self.p_max), float(self.decay),
            )
        self._last = meas
        self.n_updates += 1
        return self.probability

    # -------------------------------------------------------------- outputs
    @property
    def probability(self) -> np.ndarray:
        """``(H, W)`` float32 occupancy probability in [0, 1]; 0.5 = unknown."""
        assert self._state is not None
        if self.model == "ds":
            out = np.empty(self.grid.shape, dtype=np.float64)
            pignistic_kernel(self._state[0], self._state[1], out)
        else:
            out = 1.0 / (1.0 + np.exp(-self._state[0]))
        return np.clip(out, 0.0, 1.0).astype(np.float32)

    @property
    def masses(self) -> tuple[np.ndarray, np.ndarray]:
        """``(m_occ, m_free)`` (DS model only)."""
        if self.model != "ds":
            raise AttributeError("masses exist for model='ds' only")
        assert self._state is not None
        return self._state[0].copy(), self._state[1].copy()

    @property
    def log_odds(self) -> np.ndarray:
        if self.model != "logodds":
            raise AttributeError("log_odds exist for model='logodds' only")
        assert self._state is not None
        return self._state[0].copy()

    CHANNELS = ("p_occ", "m_occ", "m_free", "m_unknown", "log_odds", "hits", "passes")

    def channels(self, names: Iterable[str] = ("p_occ",)) -> dict[str, np.ndarray]:
        """Named output layers: ``p_occ`` plus masses (DS), ``log_odds`` or the last frame's counts."""
        out: dict[str, np.ndarray] = {}
        for name in names:
            if name == "p_occ":
                out[name] = self.probability
            elif name in ("m_occ", "m_free", "m_unknown"):
                mo, mf = self.masses
                out[name] = {"m_occ": mo, "m_free": mf, "m_unknown": 1.0 - mo - mf}[name].astype(np.float32)
            elif name == "log_odds":
                out[name] = self.log_odds.astype(np.float32)
            elif name in ("hits", "passes"):
                if self._last is None:
                    out[name] = np.zeros(self.grid.shape, dtype=np.int32)
                else:
                    out[name] = getattr(self._last, name).astype(np.int32)
            else:
                raise KeyError(f"unknown channel {name!r}; choose from {self.CHANNELS}")
        return out
