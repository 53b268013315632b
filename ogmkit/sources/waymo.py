"""Waymo Open Dataset v2 (Parquet components) as a :class:`~ogmkit.sources.base.Source`, with pyarrow only.

Layout: ``<dataroot>/<split>/<component>/<segment_context_name>.parquet`` (``SourceSpec.version`` is the
split folder, ``"training"``, ``"validation"``, ...; empty when ``dataroot`` already is the split folder).
Components read, and only these columns of them (column projection):

=====================  =====================================================================  ========
component              columns                                                                needed
=====================  =====================================================================  ========
``lidar``              ``key.*``, ``[LiDARComponent].range_image_return{1,2}.values/.shape``  frames
``lidar_calibration``  ``[LiDARCalibrationComponent].extrinsic.transform``,                   frames
                       ``.beam_inclination.values/.min/.max``
``vehicle_pose``       ``[VehiclePoseComponent].world_from_vehicle.transform``                frames
``lidar_pose``         ``[LiDARPoseComponent].range_image_return1.values/.shape``             optional
``camera_image``       ``[CameraImageComponent].image``, ``.pose_timestamp``                  optional
``camera_calibration`` ``[CameraCalibrationComponent].intrinsic.*``, ``.extrinsic.transform``,  with images
                       ``.width``, ``.height``
``stats``              ``[StatsComponent].location``                                          optional
=====================  =====================================================================  ========

Range image to points (Waymo's ``range_image_utils``), for a TOP range image of ``H x W`` pixels with
channel 0 the range ``r`` (``r <= 0``: no return) and the extrinsic ``E`` (vehicle_from_lidar):

* inclination of row ``i``: ``beam_inclination.values`` reversed (the calibration lists them ascending,
  row 0 is the highest beam); without values, ``min + (H - 1 - i + 0.5) / H * (max - min)``;
* azimuth of column ``j`` in the LiDAR frame: ``(2 (W - j - 0.5) / W - 1) pi - atan2(E[1,0], E[0,0])``;
* ``p_lidar = r (cos az cos incl, sin az cos incl, sin incl)``, ``p_vehicle = E p_lidar``.

Rolling shutter: a TOP scan takes 100 ms, during which the vehicle moves (about 1 m at 36 km/h).
When ``lidar_pose`` is present, pixel ``(i, j)`` carries the vehicle pose ``P_ij`` at its firing time as
``[roll, pitch, yaw, x, y, z]`` (``R = Rz(yaw) Ry(pitch) Rx(roll)``), and points are moved into the frame
vehicle frame of ``vehicle_pose`` ``F``: ``p = F^-1 P_ij E p_lidar``, computed as
``R_F^T (R_ij p_vehicle + (t_ij - t_F))`` to keep float precision with large world coordinates.
Without ``lidar_pose`` the points are taken as stored (a virtual range image already in the frame vehicle
frame).

Frames: ``timestamp_us`` is ``key.frame_timestamp_micros`` (Waymo: the start of the TOP scan),
``world_from_ego`` is ``vehicle_pose`` of that key (Waymo: about the middle of the scan), ``points`` are in
that vehicle frame (x forward, y left, z up; origin near the ground, see ``docs/waymo.md``) and
``sensor_origin`` is the extrinsic's translation.

Memory stays bounded: only key columns are read for a whole file; range images are streamed row group
by row group in small batches (``ParquetFile.iter_batches`` with a buffered stream), so one frame's
range image is decoded at a time.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from .._optional import optional_import

pa = optional_import("pyarrow")              # the `waymo` extra: Waymo v2 is plain Parquet
pc = optional_import("pyarrow.compute")
pq = optional_import("pyarrow.parquet")

from .base import CameraRecord, Frame, SceneInfo, SourceError, SourceSpec

LASER_NAMES = {1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}
CAMERA_NAMES = {1: "FRONT", 2: "FRONT_LEFT", 3: "FRONT_RIGHT", 4: "SIDE_LEFT", 5: "SIDE_RIGHT"}

SEG, TS, LASER, CAMERA = ("key.segment_context_name", "key.frame_timestamp_micros", "key.laser_name",
                          "key.camera_name")
RI_VALUES = "[LiDARComponent].range_image_return{}.values"
RI_SHAPE = "[LiDARComponent].range_image_return{}.shape"
POSE_VALUES = "[LiDARPoseComponent].range_image_return1.values"
POSE_SHAPE = "[LiDARPoseComponent].range_image_return1.shape"
CAL_EXTRINSIC = "[LiDARCalibrationComponent].extrinsic.transform"
CAL_INCL_VALUES = "[LiDARCalibrationComponent].beam_inclination.values"
CAL_INCL_MIN = "[LiDARCalibrationComponent].beam_inclination.min"
CAL_INCL_MAX = "[LiDARCalibrationComponent].beam_inclination.max"
VEHICLE_POSE = "[VehiclePoseComponent].world_from_vehicle.transform"
CAM_IMAGE = "[CameraImageComponent].image"
CAM_POSE_TS = "[CameraImageComponent].pose_timestamp"
CAMCAL = "[CameraCalibrationComponent]."
STATS_LOCATION = "[StatsComponent].location"

#: Waymo camera frame (x forward along the lens, y left, z up) -> CameraRecord frame (x right, y down,
#: z forward): ``ego_from_camera_cv = vehicle_from_camera_waymo @ WAYMO_FROM_CV``.
WAYMO_FROM_CV = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)

COMPONENT_DIRS = ("lidar", "vehicle_pose")   #: a split folder holds at least one of these


def split_folders(root: str | Path) -> list[str]:
    """Folders of ``root`` that look like Waymo v2 split folders (they hold a ``lidar/`` or
    ``vehicle_pose/`` component folder)."""
    try:
        return sorted(p.name for p in Path(root).iterdir() if any((p / c).is_dir() for c in COMPONENT_DIRS))
    except OSError:
        return []


_BUFFER = 1 << 20           #: buffered-stream reads: a column chunk is never loaded whole
_BATCH = 2                  #: rows decoded at a time from the big components


# ----------------------------------------------------------------------------------- geometry
def inclinations_from_calibration(values, vmin: float, vmax: float, height: int) -> np.ndarray:
    """(H,) inclination of each range image row, row 0 the highest beam (radians).

    ``values`` (ascending, as the calibration stores them) are used when given, else ``height`` uniform
    beams between ``vmin`` and ``vmax`` with Waymo's half-pixel offset."""
    if values is not None and len(values) > 0:
        v = np.asarray(values, np.float64)
        if len(v) != height:
            raise ValueError(f"{len(v)} beam inclinations for a range image of {height} rows")
        return v[::-1].copy()
    if vmin is None or vmax is None or not (np.isfinite(vmin) and np.isfinite(vmax)):
        raise ValueError("no beam inclination values and no min/max")
    asc = vmin + (np.arange(height) + 0.5) / height * (vmax - vmin)
    return asc[::-1].copy()


def column_azimuths(width: int, extrinsic: np.ndarray) -> np.ndarray:
    """(W,) azimuth of each range image column in the LiDAR frame (Waymo's convention)."""
    az_correction = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    return (2.0 * (width - np.arange(width) - 0.5) / width - 1.0) * np.pi - az_correction


def rotation_rpy(roll, pitch, yaw) -> np.ndarray:
    """(..., 3, 3) ``Rz(yaw) Ry(pitch) Rx(roll)`` (Waymo's per-pixel pose convention)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def range_image_to_points(range_image: np.ndarray, extrinsic: np.ndarray, inclination: np.ndarray,
                          pixel_pose: np.ndarray | None = None, frame_pose: np.ndarray | None = None):
    """Points (N, 3) float64 in the vehicle frame from a range image.

    ``range_image`` (H, W) ranges (or (H, W, C), channel 0 used); ``inclination`` (H,) row 0 = highest;
    ``pixel_pose`` (H, W, 6) optional [roll, pitch, yaw, x, y, z] world_from_vehicle per pixel, then
    ``frame_pose`` (4, 4) world_from_vehicle of the frame is required. Returns ``(points, rows, cols,
    n_invalid)``: the pixel of each point (row-major order) and the number of non-finite ranges or
    points dropped.

    When every row of ``pixel_pose`` equals row 0 (a spinning LiDAR fires a column at once, so the pose
    varies by column only), the transform ``F^-1 P_j E`` is composed once per column."""
    r_img = range_image[..., 0] if range_image.ndim == 3 else range_image
    H, W = r_img.shape
    finite = np.isfinite(r_img)
    n_invalid = int((~finite).sum())
    rows, cols = np.nonzero(finite & (r_img > 0))
    r = r_img[rows, cols].astype(np.float64)
    az = column_azimuths(W, extrinsic)
    ci, si = np.cos(inclination), np.sin(inclination)
    ca, sa = np.cos(az), np.sin(az)
    d = np.empty((len(r), 3))                      # unit directions in the LiDAR frame
    d[:, 0] = ca[cols] * ci[rows]
    d[:, 1] = sa[cols] * ci[rows]
    d[:, 2] = si[rows]
    E_R, E_t = extrinsic[:3, :3], extrinsic[:3, 3]
    if pixel_pose is None:
        p = (d @ E_R.T) * r[:, None] + E_t
    else:
        if frame_pose is None:
            raise ValueError("frame_pose is needed with pixel_pose")
        RF, tF = frame_pose[:3, :3], frame_pose[:3, 3]
        if np.array_equal(pixel_pose, np.broadcast_to(pixel_pose[:1], pixel_pose.shape)):
            pc_ = pixel_pose[0].astype(np.float64)                        # (W, 6)
            Rc = rotation_rpy(pc_[:, 0], pc_[:, 1], pc_[:, 2])            # (W, 3, 3) world_from_vehicle
            A = np.einsum("ji,cjk,kl->cil", RF, Rc, E_R)                  # R_F^T R_c E_R
            b = np.einsum("ji,cjk,k->ci", RF, Rc, E_t) + (pc_[:, 3:6] - tF) @ RF
            p = np.einsum("nij,nj->ni", A[cols], d) * r[:, None] + b[cols]
        else:
            pp = pixel_pose[rows, cols].astype(np.float64)
            R = rotation_rpy(pp[:, 0], pp[:, 1], pp[:, 2])
            pv = (d @ E_R.T) * r[:, None] + E_t
            w = np.einsum("nij,nj->ni", R, pv) + (pp[:, 3:6] - tF)
            p = w @ RF                                                    # R_F^T w, row-wise
    ok = np.isfinite(p).all(axis=1)
    if not ok.all():
        n_invalid += int((~ok).sum())
        p, rows, cols = p[ok], rows[ok], cols[ok]
    return p, rows, cols, n_invalid


# ----------------------------------------------------------------------------------- parquet helpers
def _open(path: Path, scene: str) -> pq.ParquetFile:
    if not path.is_file():
        raise SourceError(f"segment {scene}: missing component file {path}")
    try:
        return pq.ParquetFile(path, buffer_size=_BUFFER, pre_buffer=False)
    except Exception as e:  # ArrowInvalid, OSError, ...: not a Parquet file
        raise SourceError(f"segment {scene}: cannot read {path} ({type(e).__name__}: {e})") from e


def _require(pf: pq.ParquetFile, path: Path, scene: str, columns) -> None:
    names = set(pf.schema_arrow.names)
    missing = [c for c in columns if c not in names]
    if missing:
        raise SourceError(f"segment {scene}: {path} lacks column(s) {', '.join(missing)}")


def _read(pf: pq.ParquetFile, path: Path, scene: str, columns) -> pa.Table:
    _require(pf, path, scene, columns)
    try:
        return pf.read(columns=list(columns), use_threads=False)
    except Exception as e:
        raise SourceError(f"segment {scene}: cannot read {path} ({type(e).__name__}: {e})") from e


def _rows_of(table: pa.Table, scene: str, **eq) -> np.ndarray:
    """Indices of the rows of ``scene`` whose key columns equal ``eq`` (e.g. laser_name=1)."""
    mask = pc.equal(table.column(SEG), scene)
    for col, val in eq.items():
        mask = pc.and_(mask, pc.equal(table.column(col), val))
    return np.nonzero(mask.to_numpy(zero_copy_only=False))[0]


def _flat_lists(col, width: int | None = None) -> np.ndarray:
    """A list / fixed-size-list column (one list per row) as a (rows, width) float64 array."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    lengths = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
    if width is not None and (len(lengths) and not np.all(lengths == width)):
        raise ValueError(f"lists of length {sorted(set(lengths.tolist()))}, expected {width}")
    flat = arr.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    return flat.reshape(len(arr), -1) if len(arr) else flat.reshape(0, width or 0)


def _list_value(batch_col, i: int) -> np.ndarray:
    """Row ``i`` of a list column as a NumPy array (zero-copy where possible)."""
    v = batch_col[i].values
    if v is None:
        return None
    return v.to_numpy(zero_copy_only=False)


def _iter_rows(pf: pq.ParquetFile, path: Path, scene: str, columns, rows) -> Iterator[pa.RecordBatch]:
    """Yield the given global rows (one-row batches, in the given order) reading only ``columns``.

    Rows in file order are streamed batch by batch; otherwise one row group at a time is cached."""
    _require(pf, path, scene, columns)
    md = pf.metadata
    starts = np.concatenate([[0], np.cumsum([md.row_group(g).num_rows for g in range(md.num_row_groups)])])
    rows = np.asarray(rows, np.int64)
    try:
        if len(rows) == 0:
            return
        if np.all(np.diff(rows) > 0):
            groups = np.searchsorted(starts, rows, side="right") - 1
            for g in np.unique(groups):
                want = iter((rows[groups == g] - starts[g]).tolist())
                nxt, off = next(want), 0
                for batch in pf.iter_batches(batch_size=_BATCH, row_groups=[int(g)], columns=list(columns),
                                             use_threads=False):
                    while nxt is not None and nxt < off + batch.num_rows:
                        yield batch.slice(nxt - off, 1)
                        nxt = next(want, None)
                    off += batch.num_rows
                    if nxt is None:
                        break
        else:
            cached_g, table = -1, None
            for row in rows.tolist():
                g = int(np.searchsorted(starts, row, side="right") - 1)
                if g != cached_g:
                    table, cached_g = None, g
                    table = pf.read_row_group(g, columns=list(columns), use_threads=False)
                yield table.slice(row - starts[g], 1).to_batches()[0]
    except SourceError:
        raise
    except Exception as e:
        raise SourceError(f"segment {scene}: cannot read {path} ({type(e).__name__}: {e})") from e


# ----------------------------------------------------------------------------------- cameras
@functools.lru_cache(maxsize=1)
def _image_row_group(path: str, group: int) -> pa.ChunkedArray:
    pf = pq.ParquetFile(path, buffer_size=_BUFFER)
    return pf.read_row_group(group, columns=[CAM_IMAGE], use_threads=False).column(0)


def _load_image(path: str, group: int, row: int, scene: str) -> bytes:
    try:
        return _image_row_group(path, group)[row].as_py()
    except Exception as e:
        raise SourceError(f"segment {scene}: cannot read the image at row group {group}, row {row} of {path} "
                          f"({type(e).__name__}: {e})") from e


class WaymoCameraRecord(CameraRecord):
    """A :class:`CameraRecord` whose JPEG ``data`` is read from the Parquet file on first access
    (one row group of images is cached, so sequential access reads each row group once)."""

    def __init__(self, *, loader=None, **kw):
        self._loader = loader
        super().__init__(**kw)

    @property
    def data(self) -> bytes | None:
        if self._data is None and self._loader is not None:
            return self._loader()
        return self._data

    @data.setter
    def data(self, value):
        self._data = value


# ----------------------------------------------------------------------------------- the source
@dataclass
class LidarCalibration:
    extrinsic: np.ndarray          #: (4, 4) vehicle_from_lidar
    inclination_values: np.ndarray | None   #: ascending, as stored; None when absent
    inclination_min: float
    inclination_max: float

    def inclinations(self, height: int) -> np.ndarray:
        return inclinations_from_calibration(self.inclination_values, self.inclination_min,
                                             self.inclination_max, height)


class WaymoSource:
    """Waymo v2 Parquet components as a :class:`~ogmkit.sources.base.Source`.

    ``laser``: LaserName (1 = TOP). ``return2``: also convert the second return (merged after the first).
    ``motion_compensation``: use ``lidar_pose`` when present. ``lazy_images``: camera records load their
    JPEG bytes on access (else eagerly)."""

    def __init__(self, spec: SourceSpec, *, laser: int = 1, return2: bool = False,
                 motion_compensation: bool = True, lazy_images: bool = True):
        if spec.kind != "waymo":
            raise SourceError(f"WaymoSource needs a spec of kind 'waymo', got {spec.kind!r}")
        self.spec = spec
        self.laser = int(laser)
        self.return2 = bool(return2)
        self.motion_compensation = bool(motion_compensation)
        self.lazy_images = bool(lazy_images)
        self.root = Path(spec.dataroot) / spec.version if spec.version else Path(spec.dataroot)

    # ---------------------------------------------------------------- layout
    def component_path(self, component: str, scene: str) -> Path:
        return self.root / component / f"{scene}.parquet"

    def scenes(self) -> list[str]:
        """Segment names (the ``lidar`` component's files, else ``vehicle_pose``'s). Raises SourceError,
        with a hint, when the split folder is missing or holds neither component."""
        for comp in COMPONENT_DIRS:
            d = self.root / comp
            if d.is_dir():
                names = sorted(p.stem for p in d.glob("*.parquet"))
                if names:
                    return names
        base = Path(self.spec.dataroot)
        if not self.root.is_dir():
            if not base.is_dir():
                why = "not a folder" if base.exists() else "does not exist"
                raise SourceError(f"no Waymo v2 dataroot at {base} ({why})")
            if self.spec.version and any((base / c).is_dir() for c in COMPONENT_DIRS):
                hint = f"; {base} itself holds components: pass --split ''"
            else:
                splits = split_folders(base)
                hint = f" (split folders found: {', '.join(splits) if splits else 'none'})"
            raise SourceError(f"no Waymo v2 split folder at {self.root}{hint}")
        raise SourceError(f"no Waymo v2 segments in {self.root}: neither lidar/ nor vehicle_pose/ holds a .parquet "
                          "file (layout: <dataroot>/<split>/<component>/<segment>.parquet)")

    # ---------------------------------------------------------------- small components
    def vehicle_poses(self, scene: str) -> tuple[np.ndarray, np.ndarray]:
        """Frame timestamps (N,) int64 us, sorted, and world_from_vehicle (N, 4, 4) float64."""
        path = self.component_path("vehicle_pose", scene)
        pf = _open(path, scene)
        t = _read(pf, path, scene, [SEG, TS, VEHICLE_POSE])
        idx = _rows_of(t, scene)
        if len(idx) == 0:
            raise SourceError(f"segment {scene}: no rows of this segment in {path}")
        t = t.take(pa.array(idx))
        ts = t.column(TS).to_numpy().astype(np.int64)
        try:
            M = _flat_lists(t.column(VEHICLE_POSE), 16).reshape(-1, 4, 4)
        except ValueError as e:
            raise SourceError(f"segment {scene}: {path}: {VEHICLE_POSE}: {e}") from e
        order = np.argsort(ts, kind="stable")
        return ts[order], M[order]

    def lidar_calibration(self, scene: str) -> LidarCalibration:
        path = self.component_path("lidar_calibration", scene)
        pf = _open(path, scene)
        names = set(pf.schema_arrow.names)
        cols = [SEG, LASER, CAL_EXTRINSIC] + [c for c in (CAL_INCL_VALUES, CAL_INCL_MIN, CAL_INCL_MAX) if c in names]
        t = _read(pf, path, scene, cols)
        idx = _rows_of(t, scene, **{LASER: self.laser})
        if len(idx) == 0:
            raise SourceError(f"segment {scene}: no calibration of laser {self.laser} in {path}")
        row = t.take(pa.array(idx[:1])).to_pylist()[0]
        E = np.asarray(row[CAL_EXTRINSIC], np.float64)
        if E.size != 16:
            raise SourceError(f"segment {scene}: {path}: extrinsic has {E.size} values, expected 16")
        values = row.get(CAL_INCL_VALUES)
        lo, hi = row.get(CAL_INCL_MIN), row.get(CAL_INCL_MAX)
        if not values and (lo is None or hi is None):
            raise SourceError(f"segment {scene}: {path} has neither beam inclination values nor min/max")
        return LidarCalibration(E.reshape(4, 4), np.asarray(values, np.float64) if values else None,
                                float(lo) if lo is not None else np.nan, float(hi) if hi is not None else np.nan)

    def _lidar_keys(self, scene: str):
        path = self.component_path("lidar", scene)
        pf = _open(path, scene)
        t = _read(pf, path, scene, [SEG, TS, LASER])
        rows = _rows_of(t, scene, **{LASER: self.laser})
        ts = t.column(TS).to_numpy()[rows].astype(np.int64)
        order = np.argsort(ts, kind="stable")
        return pf, path, rows[order], ts[order]

    def scene_info(self, scene: str) -> SceneInfo:
        _, path, rows, ts = self._lidar_keys(scene)
        rate = float(1e6 / np.median(np.diff(ts))) if len(ts) > 1 else 0.0
        notes = []
        location = ""
        spath = self.component_path("stats", scene)
        if spath.is_file():
            pf = _open(spath, scene)
            if STATS_LOCATION in pf.schema_arrow.names:
                t = _read(pf, spath, scene, [SEG, STATS_LOCATION])
                idx = _rows_of(t, scene)
                if len(idx):
                    location = str(t.column(STATS_LOCATION)[int(idx[0])].as_py() or "")
        if not location:
            notes.append("no stats component: location unknown")
        if self.component_path("lidar_pose", scene).is_file() and self.motion_compensation:
            notes.append("per-pixel lidar_pose present: points motion-compensated into the frame pose")
        else:
            notes.append("no per-pixel lidar_pose used: points as stored in the range image")
        notes.append("frame timestamps are TOP scan starts; world_from_ego is the frame pose (about mid-scan)")
        notes.append("no map in the v2 components read: map modality absent")
        if self.return2:
            notes.append("points of returns 1 and 2")
        return SceneInfo(name=scene, location=location, n_frames=len(ts), rate_hz=rate,
                         camera_channels=self._camera_channels(scene), has_map=False, notes=notes)

    def _camera_calibration(self, scene: str) -> dict[int, dict]:
        path = self.component_path("camera_calibration", scene)
        pf = _open(path, scene)
        cols = [SEG, CAMERA] + [CAMCAL + f"intrinsic.{k}" for k in ("f_u", "f_v", "c_u", "c_v")] + \
               [CAMCAL + "extrinsic.transform", CAMCAL + "width", CAMCAL + "height"]
        t = _read(pf, path, scene, cols)
        out = {}
        for row in t.take(pa.array(_rows_of(t, scene))).to_pylist():
            K = np.array([[row[CAMCAL + "intrinsic.f_u"], 0, row[CAMCAL + "intrinsic.c_u"]],
                          [0, row[CAMCAL + "intrinsic.f_v"], row[CAMCAL + "intrinsic.c_v"]], [0, 0, 1.0]])
            E = np.asarray(row[CAMCAL + "extrinsic.transform"], np.float64).reshape(4, 4)
            out[int(row[CAMERA])] = dict(K=K, ego_from_camera=E @ WAYMO_FROM_CV, width=int(row[CAMCAL + "width"]),
                                         height=int(row[CAMCAL + "height"]))
        return out

    def _camera_channels(self, scene: str) -> list[str]:
        if not self.component_path("camera_image", scene).is_file():
            return []
        if self.component_path("camera_calibration", scene).is_file():
            ids = sorted(self._camera_calibration(scene))
        else:
            path = self.component_path("camera_image", scene)
            t = _read(_open(path, scene), path, scene, [SEG, CAMERA])
            ids = sorted(set(t.column(CAMERA).to_numpy()[_rows_of(t, scene)].tolist()))
        return [CAMERA_NAMES.get(i, f"CAMERA_{i}") for i in ids]

    # ---------------------------------------------------------------- frames
    def frames(self, scene: str) -> Iterator[Frame]:
        pf, path, rows, ts = self._lidar_keys(scene)
        if len(rows) == 0:
            raise SourceError(f"segment {scene}: no rows of laser {self.laser} in {path}")
        pose_ts, poses = self.vehicle_poses(scene)
        pose_of = dict(zip(pose_ts.tolist(), range(len(pose_ts))))
        missing = [int(t) for t in ts if int(t) not in pose_of]
        if missing:
            raise SourceError(f"segment {scene}: {self.component_path('vehicle_pose', scene)} has no pose for "
                              f"{len(missing)} frame(s) of {path} (first: {missing[0]})")
        cal = self.lidar_calibration(scene)
        E = cal.extrinsic
        returns = (1, 2) if self.return2 else (1,)
        cols = [TS] + [c.format(k) for k in returns for c in (RI_VALUES, RI_SHAPE)]
        lidar_rows = _iter_rows(pf, path, scene, cols, rows)
        pixel_poses = self._pixel_pose_stream(scene, ts) if self.motion_compensation else None
        incl_cache: dict[int, np.ndarray] = {}
        for index, (t_us, batch) in enumerate(zip(ts.tolist(), lidar_rows)):
            if int(batch.column(0)[0].as_py()) != t_us:
                raise SourceError(f"segment {scene}: {path}: rows out of step at timestamp {t_us}")
            F = poses[pose_of[t_us]]
            pp = next(pixel_poses) if pixel_poses is not None else None
            pts, inten, n_bad = [], [], 0
            for k in returns:
                vals = _list_value(batch.column(RI_VALUES.format(k)), 0)
                shape = batch.column(RI_SHAPE.format(k))[0].as_py()
                if vals is None or shape is None or len(vals) == 0:
                    if k == 1:
                        raise SourceError(f"segment {scene}: {path}: empty range image at timestamp {t_us}")
                    continue
                if len(shape) != 3 or int(np.prod(shape)) != len(vals) or shape[2] < 1:
                    raise SourceError(f"segment {scene}: {path}: range image of shape {shape} holds {len(vals)} "
                                      f"values at timestamp {t_us}")
                ri = np.asarray(vals, np.float32).reshape(shape)
                H = ri.shape[0]
                if H not in incl_cache:
                    try:
                        incl_cache[H] = cal.inclinations(H)
                    except ValueError as e:
                        raise SourceError(f"segment {scene}: {self.component_path('lidar_calibration', scene)}: "
                                          f"{e}") from e
                use_pp = pp if (pp is not None and pp.shape[:2] == ri.shape[:2]) else None
                p, rr, cc, bad = range_image_to_points(ri, E, incl_cache[H], use_pp, F if use_pp is not None else None)
                pts.append(p)
                inten.append(ri[rr, cc, 1] if ri.shape[2] > 1 else np.zeros(len(rr), np.float32))
                n_bad += bad
            points = np.concatenate(pts).astype(np.float32) if pts else np.zeros((0, 3), np.float32)
            yield Frame(index=index, timestamp_us=int(t_us), token=f"{scene}_{t_us}", world_from_ego=F.copy(),
                        points=points, sensor_origin=E[:3, 3].copy(), is_keyframe=True,
                        intensity=np.concatenate(inten).astype(np.float32) if inten else None,
                        invalid_points=n_bad)

    def _pixel_pose_stream(self, scene: str, ts: np.ndarray):
        """Per-frame (H, W, 6) pixel poses aligned with ``ts`` (None where absent); None without the file."""
        path = self.component_path("lidar_pose", scene)
        if not path.is_file():
            return None
        pf = _open(path, scene)
        keys = _read(pf, path, scene, [SEG, TS, LASER])
        rows = _rows_of(keys, scene, **{LASER: self.laser})
        kts = keys.column(TS).to_numpy()[rows].astype(np.int64)
        row_of = dict(zip(kts.tolist(), rows.tolist()))
        present = [t for t in ts.tolist() if t in row_of]

        def gen():
            stream = _iter_rows(pf, path, scene, [TS, POSE_VALUES, POSE_SHAPE], [row_of[t] for t in present])
            nxt = iter(present)
            want = next(nxt, None)
            for t in ts.tolist():
                if t != want:
                    yield None
                    continue
                batch = next(stream)
                vals = _list_value(batch.column(POSE_VALUES), 0)
                shape = batch.column(POSE_SHAPE)[0].as_py()
                if vals is None or shape is None or len(shape) != 3 or shape[2] != 6 or \
                        int(np.prod(shape)) != len(vals):
                    raise SourceError(f"segment {scene}: {path}: bad per-pixel pose at timestamp {t}")
                yield np.asarray(vals, np.float32).reshape(shape)
                want = next(nxt, None)
        return gen()

    # ---------------------------------------------------------------- cameras
    def camera_records(self, scene: str) -> dict[str, list[CameraRecord]]:
        path = self.component_path("camera_image", scene)
        if not path.is_file():
            return {}
        cal = self._camera_calibration(scene)
        pf = _open(path, scene)
        names = set(pf.schema_arrow.names)
        cols = [SEG, TS, CAMERA] + ([CAM_POSE_TS] if CAM_POSE_TS in names else [])
        t = _read(pf, path, scene, cols)
        _require(pf, path, scene, [CAM_IMAGE])
        idx = _rows_of(t, scene)
        md = pf.metadata
        starts = np.concatenate([[0], np.cumsum([md.row_group(g).num_rows for g in range(md.num_row_groups)])])
        cam = t.column(CAMERA).to_numpy()
        key_ts = t.column(TS).to_numpy()
        pose_ts = t.column(CAM_POSE_TS).to_numpy(zero_copy_only=False) if CAM_POSE_TS in cols else None
        out: dict[str, list[CameraRecord]] = {}
        for i in idx.tolist():
            cid = int(cam[i])
            if cid not in cal:
                raise SourceError(f"segment {scene}: camera {cid} of {path} has no calibration in "
                                  f"{self.component_path('camera_calibration', scene)}")
            c = cal[cid]
            stamp = int(key_ts[i])
            if pose_ts is not None and np.isfinite(pose_ts[i]) and pose_ts[i] > 0:
                stamp = int(round(pose_ts[i] * 1e6))
            g = int(np.searchsorted(starts, i, side="right") - 1)
            loader = functools.partial(_load_image, str(path), g, i - int(starts[g]), scene)
            kw = dict(channel=CAMERA_NAMES.get(cid, f"CAMERA_{cid}"), timestamp_us=stamp, path="",
                      intrinsic=c["K"].copy(), ego_from_camera=c["ego_from_camera"].copy(),
                      width=c["width"], height=c["height"])
            rec = WaymoCameraRecord(loader=loader, **kw) if self.lazy_images else \
                CameraRecord(data=loader(), **kw)
            out.setdefault(kw["channel"], []).append(rec)
        for recs in out.values():
            recs.sort(key=lambda r: r.timestamp_us)
        return out

    # ---------------------------------------------------------------- map
    def map_raster(self, scene: str, world_from_ego: np.ndarray, grid) -> np.ndarray | None:
        """Waymo v2 perception components carry no map features that ogmkit rasterizes: always None."""
        return None
