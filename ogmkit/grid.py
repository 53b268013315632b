"""The one grid convention of ogmkit.

Ego frame: the nuScenes ego frame (x forward, y left, z up, metres; origin at the
rear axle on the ground).

Grid arrays are ``(rows, cols) = (H, W)``, stored with dims ``("y", "x")`` like an
image: row 0 is the far-forward edge (forward is up in the image), col 0 is the
far-left edge.  The centre of cell ``(r, c)`` is::

    x = x_max - (r + 0.5) * res
    y = y_max - (c + 0.5) * res

where ``x_max`` is the forward extent of the grid and ``y_max`` its left extent
(for a centred grid ``x_max = H * res / 2`` and ``y_max = W * res / 2``).  Hence::

    cell_from_ego = [[-1/res,      0, x_max/res - 0.5],
                     [     0, -1/res, y_max/res - 0.5],
                     [     0,      0,               1]]

maps homogeneous ``(x, y, 1)`` in metres to ``(row, col, 1)``: continuous cell
coordinates in which integer values are cell centres.  The integer cell holding a
point is ``floor(row + 0.5), floor(col + 0.5)``.  The kernels work in *corner*
coordinates ``u = row + 0.5 = (x_max - x) / res`` and ``v = col + 0.5 =
(y_max - y) / res`` in which the grid covers ``[0, H) x [0, W)`` and the cell is
``floor(u), floor(v)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

__all__ = ["GridSpec", "DEFAULT_GRID"]


@dataclass(frozen=True)
class GridSpec:
    """Geometry of an ego-centred occupancy grid.

    Parameters
    ----------
    shape:
        ``(H, W)``: rows (along ego x, forward at row 0) and columns (along ego y,
        left at col 0).
    resolution_m:
        Cell edge in metres.
    ego_offset_m:
        Position ``(x, y)`` of the ego origin relative to the grid centre, in
        metres in the ego frame.  ``(0, 0)`` (default) puts the ego at the centre;
        ``(-10, 0)`` puts it 10 m behind the centre, so the grid sees 10 m further
        ahead.
    """

    shape: tuple[int, int] = (128, 128)
    resolution_m: float = 1.0 / 3.0
    ego_offset_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        h, w = (int(s) for s in self.shape)
        if h <= 0 or w <= 0:
            raise ValueError(f"grid shape must be positive, got {self.shape}")
        if not (np.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise ValueError(f"resolution_m must be positive, got {self.resolution_m}")
        object.__setattr__(self, "shape", (h, w))
        object.__setattr__(self, "resolution_m", float(self.resolution_m))
        ox, oy = (float(o) for o in self.ego_offset_m)
        object.__setattr__(self, "ego_offset_m", (ox, oy))

    # ------------------------------------------------------------------ extents
    @property
    def height(self) -> int:
        return self.shape[0]

    @property
    def width(self) -> int:
        return self.shape[1]

    @property
    def extent_m(self) -> tuple[float, float]:
        """``(H * res, W * res)``: the grid's size along ego x and ego y."""
        return (self.shape[0] * self.resolution_m, self.shape[1] * self.resolution_m)

    @property
    def x_max(self) -> float:
        """Forward edge of the grid (ego x of the top edge of row 0)."""
        return self.shape[0] * self.resolution_m / 2.0 - self.ego_offset_m[0]

    @property
    def y_max(self) -> float:
        """Left edge of the grid (ego y of the left edge of col 0)."""
        return self.shape[1] * self.resolution_m / 2.0 - self.ego_offset_m[1]

    @property
    def x_min(self) -> float:
        return self.x_max - self.shape[0] * self.resolution_m

    @property
    def y_min(self) -> float:
        return self.y_max - self.shape[1] * self.resolution_m

    # ---------------------------------------------------------------- matrices
    @property
    def cell_from_ego(self) -> np.ndarray:
        """3x3 homogeneous map ego ``(x, y, 1)`` [m] -> ``(row, col, 1)``."""
        r = self.resolution_m
        return np.array(
            [
                [-1.0 / r, 0.0, self.x_max / r - 0.5],
                [0.0, -1.0 / r, self.y_max / r - 0.5],
                [0.0, 0.0, 1.0],
            ]
        )

    @property
    def ego_from_cell(self) -> np.ndarray:
        """Inverse of :attr:`cell_from_ego`: ``(row, col, 1)`` -> ego ``(x, y, 1)``."""
        r = self.resolution_m
        return np.array(
            [
                [-r, 0.0, self.x_max - 0.5 * r],
                [0.0, -r, self.y_max - 0.5 * r],
                [0.0, 0.0, 1.0],
            ]
        )

    # ------------------------------------------------------------ point maps
    def cell_from_ego_points(self, xy: np.ndarray) -> np.ndarray:
        """Continuous ``(row, col)`` of ego points ``xy`` (``(..., >=2)``, metres).

        Equal (up to rounding) to applying :attr:`cell_from_ego`; computed as
        ``(x_max - x) / res - 0.5`` so that :meth:`cell_index` agrees with the
        kernels bit for bit.
        """
        xy = np.asarray(xy, dtype=np.float64)
        out = np.empty(xy.shape[:-1] + (2,), dtype=np.float64)
        out[..., 0] = (self.x_max - xy[..., 0]) / self.resolution_m - 0.5
        out[..., 1] = (self.y_max - xy[..., 1]) / self.resolution_m - 0.5
        return out

    def ego_from_cell_points(self, rc: np.ndarray) -> np.ndarray:
        """Ego ``(x, y)`` [m] of continuous cell coordinates ``rc`` (``(..., 2)``)."""
        rc = np.asarray(rc, dtype=np.float64)
        out = np.empty(rc.shape[:-1] + (2,), dtype=np.float64)
        out[..., 0] = self.x_max - (rc[..., 0] + 0.5) * self.resolution_m
        out[..., 1] = self.y_max - (rc[..., 1] + 0.5) * self.resolution_m
        return out

    def corner_coords(self, xy: np.ndarray) -> np.ndarray:
        """Kernel coordinates ``(u, v) = (row + 0.5, col + 0.5)`` of ego points."""
        xy = np.asarray(xy, dtype=np.float64)
        out = np.empty(xy.shape[:-1] + (2,), dtype=np.float64)
        out[..., 0] = (self.x_max - xy[..., 0]) / self.resolution_m
        out[..., 1] = (self.y_max - xy[..., 1]) / self.resolution_m
        return out

    def cell_index(self, xy: np.ndarray) -> np.ndarray:
        """Integer ``(row, col)`` of the cell holding each ego point (may lie outside)."""
        return np.floor(self.corner_coords(xy)).astype(np.int64)

    def contains_cell(self, rc: np.ndarray) -> np.ndarray:
        """Whether integer cells ``rc`` (``(..., 2)``) lie inside the grid."""
        rc = np.asarray(rc)
        return (
            (rc[..., 0] >= 0)
            & (rc[..., 0] < self.shape[0])
            & (rc[..., 1] >= 0)
            & (rc[..., 1] < self.shape[1])
        )

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """Whether ego points ``xy`` fall inside the grid."""
        return self.contains_cell(self.cell_index(xy))

    def cell_centres(self) -> np.ndarray:
        """``(H, W, 2)`` array of the ego ``(x, y)`` of every cell centre."""
        rr, cc = np.meshgrid(
            np.arange(self.shape[0], dtype=np.float64),
            np.arange(self.shape[1], dtype=np.float64),
            indexing="ij",
        )
        return self.ego_from_cell_points(np.stack([rr, cc], axis=-1))

    # -------------------------------------------------------------- attributes
    def to_attr(self) -> dict[str, Any]:
        """JSON-serialisable description (stored as a zarr attribute)."""
        return {
            "shape": [int(self.shape[0]), int(self.shape[1])],
            "resolution_m": float(self.resolution_m),
            "cell_from_ego": [[float(v) for v in row] for row in self.cell_from_ego],
        }

    @classmethod
    def from_attr(cls, attr: Mapping[str, Any]) -> "GridSpec":
        """Inverse of :meth:`to_attr`; checks that the matrix follows the convention."""
        shape = tuple(int(s) for s in attr["shape"])
        if len(shape) != 2:
            raise ValueError(f"shape must have two entries, got {attr['shape']}")
        res = float(attr["resolution_m"])
        if "cell_from_ego" in attr:
            m = np.asarray(attr["cell_from_ego"], dtype=np.float64)
            if m.shape != (3, 3):
                raise ValueError(f"cell_from_ego must be 3x3, got shape {m.shape}")
            expect = np.array([[-1.0 / res, 0.0], [0.0, -1.0 / res]])
            if not np.allclose(m[:2, :2], expect, rtol=1e-9, atol=1e-12) or not np.allclose(
                m[2], [0.0, 0.0, 1.0]
            ):
                raise ValueError(
                    "cell_from_ego does not follow the ogmkit convention "
                    f"(x forward up the rows, y left along the cols): {m.tolist()}"
                )
            x_max = (m[0, 2] + 0.5) * res
            y_max = (m[1, 2] + 0.5) * res
            off = (shape[0] * res / 2.0 - x_max, shape[1] * res / 2.0 - y_max)
            # snap rounding noise so that a round trip gives the same dataclass
            off = tuple(0.0 if abs(o) < 1e-9 else round(o, 12) for o in off)
        else:
            off = (0.0, 0.0)
        return cls(shape=shape, resolution_m=res, ego_offset_m=off)  # type: ignore[arg-type]


DEFAULT_GRID = GridSpec()
