"""Write the synthetic world as Waymo Open Dataset v2 Parquet components (no TensorFlow needed).

Layout written (``DIR`` = ``--out``; ``<split>`` = ``training`` by default)::

    DIR/<split>/lidar/<segment>.parquet               TOP range images, returns 1 and 2 (one frame per row group)
    DIR/<split>/lidar_pose/<segment>.parquet          per-pixel vehicle pose of the TOP range image (rolling shutter)
    DIR/<split>/lidar_calibration/<segment>.parquet   TOP extrinsic and its 64 non-uniform beam inclinations
    DIR/<split>/vehicle_pose/<segment>.parquet        world_from_vehicle per frame (10 Hz)
    DIR/<split>/camera_image/<segment>.parquet        five JPEG cameras per frame (``cameras=True``)
    DIR/<split>/camera_calibration/<segment>.parquet  their intrinsics and extrinsics
    DIR/<split>/stats/<segment>.parquet               location, time of day, weather, object counts
    DIR/synth_manifest.json                           generation parameters, timings, sizes

Column names and Arrow types are those of the v2 component dataclasses of the waymo-open-dataset
package (``v2/perception/{lidar,pose,context,camera_image}.py``), e.g.
``[LiDARComponent].range_image_return1.values`` (``list<float>``) and ``.shape`` (``fixed_size_list<int32>[3]``).
``[VehiclePoseComponent].world_from_vehicle.transform`` is written as ``fixed_size_list<float>[16]``: that is
what the real component file (the package's test data, in ``../shared/data/waymo-v2``) holds, although
the dataclass declares float64.

The scene is the *same* as ``write_nuscenes``'s scene of the same index: same location, world, seed
and agent simulation (``stable_seed("scene", seed, index)``), so the ego trajectory and every agent are
identical; only the sensor rig differs. Use :meth:`WaymoSynthConfig.from_nuscenes` to mirror a
:class:`~ogmkit.synth.write_nuscenes.SynthConfig`. Timestamps use the same base, so a time ``t`` in the
scene has the same microsecond timestamp in both writers.

The TOP LiDAR model (see ``docs/waymo.md``): 64 rows x 2650 columns, 10 Hz, 75 m. Row 0 is the highest
beam; column ``c`` looks at the sensor azimuth ``(2 (W - c - 0.5) / W - 1) pi - atan2(E[1,0], E[0,0])``
(Waymo's convention: column 0 looks backwards, the azimuth decreases left to right, the centre column
looks forwards). Column ``c`` fires ``(c + 0.5) / W * 100 ms`` after the frame timestamp (the scan start)
and every column is cast from the vehicle pose at its own time (in chunks of 50 columns, 1.9 ms), so
the range image has the rolling shutter of a real spinning LiDAR; ``lidar_pose`` stores that pose per
pixel. The frame's ``vehicle_pose`` is the pose at mid-scan, as Waymo's frame pose.

Run as ``ogmkit synth waymo --out DIR`` or ``python -m ogmkit.synth.write_waymo --out DIR``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, fields
from io import BytesIO
from pathlib import Path

import numpy as np
from .._optional import optional_import

pa = optional_import("pyarrow")              # the `waymo` extra
pq = optional_import("pyarrow.parquet")

from .agents import KIND_EGO, KIND_PEDESTRIAN
from .raycast import HIT_GROUND, HIT_NONE, build_buckets, cast_rays
from .sensors import N_BINS, ego_pose_matrix, render_camera, rot_x, rot_y, rot_z
from .world import CLS_VEGETATION, LOCATIONS, TERRAIN_OF_LOCATION, BoxSet, World, stable_seed
from .write_nuscenes import BASE_TIMESTAMP_US, SynthConfig, get_world

LASER_TOP = 1                     #: v2 LaserName.TOP
CAMERA_NAMES = {1: "FRONT", 2: "FRONT_LEFT", 3: "FRONT_RIGHT", 4: "SIDE_LEFT", 5: "SIDE_RIGHT"}
GLOBAL_SHUTTER = 5                #: CameraCalibration.RollingShutterReadOutDirection
BOX_TYPE_VEHICLE, BOX_TYPE_PEDESTRIAN = 1, 2

# ----------------------------------------------------------------------------------------- schemas
_STR, _I8, _I32, _I64, _F32, _F64 = pa.string(), pa.int8(), pa.int32(), pa.int64(), pa.float32(), pa.float64()
_TRANSFORM = pa.list_(_F64, 16)
_SHAPE = pa.list_(_I32, 3)
_SEG, _TS = "key.segment_context_name", "key.frame_timestamp_micros"
_LASER, _CAMERA = "key.laser_name", "key.camera_name"


def _schema(*cols) -> pa.Schema:
    return pa.schema([pa.field(n, t) for n, t in cols])


SCHEMAS: dict[str, pa.Schema] = {
    "lidar": _schema(
        (_SEG, _STR), (_TS, _I64), (_LASER, _I8),
        ("[LiDARComponent].range_image_return1.values", pa.list_(_F32)),
        ("[LiDARComponent].range_image_return1.shape", _SHAPE),
        ("[LiDARComponent].range_image_return2.values", pa.list_(_F32)),
        ("[LiDARComponent].range_image_return2.shape", _SHAPE)),
    "lidar_pose": _schema(
        (_SEG, _STR), (_TS, _I64), (_LASER, _I8),
        ("[LiDARPoseComponent].range_image_return1.values", pa.list_(_F32)),
        ("[LiDARPoseComponent].range_image_return1.shape", _SHAPE)),
    "lidar_calibration": _schema(
        (_SEG, _STR), (_LASER, _I8),
        ("[LiDARCalibrationComponent].extrinsic.transform", _TRANSFORM),
        ("[LiDARCalibrationComponent].beam_inclination.min", _F64),
        ("[LiDARCalibrationComponent].beam_inclination.max", _F64),
        ("[LiDARCalibrationComponent].beam_inclination.values", pa.list_(_F64))),
    "vehicle_pose": _schema(
        (_SEG, _STR), (_TS, _I64),
        ("[VehiclePoseComponent].world_from_vehicle.transform", pa.list_(_F32, 16))),
    "camera_image": _schema(
        (_SEG, _STR), (_TS, _I64), (_CAMERA, _I8),
        ("[CameraImageComponent].image", pa.binary()),
        ("[CameraImageComponent].pose.transform", _TRANSFORM),
        ("[CameraImageComponent].velocity.linear_velocity.x", _F32),
        ("[CameraImageComponent].velocity.linear_velocity.y", _F32),
        ("[CameraImageComponent].velocity.linear_velocity.z", _F32),
        ("[CameraImageComponent].velocity.angular_velocity.x", _F64),
        ("[CameraImageComponent].velocity.angular_velocity.y", _F64),
        ("[CameraImageComponent].velocity.angular_velocity.z", _F64),
        ("[CameraImageComponent].pose_timestamp", _F64),
        ("[CameraImageComponent].rolling_shutter_params.shutter", _F64),
        ("[CameraImageComponent].rolling_shutter_params.camera_trigger_time", _F64),
        ("[CameraImageComponent].rolling_shutter_params.camera_readout_done_time", _F64)),
    "camera_calibration": _schema(
        (_SEG, _STR), (_CAMERA, _I8),
        *[(f"[CameraCalibrationComponent].intrinsic.{k}", _F64)
          for k in ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3")],
        ("[CameraCalibrationComponent].extrinsic.transform", _TRANSFORM),
        ("[CameraCalibrationComponent].width", _I32),
        ("[CameraCalibrationComponent].height", _I32),
        ("[CameraCalibrationComponent].rolling_shutter_direction", _I8)),
    "stats": _schema(
        (_SEG, _STR), (_TS, _I64),
        ("[StatsComponent].time_of_day", _STR),
        ("[StatsComponent].location", _STR),
        ("[StatsComponent].weather", _STR),
        ("[StatsComponent].lidar_object_counts.types", pa.list_(_I8)),
        ("[StatsComponent].lidar_object_counts.counts", pa.list_(_I32)),
        ("[StatsComponent].camera_object_counts.types", pa.list_(_I8)),
        ("[StatsComponent].camera_object_counts.counts", pa.list_(_I32))),
}


# ----------------------------------------------------------------------------------------- sensors
@dataclass(frozen=True)
class WaymoLidarSpec:
    """A Waymo-like TOP LiDAR: 64 non-uniform beams from -17.6 to +2.4 degrees, 2650 columns, 10 Hz."""

    n_beams: int = 64
    n_columns: int = 2650
    rate_hz: float = 10.0
    incl_min_deg: float = -17.6       #: lowest beam centre
    incl_max_deg: float = 2.4         #: highest beam centre
    spacing_ratio: float = 3.0        #: bottom beam gap / top beam gap (denser near the horizon)
    max_range_m: float = 75.0
    min_range_m: float = 0.5
    range_noise_m: float = 0.015
    dropout: float = 0.005
    translation: tuple = (1.43, 0.0, 2.184)   #: in the vehicle frame, roughly Waymo's TOP mount
    yaw_deg: float = 148.0            #: a large mounting yaw (the range image columns do not depend on it)
    pitch_deg: float = 0.12
    roll_deg: float = -0.08
    chunk_columns: int = 50           #: columns cast from one pose (2650 / 50 = 53 chunks, 1.9 ms each)
    return2_fraction: float = 0.5     #: share of vegetation first returns with a second (ground) return

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def inclinations(self) -> np.ndarray:
        """Beam inclinations (radians) in calibration order: ascending, as Waymo stores them."""
        n = self.n_beams
        w = 1.0 + (self.spacing_ratio - 1.0) * np.arange(n - 1) / max(n - 2, 1)   # gaps from the top down
        gaps = w / w.sum() * np.radians(self.incl_max_deg - self.incl_min_deg)
        desc = np.radians(self.incl_max_deg) - np.concatenate([[0.0], np.cumsum(gaps)])
        desc[-1] = np.radians(self.incl_min_deg)
        return desc[::-1].copy()

    def inclination_bounds(self) -> tuple[float, float]:
        """``beam_inclination.min/max``: the outer edges of the lowest and highest beams."""
        v = self.inclinations()
        return float(v[0] - (v[1] - v[0]) / 2), float(v[-1] + (v[-1] - v[-2]) / 2)

    def extrinsic(self) -> np.ndarray:
        """4x4 vehicle_from_lidar."""
        T = np.eye(4)
        T[:3, :3] = rot_z(np.radians(self.yaw_deg)) @ rot_y(np.radians(self.pitch_deg)) @ rot_x(np.radians(self.roll_deg))
        T[:3, 3] = self.translation
        return T

    def column_azimuths(self) -> np.ndarray:
        """(W,) sensor-frame azimuth of each column, Waymo's convention."""
        E = self.extrinsic()
        W = self.n_columns
        return (2.0 * (W - np.arange(W) - 0.5) / W - 1.0) * np.pi - np.arctan2(E[1, 0], E[0, 0])

    def column_times(self) -> np.ndarray:
        """(W,) firing time of each column after the scan start, seconds."""
        return (np.arange(self.n_columns) + 0.5) / self.n_columns * self.period_s

    def directions(self) -> np.ndarray:
        """(H, W, 3) unit ray directions in the sensor frame, row 0 = highest beam."""
        incl = self.inclinations()[::-1]
        az = self.column_azimuths()
        ci, si = np.cos(incl)[:, None], np.sin(incl)[:, None]
        return np.stack([ci * np.cos(az)[None], ci * np.sin(az)[None], np.broadcast_to(si, (len(incl), len(az)))], -1)


@dataclass(frozen=True)
class WaymoCameraSpec:
    """One Waymo camera, level mount, scaled from its full resolution. Duck-types ``sensors.CameraSpec``."""

    channel: str
    name_id: int
    yaw_deg: float
    translation: tuple
    width_full: int = 1920
    height_full: int = 1280
    focal_full: float = 2055.0
    scale: float = 0.25

    @property
    def width(self) -> int:
        return int(round(self.width_full * self.scale))

    @property
    def height(self) -> int:
        return int(round(self.height_full * self.scale))

    def intrinsic(self) -> np.ndarray:
        f = self.focal_full * self.width / self.width_full
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1.0]])

    def waymo_extrinsic(self) -> np.ndarray:
        """vehicle_from_camera with Waymo's camera frame (x forward along the lens, y left, z up)."""
        T = np.eye(4)
        T[:3, :3] = rot_z(np.radians(self.yaw_deg))
        T[:3, 3] = self.translation
        return T

    def ego_from_camera(self) -> np.ndarray:
        """vehicle_from_camera with the OpenCV camera frame (x right, y down, z forward), for rendering."""
        T = self.waymo_extrinsic()
        T[:3, :3] = T[:3, :3] @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
        return T


def waymo_cameras(scale: float = 0.25) -> list[WaymoCameraSpec]:
    """The five v2 cameras: 1920 x 1280 front ones, 1920 x 886 side ones, f = 2055 px (approximate mounts)."""
    rows = [(1, 0.0, (1.55, 0.00, 2.10), 1280), (2, 45.0, (1.50, 0.10, 2.10), 1280),
            (3, -45.0, (1.50, -0.10, 2.10), 1280), (4, 90.0, (1.40, 0.15, 2.10), 886),
            (5, -90.0, (1.40, -0.15, 2.10), 886)]
    return [WaymoCameraSpec(CAMERA_NAMES[i], i, y, t, height_full=h, scale=scale) for i, y, t, h in rows]


# ----------------------------------------------------------------------------------------- config
@dataclass
class WaymoSynthConfig:
    """What ``ogmkit synth waymo`` generates. Segment ``i`` is ``write_nuscenes``'s scene ``i`` for the same
    ``seed``, ``seconds``, ``locations``, ``world_size_m`` and ``world``."""

    n_segments: int = 2
    seconds: float = 20.0
    seed: int = 0
    split: str = "training"
    cameras: bool = True
    camera_scale: float = 0.25        #: 480 x 320 (front) and 480 x 222 (side) images
    locations: tuple = ()             #: empty: round robin over the four map names, as write_nuscenes
    world_size_m: float = 800.0
    world: str | dict = "suburb"      #: the building layout, as write_nuscenes.SynthConfig.world
    jpeg_quality: int = 90
    rolling_shutter: bool = True      #: cast every column chunk from its own pose; False: all from the frame pose
    lidar_pose: bool = True           #: write the per-pixel pose component (only meaningful with rolling_shutter)
    time_jitter_us: int = 60          #: frame timestamps jitter by up to this much, as real logs (~100 ms +- 0.1 ms)
    lidar: WaymoLidarSpec = field(default_factory=WaymoLidarSpec)

    def location_of(self, i: int) -> str:
        locs = self.locations or LOCATIONS
        return locs[i % len(locs)]

    @classmethod
    def from_nuscenes(cls, cfg: SynthConfig, **overrides) -> "WaymoSynthConfig":
        """The Waymo rendering of the scenes of a nuScenes synthetic config (same world, seeds, agents)."""
        base = dict(n_segments=cfg.n_scenes, seconds=cfg.seconds, seed=cfg.seed, cameras=cfg.cameras,
                    locations=tuple(cfg.locations), world_size_m=cfg.world_size_m, world=cfg.world,
                    jpeg_quality=cfg.jpeg_quality)
        base.update(overrides)
        return cls(**base)


def segment_name(cfg: WaymoSynthConfig, index: int) -> str:
    """A v2-style segment context name, ``<20 digits>_<start s>_<ms>_<end s>_<ms>``."""
    run = stable_seed("waymo-segment", cfg.seed, index) % 10 ** 20
    start = 100 * index                                  # the scene's base timestamp is index * 100 s
    end_ms = int(round((start + cfg.seconds) * 1000))
    return f"{run:020d}_{start}_000_{end_ms // 1000}_{end_ms % 1000:03d}"


def frame_count(cfg: WaymoSynthConfig) -> int:
    return max(1, int(round(cfg.seconds * cfg.lidar.rate_hz)))


# ----------------------------------------------------------------------------------------- helpers
def _rpy(T: np.ndarray) -> tuple[float, float, float]:
    """roll, pitch, yaw of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (Waymo's 3-2-1 convention)."""
    R = T[:3, :3]
    return (float(np.arctan2(R[2, 1], R[2, 2])), float(np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0]))),
            float(np.arctan2(R[1, 0], R[0, 0])))


def _lookup(raster, x, y, res):
    i = np.clip((y / res).astype(int), 0, raster.shape[0] - 1)
    j = np.clip((x / res).astype(int), 0, raster.shape[1] - 1)
    return raster[i, j]


def _ground_reflectance(world: World, x, y) -> np.ndarray:
    surf = world.surface_at(x, y)
    paint = _lookup(world.paint, x, y, world.surf_res)
    return np.where(paint, 0.9, np.where(surf == 1, 0.12, 0.25)).astype(np.float32)


def _list_array(flat: np.ndarray, typ: pa.DataType) -> pa.Array:
    """A one-row list array holding ``flat`` (no Python lists)."""
    return pa.ListArray.from_arrays(pa.array([0, flat.size], pa.int32()), pa.array(flat.ravel(), typ.value_type))


def _shape_array(shape) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(pa.array(np.asarray(shape, np.int32)), 3)


class _Empty:
    """Ground-only ray casting (no boxes)."""
    params = np.zeros((0, 8))
    counts = np.zeros(N_BINS + 1, np.int64)
    items = np.zeros(0, np.int64)


def _cast(world: World, o, d_w, max_range, params, counts, items):
    return cast_rays(o, np.ascontiguousarray(d_w), max_range, params, counts, items, N_BINS,
                     world.height, world.height_res, world.surface, world.surf_res,
                     world.cfg.curb_height_m, world.max_slope, world.max_height)


def lidar_frame(world: World, agents, t_start: float, cfg: WaymoSynthConfig, rng, directions=None):
    """One TOP scan starting at ``t_start`` (scene seconds).

    Returns a dict: ``ri1``, ``ri2`` (H, W, 4) float32 range images (-1 = no return), ``pixel_pose``
    (H, W, 6) float32 [roll, pitch, yaw, x, y, z] of world_from_vehicle at each pixel's time,
    ``frame_pose`` (4, 4) the vehicle pose at mid-scan, ``hit_world`` (H, W, 3) float64 exact first-return
    hits in the world frame (NaN where no return) and ``range_exact`` (H, W) their noise-free ranges.
    """
    spec = cfg.lidar
    H, W, K = spec.n_beams, spec.n_columns, spec.chunk_columns
    d_s = spec.directions() if directions is None else directions
    E = spec.extrinsic()
    col_t = spec.column_times()

    def ego_at(tsec):
        pose, _ = agents.state_at(tsec)
        return ego_pose_matrix(world, *pose[0])

    t_mid = t_start + spec.period_s / 2
    F = ego_at(t_mid)
    ri1 = np.full((H, W, 4), -1.0, np.float32)
    ri2 = np.full((H, W, 4), -1.0, np.float32)
    pix = np.empty((H, W, 6), np.float32)
    hit_world = np.full((H, W, 3), np.nan)
    range_exact = np.full((H, W), np.nan)
    frame_boxes = None if cfg.rolling_shutter else BoxSet.concat([world.static, agents.boxes_at(world, t_mid)])
    for c0 in range(0, W, K):
        c1 = min(W, c0 + K)
        if cfg.rolling_shutter:
            tc = t_start + float(col_t[c0:c1].mean())
            P = ego_at(tc)
            boxes = BoxSet.concat([world.static, agents.boxes_at(world, tc)])
        else:
            P, boxes = F, frame_boxes
        WS = P @ E
        o = WS[:3, 3].copy()
        d_w = d_s[:, c0:c1].reshape(-1, 3) @ WS[:3, :3].T
        counts, items = build_buckets(o[0], o[1], boxes.params, spec.max_range_m, N_BINS)
        t, hit, _ = _cast(world, o, d_w, spec.max_range_m, boxes.params, counts, items)
        keep = (hit != HIT_NONE) & (t >= spec.min_range_m) & (rng.random(len(t)) >= spec.dropout)
        rr, cc = np.divmod(np.arange(len(t)), c1 - c0)
        cc = cc + c0
        hp = o + d_w * np.where(np.isfinite(t), t, 0.0)[:, None]
        ground = hit == HIT_GROUND
        refl = np.zeros(len(t), np.float32)
        if ground.any():
            refl[ground] = _ground_reflectance(world, hp[ground, 0], hp[ground, 1])
        box = keep & ~ground
        refl[box] = boxes.reflect[hit[box]]
        t_hit = np.where(keep, t, 0.0)
        noisy = t_hit + rng.normal(0.0, spec.range_noise_m, len(t))
        inten = np.clip(refl * (1.2 - t_hit / 100.0) + rng.normal(0, 0.01, len(t)), 0.0, 1.5)
        k = np.nonzero(keep)[0]
        ri1[rr[k], cc[k], 0] = noisy[k]
        ri1[rr[k], cc[k], 1] = inten[k]
        ri1[rr[k], cc[k], 2] = 0.0
        hit_world[rr[k], cc[k]] = hp[k]
        range_exact[rr[k], cc[k]] = t[k]
        # Second return: part of the beam passes a tree crown and comes back from the ground behind it.
        veg = np.nonzero(box & (boxes.cls[np.maximum(hit, 0)] == CLS_VEGETATION)
                         & (rng.random(len(t)) < spec.return2_fraction))[0]
        if len(veg):
            t2, h2, _ = _cast(world, o, d_w[veg], spec.max_range_m, _Empty.params, _Empty.counts, _Empty.items)
            ok = (h2 == HIT_GROUND) & (t2 > t[veg] + 0.3)
            v = veg[ok]
            if len(v):
                p2 = o + d_w[v] * t2[ok, None]
                ri2[rr[v], cc[v], 0] = t2[ok] + rng.normal(0.0, spec.range_noise_m, len(v))
                ri2[rr[v], cc[v], 1] = 0.3 * _ground_reflectance(world, p2[:, 0], p2[:, 1]) * (1.2 - t2[ok] / 100.0)
                ri2[rr[v], cc[v], 2] = 0.0
        pix[:, c0:c1] = np.array([*_rpy(P), *P[:3, 3]], np.float32)
    return dict(ri1=ri1, ri2=ri2, pixel_pose=pix, frame_pose=F, hit_world=hit_world, range_exact=range_exact)


def _camera_time_offset(cam: WaymoCameraSpec, spec: WaymoLidarSpec) -> float:
    """When the TOP LiDAR sweeps across the camera's optical axis (cameras are triggered by the spin)."""
    psi = (np.radians(cam.yaw_deg) + np.pi) % (2 * np.pi) - np.pi
    return float(spec.period_s * (np.pi - psi) / (2 * np.pi))


def _velocity(agents, world, tsec, dt=0.02):
    """Linear (m/s) and angular (rad/s) velocity of the vehicle in the global frame at ``tsec``."""
    def T(t):
        pose, _ = agents.state_at(t)
        return ego_pose_matrix(world, *pose[0])
    A, B = T(tsec - dt), T(tsec + dt)
    v = (B[:3, 3] - A[:3, 3]) / (2 * dt)
    Wm = (B[:3, :3] @ A[:3, :3].T - np.eye(3)) / (2 * dt)
    w = np.array([Wm[2, 1] - Wm[1, 2], Wm[0, 2] - Wm[2, 0], Wm[1, 0] - Wm[0, 1]]) / 2
    return v, w


class _Writer:
    """One Parquet file of a component, written row group by row group."""

    def __init__(self, path: Path, component: str):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.schema = SCHEMAS[component]
        # Non-compliant list naming (child "item"), as the real v2 files written by Arrow 10 have.
        self.w = pq.ParquetWriter(path, self.schema, compression="zstd", use_compliant_nested_type=False)

    def write(self, columns: dict):
        arrays = []
        for f in self.schema:
            v = columns[f.name]
            arrays.append(v if isinstance(v, pa.Array) else pa.array(v, f.type))
        self.w.write_table(pa.Table.from_arrays(arrays, schema=self.schema))

    def close(self):
        self.w.close()


def generate_segment(root: Path, cfg: WaymoSynthConfig, index: int, progress=None, debug=None) -> dict:
    """Simulate scene ``index`` and write its seven component files under ``root/<split>``.

    ``debug(segment, frame_index, info)`` (optional) receives :func:`lidar_frame`'s dict plus
    ``timestamp_us``, for tests that compare the written range images with the exact ray hits.
    """
    t_begin = time.perf_counter()
    location = cfg.location_of(index)
    world = get_world(location, cfg.seed, cfg.world_size_m, cfg.world)
    scene_seed = stable_seed("scene", cfg.seed, index)
    from .agents import simulate
    agents = simulate(world, scene_seed, cfg.seconds)
    seg = segment_name(cfg, index)
    rng = np.random.default_rng(stable_seed("waymo-lidar", cfg.seed, index))
    jit = np.random.default_rng(stable_seed("waymo-jitter", cfg.seed, index))
    base_ts = BASE_TIMESTAMP_US + index * 100_000_000
    n = frame_count(cfg)
    spec = cfg.lidar
    H, W = spec.n_beams, spec.n_columns
    split = root / cfg.split
    cams = waymo_cameras(cfg.camera_scale) if cfg.cameras else []
    d_s = spec.directions()
    w_lidar = _Writer(split / "lidar" / f"{seg}.parquet", "lidar")
    w_pose = _Writer(split / "lidar_pose" / f"{seg}.parquet", "lidar_pose") if cfg.lidar_pose else None
    w_cam = _Writer(split / "camera_image" / f"{seg}.parquet", "camera_image") if cams else None
    poses, stamps, stats = [], [], []
    n_points = []
    n_agents = dict(veh=int(((agents.kind != KIND_EGO) & (agents.kind != KIND_PEDESTRIAN)).sum()),
                    ped=int((agents.kind == KIND_PEDESTRIAN).sum()))
    try:
        for k in range(n):
            jitter = int(jit.integers(-cfg.time_jitter_us, cfg.time_jitter_us + 1)) if (k and cfg.time_jitter_us) else 0
            ts = base_ts + k * int(round(1e6 / spec.rate_hz)) + jitter
            t0 = (ts - base_ts) / 1e6
            fr = lidar_frame(world, agents, t0, cfg, rng, d_s)
            n_points.append(int((fr["ri1"][..., 0] > 0).sum() + (fr["ri2"][..., 0] > 0).sum()))
            key = {_SEG: [seg], _TS: [ts], _LASER: [LASER_TOP]}
            w_lidar.write({**key,
                           "[LiDARComponent].range_image_return1.values": _list_array(fr["ri1"], pa.list_(_F32)),
                           "[LiDARComponent].range_image_return1.shape": _shape_array((H, W, 4)),
                           "[LiDARComponent].range_image_return2.values": _list_array(fr["ri2"], pa.list_(_F32)),
                           "[LiDARComponent].range_image_return2.shape": _shape_array((H, W, 4))})
            if w_pose is not None:
                w_pose.write({**key,
                              "[LiDARPoseComponent].range_image_return1.values":
                                  _list_array(fr["pixel_pose"], pa.list_(_F32)),
                              "[LiDARPoseComponent].range_image_return1.shape": _shape_array((H, W, 6))})
            poses.append(fr["frame_pose"].astype(np.float32).ravel())
            stamps.append(ts)
            stats.append(ts)
            if debug is not None:
                debug(seg, k, dict(fr, timestamp_us=ts))
            del fr
            if w_cam is not None:
                _write_cameras(w_cam, world, agents, cams, cfg, seg, ts, base_ts, t0)
            if progress is not None:
                progress(seg, k + 1, n)
    finally:
        for w in (w_lidar, w_pose, w_cam):
            if w is not None:
                w.close()
    # Per-segment components, one row group each.
    _write_table(split / "vehicle_pose" / f"{seg}.parquet", "vehicle_pose", {
        _SEG: [seg] * n, _TS: stamps,
        "[VehiclePoseComponent].world_from_vehicle.transform":
            pa.FixedSizeListArray.from_arrays(pa.array(np.concatenate(poses), _F32), 16)})
    lo, hi = spec.inclination_bounds()
    _write_table(split / "lidar_calibration" / f"{seg}.parquet", "lidar_calibration", {
        _SEG: [seg], _LASER: [LASER_TOP],
        "[LiDARCalibrationComponent].extrinsic.transform": [spec.extrinsic().ravel().tolist()],
        "[LiDARCalibrationComponent].beam_inclination.min": [lo],
        "[LiDARCalibrationComponent].beam_inclination.max": [hi],
        "[LiDARCalibrationComponent].beam_inclination.values": [spec.inclinations().tolist()]})
    counts = [[BOX_TYPE_VEHICLE, BOX_TYPE_PEDESTRIAN]] * n, [[n_agents["veh"], n_agents["ped"]]] * n
    _write_table(split / "stats" / f"{seg}.parquet", "stats", {
        _SEG: [seg] * n, _TS: stats, "[StatsComponent].time_of_day": ["Day"] * n,
        "[StatsComponent].location": [location] * n, "[StatsComponent].weather": ["sunny"] * n,
        "[StatsComponent].lidar_object_counts.types": counts[0],
        "[StatsComponent].lidar_object_counts.counts": counts[1],
        "[StatsComponent].camera_object_counts.types": counts[0],
        "[StatsComponent].camera_object_counts.counts": counts[1]})
    if cams:
        cols = {_SEG: [seg] * len(cams), _CAMERA: [c.name_id for c in cams]}
        Ks = [c.intrinsic() for c in cams]
        for name, val in (("f_u", [K[0, 0] for K in Ks]), ("f_v", [K[1, 1] for K in Ks]),
                          ("c_u", [K[0, 2] for K in Ks]), ("c_v", [K[1, 2] for K in Ks])):
            cols[f"[CameraCalibrationComponent].intrinsic.{name}"] = val
        for name in ("k1", "k2", "p1", "p2", "k3"):
            cols[f"[CameraCalibrationComponent].intrinsic.{name}"] = [0.0] * len(cams)
        cols["[CameraCalibrationComponent].extrinsic.transform"] = [c.waymo_extrinsic().ravel().tolist() for c in cams]
        cols["[CameraCalibrationComponent].width"] = [c.width for c in cams]
        cols["[CameraCalibrationComponent].height"] = [c.height for c in cams]
        cols["[CameraCalibrationComponent].rolling_shutter_direction"] = [GLOBAL_SHUTTER] * len(cams)
        _write_table(split / "camera_calibration" / f"{seg}.parquet", "camera_calibration", cols)
    return dict(name=seg, index=index, location=location, terrain=TERRAIN_OF_LOCATION[location], frames=n,
                nuscenes_scene=f"synth-{index:04d}", mean_points_per_frame=float(np.mean(n_points)),
                seconds=round(time.perf_counter() - t_begin, 2))


def _write_cameras(w_cam, world, agents, cams, cfg, seg, ts, base_ts, t0):
    from PIL import Image

    def ego_at(tsec):
        pose, _ = agents.state_at(tsec)
        return ego_pose_matrix(world, *pose[0])

    for cam in cams:
        tc = t0 + _camera_time_offset(cam, cfg.lidar)
        T = ego_at(tc)
        boxes = BoxSet.concat([world.static, agents.boxes_at(world, tc)])
        img = render_camera(world, boxes, T, cam)
        buf = BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=cfg.jpeg_quality)
        v, w = _velocity(agents, world, tc)
        t_abs = base_ts / 1e6 + tc
        shutter = 0.005
        w_cam.write({_SEG: [seg], _TS: [ts], _CAMERA: [cam.name_id],
                     "[CameraImageComponent].image": [buf.getvalue()],
                     "[CameraImageComponent].pose.transform": [T.ravel().tolist()],
                     "[CameraImageComponent].velocity.linear_velocity.x": [v[0]],
                     "[CameraImageComponent].velocity.linear_velocity.y": [v[1]],
                     "[CameraImageComponent].velocity.linear_velocity.z": [v[2]],
                     "[CameraImageComponent].velocity.angular_velocity.x": [w[0]],
                     "[CameraImageComponent].velocity.angular_velocity.y": [w[1]],
                     "[CameraImageComponent].velocity.angular_velocity.z": [w[2]],
                     "[CameraImageComponent].pose_timestamp": [t_abs],
                     "[CameraImageComponent].rolling_shutter_params.shutter": [shutter],
                     "[CameraImageComponent].rolling_shutter_params.camera_trigger_time": [t_abs - shutter / 2],
                     "[CameraImageComponent].rolling_shutter_params.camera_readout_done_time": [t_abs + shutter / 2]})


def _write_table(path: Path, component: str, columns: dict):
    w = _Writer(path, component)
    try:
        w.write(columns)
    finally:
        w.close()


def generate_waymo(out_dir: str | Path, n_segments: int = 2, seconds: float = 20.0, seed: int = 0,
                   cameras: bool = True, locations: tuple = (), *, config: WaymoSynthConfig | None = None,
                   indices=None, workers: int = 1, overwrite: bool = False, progress=None, debug=None) -> dict:
    """Generate Waymo v2 components at ``out_dir``; returns the manifest (also written as JSON).

    ``config`` (e.g. ``WaymoSynthConfig.from_nuscenes(nuscenes_cfg)``) replaces the keyword parameters;
    ``indices`` picks scene indices (default ``range(n_segments)``), so ``indices=[3]`` renders the
    nuScenes writer's scene 3 alone. ``debug`` is passed to :func:`generate_segment` (single process only).
    """
    cfg = config or WaymoSynthConfig(n_segments=n_segments, seconds=seconds, seed=seed, cameras=cameras,
                                     locations=tuple(locations))
    for loc in cfg.locations:
        if loc not in LOCATIONS:
            raise ValueError(f"unknown location {loc!r}; choose from {', '.join(LOCATIONS)}")
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} exists and is not empty; pass overwrite=True (--overwrite) to replace it")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    t0 = time.perf_counter()
    idx = list(range(cfg.n_segments) if indices is None else indices)
    if workers > 1 and len(idx) > 1 and debug is None:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            futs = [ex.submit(generate_segment, tmp, cfg, i) for i in idx]
            segs = []
            for f in futs:
                segs.append(f.result())
                if progress is not None:
                    progress(segs[-1]["name"], segs[-1]["frames"], segs[-1]["frames"])
    else:
        segs = [generate_segment(tmp, cfg, i, progress, debug) for i in idx]
    size = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file())
    conf = {f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name != "lidar"}
    conf["lidar"] = asdict(cfg.lidar)
    manifest = dict(generator="ogmkit.synth.write_waymo", config=conf, workers=workers, segments=segs,
                    split=cfg.split, total_seconds=round(time.perf_counter() - t0, 2), bytes=size,
                    mean_points_per_frame=float(np.mean([s["mean_points_per_frame"] for s in segs])))
    with open(tmp / "synth_manifest.json", "w") as f:
        json.dump(manifest, f, indent=2, default=list)
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return manifest


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--segments", type=int, default=2)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default="training")
    p.add_argument("--no-cameras", action="store_true")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    cfg = WaymoSynthConfig(n_segments=a.segments, seconds=a.seconds, seed=a.seed, split=a.split,
                           cameras=not a.no_cameras)
    m = generate_waymo(a.out, config=cfg, workers=a.workers, overwrite=a.overwrite)
    print(json.dumps({k: m[k] for k in ("total_seconds", "bytes", "mean_points_per_frame")}))


if __name__ == "__main__":
    main()
