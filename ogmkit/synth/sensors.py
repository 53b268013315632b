"""Simulated sensors: a spinning LiDAR like nuScenes' LIDAR_TOP and six flat-shaded cameras.

Poses: the ego frame follows nuScenes (origin at the rear axle on the ground, x forward, y left,
z up). The ego sits on the terrain: its z is the ground height and its pitch and roll follow the
ground slope, so on hills the LiDAR sees the ground tilted, as real data does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .raycast import HIT_GROUND, HIT_NONE, build_buckets, cast_rays
from .world import SURF_TO_CLASS, BoxSet, World

N_BINS = 2048


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) unit quaternion of a rotation matrix (w >= 0)."""
    from pyquaternion import Quaternion
    q = Quaternion(matrix=R, atol=1e-6, rtol=1e-6).normalised
    q = np.array([q.w, q.x, q.y, q.z])
    return q if q[0] >= 0 else -q


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ego_pose_matrix(world: World, x: float, y: float, yaw: float) -> np.ndarray:
    """4x4 world_from_ego on the terrain: z from the ground, pitch/roll from its gradient."""
    gx, gy = world.ground_gradient(np.array([x]), np.array([y]))
    g_fwd = gx[0] * np.cos(yaw) + gy[0] * np.sin(yaw)
    g_left = -gx[0] * np.sin(yaw) + gy[0] * np.cos(yaw)
    pitch = -np.arctan(g_fwd)
    roll = np.arctan(g_left)
    T = np.eye(4)
    T[:3, :3] = rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)
    T[:3, 3] = (x, y, float(world.ground_height(np.array([x]), np.array([y]), with_curb=False)[0]))
    return T


@dataclass(frozen=True)
class LidarSpec:
    """nuScenes LIDAR_TOP (Velodyne HDL-32E): 32 beams, +10.67 to -30.67 deg, 20 Hz."""

    n_beams: int = 32
    elev_min_deg: float = -30.67
    elev_max_deg: float = 10.67
    n_azimuth: int = 1085
    max_range_m: float = 70.0
    min_range_m: float = 1.0
    range_noise_m: float = 0.015
    dropout: float = 0.015
    translation: tuple = (0.943713, 0.0, 1.84023)   #: in the ego frame
    yaw_deg: float = -90.0                           #: sensor x points to the ego's right

    def sensor_from_ego_rotation(self) -> np.ndarray:
        return rot_z(np.radians(self.yaw_deg))

    def ego_from_sensor(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.sensor_from_ego_rotation()
        T[:3, 3] = self.translation
        return T

    def directions(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions in the sensor frame (beam-major) and their ring indices."""
        el = np.radians(np.linspace(self.elev_min_deg, self.elev_max_deg, self.n_beams))
        az = np.arange(self.n_azimuth) * (2 * np.pi / self.n_azimuth)
        E, A = np.meshgrid(el, az, indexing="ij")
        d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
        ring = np.repeat(np.arange(self.n_beams), self.n_azimuth)
        return d, ring


def lidar_sweep(world: World, boxes: BoxSet, world_from_ego: np.ndarray, spec: LidarSpec, rng):
    """One sweep. Returns (points (N, 5) float32 in the sensor frame: x, y, z, intensity, ring;
    labels (N,) uint8 lidarseg classes; inst (N,) int32 agent index or -1)."""
    world_from_sensor = world_from_ego @ spec.ego_from_sensor()
    d_s, ring = spec.directions()
    R = world_from_sensor[:3, :3]
    o = world_from_sensor[:3, 3].copy()
    d_w = np.ascontiguousarray(d_s @ R.T)
    counts, items = build_buckets(o[0], o[1], boxes.params, spec.max_range_m, N_BINS)
    t, hit, _ = cast_rays(o, d_w, spec.max_range_m, boxes.params, counts, items, N_BINS,
                          world.height, world.height_res, world.surface, world.surf_res,
                          world.cfg.curb_height_m, world.max_slope, world.max_height)
    keep = (hit != HIT_NONE) & (t >= spec.min_range_m) & (rng.random(len(t)) >= spec.dropout)
    t, hit, ring, d_s = t[keep], hit[keep], ring[keep], d_s[keep]
    d_w = d_w[keep]
    ground = hit == HIT_GROUND
    hp = o + d_w * t[:, None]
    labels = np.empty(len(t), np.uint8)
    inst = np.full(len(t), -1, np.int32)
    refl = np.empty(len(t), np.float32)
    surf = world.surface_at(hp[ground, 0], hp[ground, 1])
    labels[ground] = SURF_TO_CLASS[surf]
    paint = _lookup(world.paint, hp[ground, 0], hp[ground, 1], world.surf_res)
    refl[ground] = np.where(paint, 0.9, np.where(surf == 1, 0.12, 0.25))
    bi = hit[~ground]
    labels[~ground] = boxes.cls[bi]
    inst[~ground] = boxes.inst[bi]
    refl[~ground] = boxes.reflect[bi]
    t_noisy = t + rng.normal(0.0, spec.range_noise_m, len(t))
    pts = d_s * t_noisy[:, None]
    intensity = np.clip(255 * refl * (1.2 - t / 100.0) + rng.normal(0, 2, len(t)), 0, 255).round()
    out = np.empty((len(t), 5), np.float32)
    out[:, :3] = pts
    out[:, 3] = intensity
    out[:, 4] = ring
    return out, labels, inst


def _lookup(raster, x, y, res):
    i = np.clip((y / res).astype(int), 0, raster.shape[0] - 1)
    j = np.clip((x / res).astype(int), 0, raster.shape[1] - 1)
    return raster[i, j]


@dataclass(frozen=True)
class CameraSpec:
    """One camera channel: pinhole intrinsics at the written resolution and a level mount."""

    channel: str
    yaw_deg: float
    translation: tuple
    focal_full: float            #: focal length of the real 1600 x 900 camera, pixels
    width: int = 400
    height: int = 225

    @property
    def scale(self) -> float:
        return self.width / 1600.0

    def intrinsic(self) -> np.ndarray:
        f = self.focal_full * self.scale
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1.0]])

    def ego_from_camera(self) -> np.ndarray:
        """Camera frame: x right, y down, z forward (OpenCV / nuScenes)."""
        base = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)   # columns: cam axes in a forward-facing ego frame
        T = np.eye(4)
        T[:3, :3] = rot_z(np.radians(self.yaw_deg)) @ base
        T[:3, 3] = self.translation
        return T


def nuscenes_cameras(width: int = 400, height: int = 225) -> list[CameraSpec]:
    """The six nuScenes channels with the rig's mounting positions and focal lengths (level mounts)."""
    rows = [
        ("CAM_FRONT", 0.0, (1.72, 0.005, 1.49), 1252.8),
        ("CAM_FRONT_RIGHT", -55.0, (1.58, -0.50, 1.52), 1256.7),
        ("CAM_BACK_RIGHT", -110.0, (1.06, -0.47, 1.55), 1250.0),
        ("CAM_BACK", 180.0, (0.06, 0.01, 1.57), 796.9),
        ("CAM_BACK_LEFT", 110.0, (1.05, 0.48, 1.56), 1255.0),
        ("CAM_FRONT_LEFT", 55.0, (1.58, 0.50, 1.51), 1257.9),
    ]
    return [CameraSpec(c, y, t, f, width, height) for c, y, t, f in rows]


SKY_TOP = np.array([110, 150, 210], np.float32)
SKY_HORIZON = np.array([200, 215, 230], np.float32)
SURF_COLORS = np.array([[90, 120, 70], [70, 70, 75], [160, 155, 150], [90, 125, 65]], np.float32)
SUN = np.array([0.4, 0.3, 0.86])
SUN = SUN / np.linalg.norm(SUN)
FACE_NORMALS_LOCAL = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)


def render_camera(world: World, boxes: BoxSet, world_from_ego: np.ndarray, cam: CameraSpec,
                  max_range: float = 160.0) -> np.ndarray:
    """A flat-shaded RGB image (H, W, 3) uint8 of the world from ``cam``."""
    world_from_cam = world_from_ego @ cam.ego_from_camera()
    K = cam.intrinsic()
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    d_w = np.ascontiguousarray(rays @ world_from_cam[:3, :3].T)
    o = world_from_cam[:3, 3].copy()
    counts, items = build_buckets(o[0], o[1], boxes.params, max_range, N_BINS)
    t, hit, face = cast_rays(o, d_w, max_range, boxes.params, counts, items, N_BINS,
                             world.height, world.height_res, world.surface, world.surf_res,
                             world.cfg.curb_height_m, world.max_slope, world.max_height)
    img = np.empty((len(t), 3), np.float32)
    sky = hit == HIT_NONE
    up = np.clip(d_w[sky, 2], 0, 1)[:, None]
    img[sky] = SKY_HORIZON * (1 - up) + SKY_TOP * up
    g = hit == HIT_GROUND
    hp = o + d_w[g] * t[g, None]
    surf = world.surface_at(hp[:, 0], hp[:, 1])
    col = SURF_COLORS[surf]
    paint = _lookup(world.paint, hp[:, 0], hp[:, 1], world.surf_res)
    col[paint] = (235, 235, 225)
    img[g] = col
    b = ~(sky | g)
    bi = hit[b]
    f = face[b]
    c, s = boxes.params[bi, 6], boxes.params[bi, 7]
    nl = FACE_NORMALS_LOCAL[f]
    nw = np.stack([c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1], nl[:, 2]], 1)
    shade = 0.45 + 0.55 * np.clip(nw @ SUN, 0, 1)
    img[b] = boxes.color[bi].astype(np.float32) * shade[:, None]
    # Distance haze.
    hit_any = ~sky
    fog = np.clip(t[hit_any] / max_range, 0, 1)[:, None] ** 1.5
    img[hit_any] = img[hit_any] * (1 - fog) + SKY_HORIZON * fog
    return np.clip(img, 0, 255).astype(np.uint8).reshape(cam.height, cam.width, 3)
