"""Ground segmentation of LiDAR sweeps, and the pre-filters that go with it.

All functions take ego-frame points ``(N, >=3)`` (x forward, y left, z up, metres;
the nuScenes ego frame has z = 0 on the ground under the rear axle) and return
per-point masks aligned with the input, so labels and other columns stay usable.

Methods (:func:`segment_ground`):

``"radial"`` (default)
    Polar-grid region growing in the spirit of Postica et al. (2016): polar
    cells grown outwards from the sensor; a cell is ground when its height
    spread and its step to the inner neighbours' ground height are below
    thresholds.  Numba kernel, O(N + cells).  See
    :mod:`ogmkit.kernels.ground` for the exact rule.
``"ransac"``
    One plane fitted by open3d's ``segment_plane`` to the low points near the
    sensor; points within ``distance_m`` of the plane are ground.  Fine on a
    flat road, wrong on slopes and crests.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ogmkit.kernels.ground import radial_ground_kernel, sector_tables
from ogmkit.kernels.prefilter import prefilter_kernel

__all__ = [
    "GROUND_CLASSES",
    "EgoBox",
    "NUSCENES_EGO_BOX",
    "PrefilterResult",
    "RADIAL_DEFAULTS",
    "RANSAC_DEFAULTS",
    "prefilter",
    "prefilter_radial",
    "drop_nonfinite",
    "segment_ground",
    "radial_ground",
    "ransac_ground",
    "ground_labels",
    "ground_metrics",
]

#: nuScenes-lidarseg classes counted as ground: flat.driveable_surface, flat.other,
#: flat.sidewalk, flat.terrain.
GROUND_CLASSES: tuple[int, ...] = (24, 25, 26, 27)


@dataclass(frozen=True)
class EgoBox:
    """Axis-aligned footprint of the ego vehicle in the ego frame (metres)."""

    x_min: float = -1.0
    x_max: float = 3.1
    y_min: float = -0.95
    y_max: float = 0.95

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.x_min, self.x_max, self.y_min, self.y_max)


#: The nuScenes Renault Zoe (about 4.1 m x 1.7 m, rear axle origin), with a small margin.
NUSCENES_EGO_BOX = EgoBox()


@dataclass(frozen=True)
class PrefilterResult:
    """Keep-mask of a sweep and how many points each filter removed."""

    keep: np.ndarray
    n_nonfinite: int
    n_ego: int
    n_height: int
    n_range: int

    @property
    def n_kept(self) -> int:
        return int(self.keep.sum())


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"points must be (N, >=3), got shape {p.shape}")
    if p.dtype not in (np.float32, np.float64):
        p = p.astype(np.float64)
    return p


def prefilter(
    points: np.ndarray,
    *,
    ego_box: EgoBox | None = NUSCENES_EGO_BOX,
    z_range: tuple[float, float] | None = (-3.0, 4.0),
    max_range_m: float | None = None,
    centre_xy: tuple[float, float] = (0.0, 0.0),
) -> PrefilterResult:
    """Drop NaN/inf points, the ego vehicle's own returns, a height band and a range limit.

    Filters apply in that order; each count holds the points removed by that
    filter alone.  ``None`` switches a filter off.  The range is planar, measured
    from ``centre_xy``.
    """
    p = _as_points(points)
    keep, counts = prefilter_kernel(p, _prefilter_tuple(ego_box, z_range, max_range_m, centre_xy))
    return _prefilter_result(keep, counts)


def _prefilter_tuple(ego_box, z_range, max_range_m, centre_xy) -> tuple:
    """The filters as the kernels take them (see :func:`ogmkit.kernels.prefilter.prefilter_kernel`)."""
    eb = ego_box.as_tuple() if ego_box is not None else (0.0, 0.0, 0.0, 0.0)
    zr = z_range if z_range is not None else (0.0, 0.0)
    mr = float(max_range_m) if max_range_m is not None else 0.0
    return (ego_box is not None, float(eb[0]), float(eb[1]), float(eb[2]), float(eb[3]),
            z_range is not None, float(zr[0]), float(zr[1]),
            max_range_m is not None, mr * mr, float(centre_xy[0]), float(centre_xy[1]))


_NO_PREFILTER = (False, 0.0, 0.0, 0.0, 0.0, False, 0.0, 0.0, False, 0.0, 0.0, 0.0)


def _prefilter_result(keep: np.ndarray, counts: np.ndarray) -> PrefilterResult:
    return PrefilterResult(keep, int(counts[1]), int(counts[2]), int(counts[3]), int(counts[4]))


def drop_nonfinite(points: np.ndarray) -> tuple[np.ndarray, int]:
    """``(points without rows holding NaN/inf in x, y, z, number dropped)``."""
    p = np.asarray(points)
    ok = np.isfinite(p[:, :3]).all(axis=1)
    return p[ok], int((~ok).sum())


# Defaults tuned on the synthetic world (seed 1, all four terrain families; see
# docs/occupancy.md); the curb there is 0.15 m, so the step must pass 0.15 m.
RADIAL_DEFAULTS: dict[str, Any] = {
    "n_sectors": 180,  # azimuth sectors (multiple of 4): 2 degrees
    "ring_m": 0.5,  # radial cell size
    "max_range_m": 80.0,  # points farther from the centre are not ground
    "z0_m": 0.0,  # expected ground height at the polar centre (ego frame)
    "max_step_m": 0.18,  # s: allowed step to the inner neighbours' ground
    "max_spread_m": 0.2,  # allowed height spread of a pure ground cell
    "max_slope": 0.05,  # extra step allowed per metre of gap to the reference
    "point_tol_m": 0.1,  # in a mixed cell, points up to z_min + this are ground
}

RANSAC_DEFAULTS: dict[str, Any] = {
    "distance_m": 0.2,  # inlier distance to the plane
    "iterations": 200,
    "fit_range_m": 30.0,  # only points this close to the centre take part in the fit
    "fit_z_max_m": 1.0,  # ... and only those lower than this (ego frame)
    "max_range_m": 80.0,  # points farther away are not ground
    "seed": 0,
}


def _merge(defaults: dict[str, Any], params: dict[str, Any], method: str) -> dict[str, Any]:
    unknown = set(params) - set(defaults)
    if unknown:
        raise TypeError(f"unknown parameter(s) for method {method!r}: {sorted(unknown)}")
    out = dict(defaults)
    out.update(params)
    return out


def _keep_mask(p: np.ndarray, keep: np.ndarray | None, check_finite: bool = True) -> np.ndarray:
    if keep is None:
        keep = np.ones(p.shape[0], dtype=bool)
    else:
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (p.shape[0],):
            raise ValueError(f"keep must have shape ({p.shape[0]},), got {keep.shape}")
    if check_finite:
        keep = keep & np.isfinite(p[:, :3]).all(axis=1)
    return keep


def radial_ground(
    points: np.ndarray,
    keep: np.ndarray | None = None,
    origin_xy: tuple[float, float] = (0.0, 0.0),
    **params: Any,
) -> tuple[np.ndarray, np.ndarray]:
    """Radial ground segmentation; returns ``(ground mask (N,), ground height per polar cell)``.

    ``origin_xy`` is the polar centre (the sensor's xy in the ego frame).  The
    height array is ``(n_rings, n_sectors)`` float32, NaN where no ground was
    found.  Parameters and defaults: :data:`RADIAL_DEFAULTS`.
    """
    p = _as_points(points)
    out = _radial(p, _keep_mask(p, keep, check_finite=False), None, origin_xy, params)
    return out[0], out[1]


def _radial(p: np.ndarray, keep: np.ndarray, pf: tuple | None, origin_xy, params: dict[str, Any], label=True):
    """Run the radial kernel (with the pre-filter ``pf`` in its first pass when given, which then
    fills ``keep``); the kernel skips NaN / inf itself. Returns the kernel's tuple."""
    prm = _merge(RADIAL_DEFAULTS, params, "radial")
    tan_edges, lut = sector_tables(int(prm["n_sectors"]))
    if not prm["ring_m"] > 0 or not prm["max_range_m"] > 0:
        raise ValueError("ring_m and max_range_m must be positive")
    return radial_ground_kernel(
        p,
        keep,
        pf if pf is not None else _NO_PREFILTER,
        pf is not None,
        bool(label),
        float(origin_xy[0]),
        float(origin_xy[1]),
        int(prm["n_sectors"]),
        float(prm["ring_m"]),
        float(prm["max_range_m"]),
        float(prm["z0_m"]),
        float(prm["max_step_m"]),
        float(prm["max_spread_m"]),
        float(prm["max_slope"]),
        float(prm["point_tol_m"]),
        tan_edges,
        lut,
    )


def prefilter_radial(
    points: np.ndarray,
    *,
    ego_box: EgoBox | None = NUSCENES_EGO_BOX,
    z_range: tuple[float, float] | None = (-3.0, 4.0),
    max_range_m: float | None = None,
    origin_xy: tuple[float, float] = (0.0, 0.0),
    **params: Any,
) -> tuple[PrefilterResult, np.ndarray]:
    """:func:`prefilter` then :func:`radial_ground` on the kept points, in one pass over the sweep.

    Same results as the two calls (the range filter is measured from ``origin_xy``); returns
    ``(PrefilterResult, ground mask (N,))``.
    """
    pf, out = _prefilter_radial(points, ego_box, z_range, max_range_m, origin_xy, params, label=True)
    return pf, out[0]


def _prefilter_radial(points, ego_box, z_range, max_range_m, origin_xy, params, label: bool):
    """``(PrefilterResult, radial kernel tuple)``; ``label=False`` leaves the last pass (the labels)
    to the caller (see :func:`ogmkit.kernels.ground.radial_ground_kernel`)."""
    p = _as_points(points)
    keep = np.zeros(p.shape[0], dtype=bool)
    out = _radial(p, keep, _prefilter_tuple(ego_box, z_range, max_range_m, origin_xy), origin_xy, params, label)
    return _prefilter_result(keep, out[2]), out


def ransac_ground(
    points: np.ndarray,
    keep: np.ndarray | None = None,
    origin_xy: tuple[float, float] = (0.0, 0.0),
    **params: Any,
) -> tuple[np.ndarray, np.ndarray | None]:
    """One RANSAC plane (open3d ``segment_plane``); returns ``(ground mask, plane a,b,c,d)``.

    Candidates for the fit are the kept points within ``fit_range_m`` of
    ``origin_xy`` and below ``fit_z_max_m``; every kept point within
    ``max_range_m`` whose distance to the plane is below ``distance_m`` is
    ground.  The plane is ``None`` (and nothing is ground) with fewer than 3
    candidates.  Parameters and defaults: :data:`RANSAC_DEFAULTS`.
    """
    import open3d as o3d  # optional dependency (extra "ground")

    p = _as_points(points)
    prm = _merge(RANSAC_DEFAULTS, params, "ransac")
    ok = _keep_mask(p, keep)
    xyz = p[:, :3].astype(np.float64)
    r2 = (xyz[:, 0] - origin_xy[0]) ** 2 + (xyz[:, 1] - origin_xy[1]) ** 2
    with np.errstate(invalid="ignore"):
        cand = ok & (r2 <= prm["fit_range_m"] ** 2) & (xyz[:, 2] <= prm["fit_z_max_m"])
    ground = np.zeros(p.shape[0], dtype=bool)
    if cand.sum() < 3:
        return ground, None
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz[cand]))
    o3d.utility.random.seed(int(prm["seed"]))
    # open3d runs the RANSAC iterations on several threads, and then a seed no longer fixes the
    # result (seen: flat-ground F1 0.944 / 0.975 / 0.986 from run to run once torch had set two
    # OpenMP threads); one thread makes it a function of the seed
    threads = getattr(o3d.utility, "get_max_threads", None)
    prev = threads() if threads is not None else None
    if prev is not None:
        o3d.utility.set_max_threads(1)
    try:
        plane, _ = pcd.segment_plane(
            distance_threshold=float(prm["distance_m"]),
            ransac_n=3,
            num_iterations=int(prm["iterations"]),
        )
    finally:
        if prev is not None:
            o3d.utility.set_max_threads(prev)
    plane = np.asarray(plane, dtype=np.float64).reshape(4)
    nrm = np.linalg.norm(plane[:3])
    if not nrm > 0:
        return ground, None
    with np.errstate(invalid="ignore"):
        dist = np.abs(xyz @ plane[:3] + plane[3]) / nrm
        ground = ok & (r2 <= prm["max_range_m"] ** 2) & (dist <= prm["distance_m"])
    return ground, plane


def segment_ground(
    points: np.ndarray,
    method: str = "radial",
    *,
    keep: np.ndarray | None = None,
    origin_xy: tuple[float, float] = (0.0, 0.0),
    **params: Any,
) -> np.ndarray:
    """Ground mask ``(N,)`` bool of ego-frame ``points`` ``(N, >=3)``.

    ``method``: ``"radial"`` (see :data:`RADIAL_DEFAULTS`) or ``"ransac"`` (see
    :data:`RANSAC_DEFAULTS`).  Points outside ``keep`` (e.g. from
    :func:`prefilter`) and NaN/inf points are never ground.  ``origin_xy`` is
    the sensor's position in the ego frame (the polar centre).
    """
    if method == "radial":
        return radial_ground(points, keep, origin_xy, **params)[0]
    if method == "ransac":
        return ransac_ground(points, keep, origin_xy, **params)[0]
    raise ValueError(f"unknown ground method {method!r}; use 'radial' or 'ransac'")


def ground_labels(lidarseg: np.ndarray, classes: tuple[int, ...] = GROUND_CLASSES) -> np.ndarray:
    """Ground truth mask from nuScenes-lidarseg class indices."""
    return np.isin(np.asarray(lidarseg), np.asarray(classes))


def ground_metrics(pred: np.ndarray, truth: np.ndarray, valid: np.ndarray | None = None) -> dict[str, float]:
    """Precision, recall and F1 of the "ground" class (over ``valid`` points)."""
    pred = np.asarray(pred, dtype=bool)
    truth = np.asarray(truth, dtype=bool)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        pred, truth = pred[v], truth[v]
    tp = int((pred & truth).sum())
    fp = int((pred & ~truth).sum())
    fn = int((~pred & truth).sum())
    precision = tp / (tp + fp) if tp + fp else 1.0
    recall = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"precision": precision, "recall": recall, "f1": f1, "tp": tp, "fp": fp, "fn": fn, "n": int(pred.size)}
