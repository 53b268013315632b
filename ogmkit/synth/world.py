"""A procedural driving world: road network, terrain, static scenery and moving agents.

Everything is expressed in one global frame (metres, x east, y north, z up), with the map origin at
the lower-left corner of a square of ``size_m`` metres, as nuScenes' global frame is.

The world is built from a seed and a *location*. Each of the four nuScenes map names is a location
with its own city (one world per location, shared by all scenes recorded there), so every scene of a
location is consistent with that location's map expansion file. Terrain family per location:

============================  ==========================================================
location                      terrain
============================  ==========================================================
``boston-seaport``            flat (gentle bumps of a few cm, curbs)
``singapore-onenorth``        sloped: a 3-6 % grade plus rolling hills of 1.5-3 m
``singapore-hollandvillage``  hilly: hills of 3-5 m, no overall grade
``singapore-queenstown``      flat with stronger bumps (10-20 cm)
============================  ==========================================================

Geometry that sensors see is of two kinds, both cheap to intersect exactly:

* the ground: a smooth height raster (bilinear) plus a curb step on every cell that is not road;
* oriented boxes (yaw only): buildings, walls, poles, tree trunks and crowns, bushes, parked and
  moving vehicles, pedestrians.

Agents: vehicles follow lane centrelines with the intelligent driver model (IDM), slow for curves
and choose at random between left, straight and right at every intersection, so the future is
multi-modal. Pedestrians walk along sidewalks; some cross at the pedestrian crossings.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import hashlib

import numpy as np
from scipy import ndimage

# nuScenes-lidarseg category indices (the official 32-class table; see write_nuscenes.CATEGORIES).
CLS_NOISE = 0
CLS_PEDESTRIAN = 2
CLS_BARRIER = 9
CLS_BUS = 16
CLS_CAR = 17
CLS_TRUCK = 23
CLS_DRIVEABLE = 24
CLS_SIDEWALK = 26
CLS_TERRAIN = 27
CLS_MANMADE = 28
CLS_VEGETATION = 30

# Surface classes of the ground raster.
SURF_OFF, SURF_ROAD, SURF_SIDEWALK, SURF_TERRAIN = 0, 1, 2, 3
SURF_TO_CLASS = np.array([CLS_TERRAIN, CLS_DRIVEABLE, CLS_SIDEWALK, CLS_TERRAIN], dtype=np.uint8)

LOCATIONS = ("boston-seaport", "singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown")
TERRAIN_OF_LOCATION = {
    "boston-seaport": "flat",
    "singapore-onenorth": "sloped",
    "singapore-hollandvillage": "hilly",
    "singapore-queenstown": "bumpy",
}


def stable_seed(*parts) -> int:
    """A seed derived from arbitrary parts, stable across processes (unlike ``hash``)."""
    h = hashlib.sha256("|".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(h[:8], "little")


#: named building layouts (``WorldConfig`` overrides): ``suburb`` is the default; in ``downtown`` the
#: buildings front the sidewalk with narrow gaps, so what lies beyond the kerb is walls and the
#: shadows behind them, and the map's drivable area says where the street opens up ahead.
WORLD_STYLES = {
    "suburb": {},
    "downtown": {"building_setback_m": (0.6, 1.2), "building_gap_m": (0.8, 3.0), "building_share": 0.9,
                 "wall_share": 0.08, "packed_lots": True},
}


def world_overrides(style) -> dict:
    """``WorldConfig`` overrides from a style name of :data:`WORLD_STYLES` or a dict of fields."""
    if isinstance(style, str):
        if style not in WORLD_STYLES:
            raise ValueError(f"unknown world style {style!r}; choose from {', '.join(WORLD_STYLES)}")
        return dict(WORLD_STYLES[style])
    fields = set(WorldConfig.__dataclass_fields__) - {"location", "seed", "size_m"}
    bad = sorted(set(style) - fields)
    if bad:
        raise ValueError(f"unknown WorldConfig field(s) {bad}; the world takes {sorted(fields)}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in style.items()}


@dataclass(frozen=True)
class WorldConfig:
    """Parameters of one location's city. Lengths in metres, speeds in m/s."""

    location: str = "boston-seaport"
    seed: int = 0
    size_m: float = 800.0               #: side of the square world
    surface_res_m: float = 0.25         #: resolution of the surface-class raster
    height_res_m: float = 0.5           #: resolution of the smooth height raster
    block_m: float = 115.0              #: mean spacing of intersections
    node_jitter_m: float = 10.0
    lane_width_m: float = 3.5           #: one driving lane per direction
    parking_width_m: float = 2.5        #: a parking strip on each side, part of the drivable area
    sidewalk_width_m: float = 3.0
    curb_height_m: float = 0.15
    curve_fraction: float = 0.35        #: fraction of roads that are curved
    drop_edge_fraction: float = 0.12    #: removed roads, which leave T-junctions
    crossing_width_m: float = 3.0
    #: how far buildings stand back from the sidewalk's outer edge (uniform range)
    building_setback_m: tuple = (1.5, 6.0)
    #: the gap left after a building before the next lot along a road (uniform range)
    building_gap_m: tuple = (3.0, 12.0)
    building_share: float = 0.6         #: lots that are buildings ...
    wall_share: float = 0.2             #: ... walls or hedges (the rest stay empty)
    #: lots side by side: each starts where the previous gap ends and is checked by its own cells. The
    #: default puts a lot's centre there (a long lot after a short one overlaps it and is dropped) and
    #: checks its axis-aligned box (which keeps a rotated lot off a sidewalk it should front); it stays
    #: the default because it keeps the worlds generated before
    packed_lots: bool = False

    def __post_init__(self):
        for name in ("building_setback_m", "building_gap_m"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"WorldConfig.{name} must be a range 0 <= low <= high, got {getattr(self, name)!r}")
        if not (0 <= self.building_share and 0 <= self.wall_share and self.building_share + self.wall_share <= 1):
            raise ValueError("WorldConfig.building_share and wall_share must be >= 0 and sum to at most 1, "
                             f"got {self.building_share} and {self.wall_share}")

    @property
    def terrain(self) -> str:
        return TERRAIN_OF_LOCATION[self.location]

    @property
    def road_half_m(self) -> float:
        return self.lane_width_m + self.parking_width_m


@dataclass
class Lane:
    """A directed lane (or an intersection connector), densely sampled."""

    xy: np.ndarray                 #: (N, 2) centreline, 0.5 m spacing, in driving direction
    s: np.ndarray                  #: (N,) arc length
    edge: int                      #: road index, -1 for connectors
    node_from: int
    node_to: int
    is_connector: bool
    outgoing: list = field(default_factory=list)
    incoming: list = field(default_factory=list)
    turn: str = "straight"


@dataclass
class BoxSet:
    """Oriented boxes (yaw only). ``params`` columns: cx, cy, z0, z1, half_length, half_width, cos, sin."""

    params: np.ndarray        #: (N, 8) float64
    cls: np.ndarray           #: (N,) uint8 lidarseg class
    inst: np.ndarray          #: (N,) int32 agent index (-1 for scenery)
    color: np.ndarray         #: (N, 3) uint8 base colour for cameras
    reflect: np.ndarray       #: (N,) float32 lidar reflectivity in [0, 1]

    @staticmethod
    def empty() -> "BoxSet":
        return BoxSet(np.zeros((0, 8)), np.zeros(0, np.uint8), np.zeros(0, np.int32),
                      np.zeros((0, 3), np.uint8), np.zeros(0, np.float32))

    @staticmethod
    def concat(sets) -> "BoxSet":
        sets = [s for s in sets if len(s.params)]
        if not sets:
            return BoxSet.empty()
        return BoxSet(np.concatenate([s.params for s in sets]), np.concatenate([s.cls for s in sets]),
                      np.concatenate([s.inst for s in sets]), np.concatenate([s.color for s in sets]),
                      np.concatenate([s.reflect for s in sets]))

    def __len__(self):
        return len(self.params)


def make_boxes(cx, cy, z0, height, length, width, yaw, cls, inst, color, reflect) -> BoxSet:
    n = len(np.atleast_1d(cx))
    f = lambda a: np.broadcast_to(np.asarray(a, dtype=np.float64), (n,))  # noqa: E731
    yaw = f(yaw)
    params = np.stack([f(cx), f(cy), f(z0), f(z0) + f(height), f(length) / 2, f(width) / 2,
                       np.cos(yaw), np.sin(yaw)], axis=1)
    return BoxSet(params, np.broadcast_to(np.asarray(cls, np.uint8), (n,)).copy(),
                  np.broadcast_to(np.asarray(inst, np.int32), (n,)).copy(),
                  np.broadcast_to(np.asarray(color, np.uint8), (n, 3)).copy(),
                  np.broadcast_to(np.asarray(reflect, np.float32), (n,)).copy())


def _resample(poly: np.ndarray, step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    si = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(si, s, poly[:, 0]), np.interp(si, s, poly[:, 1])], axis=1), si


def _bezier(p0, p1, p2, p3, n=64):
    t = np.linspace(0, 1, n)[:, None]
    return ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3


def _offset(poly: np.ndarray, d: float) -> np.ndarray:
    """Offset a polyline to its left by d metres."""
    tang = np.gradient(poly, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True) + 1e-12
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    return poly + d * normal


def _cut(poly: np.ndarray, s: np.ndarray, s0: float, s1: float) -> np.ndarray:
    keep = (s > s0) & (s < s1)
    pts = [np.array([np.interp(s0, s, poly[:, 0]), np.interp(s0, s, poly[:, 1])])]
    pts += list(poly[keep])
    pts.append(np.array([np.interp(s1, s, poly[:, 0]), np.interp(s1, s, poly[:, 1])]))
    return np.array(pts)


class World:
    """One location's city. Build with ``World(WorldConfig(...))``; construction is deterministic."""

    def __init__(self, cfg: WorldConfig):
        self.cfg = cfg
        self.rng = np.random.default_rng(stable_seed("world", cfg.location, cfg.seed))
        self._build_roads()
        self._build_rasters()
        self._build_lanes()
        self._build_crossings()
        self._build_scenery()

    # ------------------------------------------------------------------ roads
    def _build_roads(self):
        cfg, rng = self.cfg, self.rng
        n = int(cfg.size_m // cfg.block_m)
        margin = (cfg.size_m - (n - 1) * cfg.block_m) / 2
        gx = margin + cfg.block_m * np.arange(n)
        nodes = np.stack(np.meshgrid(gx, gx, indexing="xy"), axis=-1).reshape(-1, 2)
        nodes = nodes + rng.uniform(-cfg.node_jitter_m, cfg.node_jitter_m, nodes.shape)
        self.nodes = nodes
        idx = np.arange(n * n).reshape(n, n)  # idx[row (y), col (x)]
        edges = []
        for r in range(n):
            for c in range(n):
                if c + 1 < n:
                    edges.append((idx[r, c], idx[r, c + 1]))
                if r + 1 < n:
                    edges.append((idx[r, c], idx[r + 1, c]))
        # Drop a few roads (never around the central nodes, never disconnecting a node).
        centre = np.array([cfg.size_m / 2, cfg.size_m / 2])
        deg = np.zeros(len(nodes), int)
        for a, b in edges:
            deg[a] += 1
            deg[b] += 1
        kept = []
        for e in rng.permutation(len(edges)):
            a, b = edges[e]
            mid = (nodes[a] + nodes[b]) / 2
            central = np.linalg.norm(mid - centre) < 1.2 * cfg.block_m
            if (not central and rng.random() < cfg.drop_edge_fraction and deg[a] > 2 and deg[b] > 2):
                deg[a] -= 1
                deg[b] -= 1
                continue
            kept.append(edges[e])
        kept.sort()
        self.edges = kept
        # Centrelines: straight or a cubic Bezier bulging sideways (a curve), 0.5 m sampling.
        self.edge_xy, self.edge_s = [], []
        for a, b in kept:
            p0, p3 = nodes[a], nodes[b]
            d = p3 - p0
            L = np.linalg.norm(d)
            u = d / L
            nrm = np.array([-u[1], u[0]])
            if rng.random() < cfg.curve_fraction:
                bulge = rng.choice([-1, 1]) * rng.uniform(0.12, 0.22) * L
                # Leave and enter the nodes straight (within the intersection) then curve.
                p1 = p0 + u * 0.3 * L + nrm * bulge
                p2 = p3 - u * 0.3 * L + nrm * bulge
                q0, q3 = p0 + u * 14.0, p3 - u * 14.0
                curve = _bezier(q0, p1, p2, q3, 96)
                poly = np.vstack([p0, curve, p3])
            else:
                poly = np.stack([p0, p3])
            xy, s = _resample(poly, 0.5)
            self.edge_xy.append(xy)
            self.edge_s.append(s)
        # Degree of every node (3 = T-junction, 4 = 4-way).
        self.node_degree = np.zeros(len(nodes), int)
        for a, b in kept:
            self.node_degree[a] += 1
            self.node_degree[b] += 1

    # ---------------------------------------------------------------- rasters
    def _build_rasters(self):
        cfg, rng = self.cfg, self.rng
        res = cfg.surface_res_m
        n = int(round(cfg.size_m / res))
        self.surf_res, self.surf_n = res, n
        # Rasterise centrelines, then the exact Euclidean distance to the nearest centreline.
        mask = np.ones((n, n), bool)
        for xy in self.edge_xy:
            dense, _ = _resample(xy, res * 0.5)
            ij = np.clip((dense / res).astype(int), 0, n - 1)
            mask[ij[:, 1], ij[:, 0]] = False
        dist = ndimage.distance_transform_edt(mask).astype(np.float32) * res
        self.centre_dist = dist
        surf = np.full((n, n), SURF_TERRAIN, np.uint8)
        surf[dist <= cfg.road_half_m + cfg.sidewalk_width_m] = SURF_SIDEWALK
        surf[dist <= cfg.road_half_m] = SURF_ROAD
        self.surface = surf                        # [row = y / res, col = x / res]
        # Smooth height field: grade + hills + bumps.
        hres = cfg.height_res_m
        hn = int(round(cfg.size_m / hres)) + 2
        ys, xs = np.mgrid[0:hn, 0:hn].astype(np.float64) * hres
        terrain = cfg.terrain
        h = np.zeros((hn, hn))
        if terrain == "sloped":
            ang = rng.uniform(0, 2 * np.pi)
            grade = rng.uniform(0.03, 0.06)
            h += grade * ((xs - cfg.size_m / 2) * np.cos(ang) + (ys - cfg.size_m / 2) * np.sin(ang))
            amp, lam = rng.uniform(1.5, 3.0), rng.uniform(180, 260)
            h += amp * np.sin(2 * np.pi * xs / lam + rng.uniform(0, 6)) * np.cos(2 * np.pi * ys / (lam * 1.3))
        elif terrain == "hilly":
            for _ in range(3):
                amp, lam = rng.uniform(3.0, 5.0) / 3, rng.uniform(150, 300)
                ang = rng.uniform(0, np.pi)
                h += amp * np.sin(2 * np.pi * (xs * np.cos(ang) + ys * np.sin(ang)) / lam + rng.uniform(0, 6))
        bump_amp = {"flat": 0.05, "sloped": 0.08, "hilly": 0.08, "bumpy": 0.18}[terrain]
        coarse = rng.normal(size=(hn // 8 + 2, hn // 8 + 2))
        coarse = ndimage.gaussian_filter(coarse, 1.5)
        coarse /= np.abs(coarse).max() + 1e-9
        h += bump_amp * ndimage.zoom(coarse, hn / coarse.shape[0], order=3)[:hn, :hn]
        self.height = h.astype(np.float64)        # [row = y / hres, col = x / hres]
        self.height_res = hres
        gy, gx = np.gradient(self.height, hres)
        self.max_slope = float(np.sqrt(gx ** 2 + gy ** 2).max()) * 1.05 + 1e-3
        self.max_height = float(self.height.max() + cfg.curb_height_m)
        # Paint (lane markings, crossings, stop lines) filled in by _build_crossings.
        self.paint = np.zeros((n, n), bool)

    def surface_at(self, x, y):
        """Surface class (SURF_*) at points (arrays of metres)."""
        i = np.clip((np.asarray(y) / self.surf_res).astype(int), 0, self.surf_n - 1)
        j = np.clip((np.asarray(x) / self.surf_res).astype(int), 0, self.surf_n - 1)
        return self.surface[i, j]

    def ground_height(self, x, y, with_curb: bool = True):
        """Ground height (m) at points: bilinear smooth height, plus the curb off the road."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        fx, fy = x / self.height_res, y / self.height_res
        j0 = np.clip(np.floor(fx).astype(int), 0, self.height.shape[1] - 2)
        i0 = np.clip(np.floor(fy).astype(int), 0, self.height.shape[0] - 2)
        ax, ay = np.clip(fx - j0, 0, 1), np.clip(fy - i0, 0, 1)
        H = self.height
        h = ((1 - ay) * ((1 - ax) * H[i0, j0] + ax * H[i0, j0 + 1])
             + ay * ((1 - ax) * H[i0 + 1, j0] + ax * H[i0 + 1, j0 + 1]))
        if with_curb:
            h = h + self.cfg.curb_height_m * (self.surface_at(x, y) != SURF_ROAD)
        return h

    def ground_gradient(self, x, y, eps: float = 0.5):
        gx = (self.ground_height(x + eps, y, False) - self.ground_height(x - eps, y, False)) / (2 * eps)
        gy = (self.ground_height(x, y + eps, False) - self.ground_height(x, y - eps, False)) / (2 * eps)
        return gx, gy

    # ------------------------------------------------------------------ lanes
    def _node_trim(self, node: int) -> float:
        """Distance from a node's centre at which lanes end and connectors begin."""
        return self.cfg.road_half_m + 1.0 + self.cfg.crossing_width_m + 1.1

    def _build_lanes(self):
        cfg = self.cfg
        lw = cfg.lane_width_m
        self.lanes: list[Lane] = []
        # lanes_in[node] / lanes_out[node]: lane ids ending at / starting from the node.
        lanes_in = {i: [] for i in range(len(self.nodes))}
        lanes_out = {i: [] for i in range(len(self.nodes))}
        self.edge_lanes = []
        for e, (a, b) in enumerate(self.edges):
            xy, s = self.edge_xy[e], self.edge_s[e]
            ta, tb = self._node_trim(a), self._node_trim(b)
            fwd_c = _cut(xy, s, ta, s[-1] - tb)
            ids = []
            for direction in (+1, -1):
                c = fwd_c if direction > 0 else fwd_c[::-1]
                lane_xy, lane_s = _resample(_offset(c, -lw / 2), 0.5)   # right-hand traffic
                nf, nt = (a, b) if direction > 0 else (b, a)
                lid = len(self.lanes)
                self.lanes.append(Lane(lane_xy, lane_s, e, nf, nt, False))
                lanes_out[nf].append(lid)
                lanes_in[nt].append(lid)
                ids.append(lid)
            self.edge_lanes.append(ids)
        # Connectors through each intersection: every incoming lane to every outgoing lane of another road.
        for node in range(len(self.nodes)):
            for li in lanes_in[node]:
                for lo in lanes_out[node]:
                    if self.lanes[li].edge == self.lanes[lo].edge:
                        continue  # no U-turns
                    A, B = self.lanes[li].xy, self.lanes[lo].xy
                    p0, p3 = A[-1], B[0]
                    t0 = (A[-1] - A[-3]) / (np.linalg.norm(A[-1] - A[-3]) + 1e-9)
                    t1 = (B[2] - B[0]) / (np.linalg.norm(B[2] - B[0]) + 1e-9)
                    L = np.linalg.norm(p3 - p0)
                    cross = t0[0] * t1[1] - t0[1] * t1[0]
                    dot = float(t0 @ t1)
                    turn = "straight" if dot > 0.7 else ("left" if cross > 0 else "right")
                    k = 0.33 * L if turn == "straight" else 0.55 * L
                    curve = _bezier(p0, p0 + t0 * k, p3 - t1 * k, p3, 48)
                    cxy, cs = _resample(curve, 0.5)
                    cid = len(self.lanes)
                    self.lanes.append(Lane(cxy, cs, -1, node, node, True, turn=turn))
                    self.lanes[li].outgoing.append(cid)
                    self.lanes[cid].incoming.append(li)
                    self.lanes[cid].outgoing.append(lo)
                    self.lanes[lo].incoming.append(cid)
        self.lanes_in, self.lanes_out = lanes_in, lanes_out

    # -------------------------------------------------------------- crossings
    def _build_crossings(self):
        """Pedestrian crossings on every arm of every intersection, stop lines before them, paint."""
        cfg = self.cfg
        self.crossings = []   # dicts: polygon (4, 2), edge, node, centre, direction (unit, along road)
        self.stop_lines = []  # dicts: polygon (4, 2), lane id, crossing index
        for e, (a, b) in enumerate(self.edges):
            xy, s = self.edge_xy[e], self.edge_s[e]
            for node, at_start in ((a, True), (b, False)):
                if self.node_degree[node] < 3:
                    continue
                d = cfg.road_half_m + 1.0 + cfg.crossing_width_m / 2
                sd = d if at_start else s[-1] - d
                c = np.array([np.interp(sd, s, xy[:, 0]), np.interp(sd, s, xy[:, 1])])
                i = min(int(np.searchsorted(s, sd)), len(s) - 2)
                u = xy[i + 1] - xy[i]
                u /= np.linalg.norm(u)
                nrm = np.array([-u[1], u[0]])
                hw, hl = cfg.road_half_m + 0.5, cfg.crossing_width_m / 2
                poly = np.array([c - u * hl - nrm * hw, c + u * hl - nrm * hw,
                                 c + u * hl + nrm * hw, c - u * hl + nrm * hw])
                ci = len(self.crossings)
                self.crossings.append(dict(polygon=poly, edge=e, node=node, centre=c, direction=u))
                # Zebra paint: stripes along the road direction.
                self._paint_zebra(c, u, nrm, hl, cfg.road_half_m)
                # Stop line on the lane that drives into the node, just before the crossing.
                lane_id = self.edge_lanes[e][1] if at_start else self.edge_lanes[e][0]
                back = -1.0 if not at_start else 1.0   # towards the road interior
                sc = c + u * back * (hl + 0.8)
                side = -nrm if not at_start else nrm   # right-hand lane of the incoming direction
                lw = cfg.lane_width_m
                p0 = sc + side * 0.0
                p1 = sc + side * (lw + cfg.parking_width_m * 0.0)
                w = 0.25
                stop = np.array([p0 - u * w, p1 - u * w, p1 + u * w, p0 + u * w])
                self.stop_lines.append(dict(polygon=stop, lane=lane_id, crossing=ci))
                self._paint_polygon(stop)
        # Dashed centre lines, outside intersections.
        for e in range(len(self.edges)):
            xy, s = self.edge_xy[e], self.edge_s[e]
            a, b = self.edges[e]
            keep = (s > self._node_trim(a)) & (s < s[-1] - self._node_trim(b)) & ((s % 6.0) < 3.0)
            pts = xy[keep]
            if len(pts):
                self._paint_points(pts, 0.08)
                for side in (+1, -1):   # solid edge lines of the driving lanes
                    off = _offset(xy, side * cfg.lane_width_m)[keep | ((s % 6.0) >= 3.0)]
                    if len(off):
                        self._paint_points(off, 0.08)

    def _paint_points(self, pts, radius):
        res, n = self.surf_res, self.surf_n
        r = max(0, int(round(radius / res)))
        ij = np.clip((pts / res).astype(int), r, n - 1 - r)
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                self.paint[ij[:, 1] + di, ij[:, 0] + dj] = True

    def _paint_polygon(self, poly):
        from matplotlib.path import Path as MplPath
        res = self.surf_res
        lo = np.floor(poly.min(0) / res).astype(int)
        hi = np.ceil(poly.max(0) / res).astype(int)
        lo, hi = np.clip(lo, 0, self.surf_n - 1), np.clip(hi, 0, self.surf_n - 1)
        jj, ii = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
        centres = np.stack([(jj.ravel() + 0.5) * res, (ii.ravel() + 0.5) * res], 1)
        inside = MplPath(poly).contains_points(centres)
        self.paint[ii.ravel()[inside], jj.ravel()[inside]] = True

    def _paint_zebra(self, c, u, nrm, hl, half_width):
        n_stripes = int(2 * half_width / 1.0)
        for k in range(n_stripes):
            off = -half_width + (k + 0.25) * 1.0
            q = c + nrm * off
            self._paint_polygon(np.array([q - u * hl, q + u * hl, q + u * hl + nrm * 0.5, q - u * hl + nrm * 0.5]))

    # ---------------------------------------------------------------- scenery
    def _free_terrain(self, poly: np.ndarray, claimed: np.ndarray, margin_cells: int = 0) -> bool:
        """True when a footprint lies entirely on unclaimed terrain (checked on the surface raster).

        By default the footprint's axis-aligned box (grown by ``margin_cells``) is checked, which is
        conservative for rotated footprints; with ``WorldConfig.packed_lots`` only the cells of the
        rectangle itself grown by the margin, so lots can front a sidewalk that is not axis-aligned."""
        res, n = self.surf_res, self.surf_n
        lo = np.floor(poly.min(0) / res).astype(int) - margin_cells
        hi = np.ceil(poly.max(0) / res).astype(int) + margin_cells
        if lo.min() < 0 or hi.max() >= n:
            return False
        if self.cfg.packed_lots:
            ii, jj = self._rectangle_cells(poly, margin_cells * res, res)
            return bool((self.surface[ii, jj] == SURF_TERRAIN).all() and not claimed[ii, jj].any())
        sub = self.surface[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
        cl = claimed[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
        return bool((sub == SURF_TERRAIN).all() and not cl.any())

    @staticmethod
    def _rectangle_cells(poly: np.ndarray, margin_m: float, res: float) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the raster cells whose centres lie in the rectangle ``poly`` (4 corners in
        order, :meth:`_footprint`) grown by ``margin_m`` on every side; near the world's edge some may lie
        outside the raster (the callers check)."""
        c = poly.mean(0)
        u, v = poly[1] - poly[0], poly[3] - poly[0]
        hl, hw = np.linalg.norm(u) / 2, np.linalg.norm(v) / 2
        u, v = u / max(2 * hl, 1e-9), v / max(2 * hw, 1e-9)
        lo = np.floor((poly.min(0) - margin_m) / res).astype(int)
        hi = np.ceil((poly.max(0) + margin_m) / res).astype(int)
        jj, ii = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
        d = np.stack([(jj + 0.5) * res - c[0], (ii + 0.5) * res - c[1]], -1)
        inside = (np.abs(d @ u) <= hl + margin_m) & (np.abs(d @ v) <= hw + margin_m)
        return ii[inside], jj[inside]

    def _claim(self, poly, claimed, res):
        if self.cfg.packed_lots:
            ii, jj = self._rectangle_cells(poly, 0.0, res)
            ok = (ii >= 0) & (jj >= 0) & (ii < claimed.shape[0]) & (jj < claimed.shape[1])
            claimed[ii[ok], jj[ok]] = True
            return
        lo = np.floor(poly.min(0) / res).astype(int)
        hi = np.ceil(poly.max(0) / res).astype(int)
        claimed[max(lo[1], 0):hi[1] + 1, max(lo[0], 0):hi[0] + 1] = True

    @staticmethod
    def _lot_axes(s: np.ndarray, tang: np.ndarray, at: float, side: int) -> tuple[int, np.ndarray, np.ndarray]:
        """The sample index of arc length ``at`` along an edge, the edge's direction there and the
        normal towards ``side``."""
        i = min(int(np.searchsorted(s, at)), len(s) - 1)
        u = tang[i]
        return i, u, np.array([-u[1], u[0]]) * side

    @staticmethod
    def _footprint(c, u, length, width):
        nrm = np.array([-u[1], u[0]])
        hl, hw = length / 2, width / 2
        return np.array([c - u * hl - nrm * hw, c + u * hl - nrm * hw, c + u * hl + nrm * hw, c - u * hl + nrm * hw])

    def _build_scenery(self):
        cfg, rng = self.cfg, self.rng
        res = self.surf_res
        claimed = np.zeros_like(self.surface, bool)
        sets = []
        edge_off = cfg.road_half_m + cfg.sidewalk_width_m
        for e in range(len(self.edges)):
            xy, s = self.edge_xy[e], self.edge_s[e]
            tang = np.gradient(xy, axis=0)
            tang /= np.linalg.norm(tang, axis=1, keepdims=True)
            for side in (+1, -1):
                # Buildings (and, between them, walls or hedges) set back from the sidewalk.
                pos = rng.uniform(8, 20)
                while pos < s[-1] - 8:
                    i = int(np.searchsorted(s, pos))
                    if i >= len(s):
                        break
                    u = tang[i]
                    nrm = np.array([-u[1], u[0]]) * side
                    kind = rng.random()
                    if kind < cfg.building_share:
                        length, depth = rng.uniform(10, 28), rng.uniform(8, 18)
                        if cfg.packed_lots:
                            i, u, nrm = self._lot_axes(s, tang, pos + length / 2, side)
                        setback = rng.uniform(*cfg.building_setback_m)
                        c = xy[i] + nrm * (edge_off + setback + depth / 2)
                        fp = self._footprint(c, u, length, depth)
                        if self._free_terrain(fp, claimed, 2):
                            self._claim(fp, claimed, res)
                            height = rng.uniform(4, 24)
                            col = rng.integers(90, 210, 3)
                            sets.append(make_boxes(c[0], c[1], self.ground_height(c[0], c[1]) - 0.5, height + 0.5,
                                                   length, depth, np.arctan2(u[1], u[0]), CLS_MANMADE, -1, col, 0.35))
                        pos += length + rng.uniform(*cfg.building_gap_m)
                    elif kind < cfg.building_share + cfg.wall_share:
                        length = rng.uniform(8, 25)
                        if cfg.packed_lots:
                            i, u, nrm = self._lot_axes(s, tang, pos + length / 2, side)
                        c = xy[i] + nrm * (edge_off + 1.0)
                        fp = self._footprint(c, u, length, 0.3)
                        if self._free_terrain(fp, claimed, 1):
                            self._claim(fp, claimed, res)
                            if rng.random() < 0.5:   # wall
                                sets.append(make_boxes(c[0], c[1], self.ground_height(c[0], c[1]) - 0.3,
                                                       rng.uniform(1.0, 2.2) + 0.3, length, 0.3,
                                                       np.arctan2(u[1], u[0]), CLS_MANMADE, -1, (170, 160, 150), 0.4))
                            else:                     # hedge
                                sets.append(make_boxes(c[0], c[1], self.ground_height(c[0], c[1]) - 0.2,
                                                       rng.uniform(0.8, 1.5) + 0.2, length, 1.0,
                                                       np.arctan2(u[1], u[0]), CLS_VEGETATION, -1, (40, 110, 40), 0.6))
                        pos += length + rng.uniform(2, 6)
                    else:
                        pos += rng.uniform(5, 15)
                # Poles and trees along the outer edge of the sidewalk.
                pos = rng.uniform(5, 15)
                while pos < s[-1] - 5:
                    i = int(np.searchsorted(s, pos))
                    if i >= len(s):
                        break
                    u = tang[i]
                    nrm = np.array([-u[1], u[0]]) * side
                    c = xy[i] + nrm * (cfg.road_half_m + cfg.sidewalk_width_m - 0.5)
                    if self.surface_at(c[0], c[1]) == SURF_SIDEWALK and self.centre_dist_at(c) > cfg.road_half_m + 1:
                        z = float(self.ground_height(c[0], c[1]))
                        if rng.random() < 0.45:
                            sets.append(make_boxes(c[0], c[1], z, rng.uniform(4, 8), 0.25, 0.25, 0.0,
                                                   CLS_MANMADE, -1, (120, 120, 125), 0.5))
                        else:
                            trunk_h = rng.uniform(1.8, 3.0)
                            sets.append(make_boxes(c[0], c[1], z, trunk_h + 0.3, 0.4, 0.4, 0.0,
                                                   CLS_VEGETATION, -1, (100, 70, 40), 0.5))
                            cw = rng.uniform(2.5, 4.5)
                            sets.append(make_boxes(c[0], c[1], z + trunk_h, rng.uniform(2.0, 4.0), cw, cw,
                                                   rng.uniform(0, np.pi), CLS_VEGETATION, -1, (50, 130, 50), 0.6))
                    pos += rng.uniform(12, 30)
        # Scattered bushes in the blocks.
        for _ in range(int(cfg.size_m ** 2 / 2500)):
            c = rng.uniform(0, cfg.size_m, 2)
            size = rng.uniform(1.0, 3.0)
            fp = self._footprint(c, np.array([1.0, 0.0]), size, size)
            if self._free_terrain(fp, claimed, 1):
                self._claim(fp, claimed, res)
                sets.append(make_boxes(c[0], c[1], self.ground_height(c[0], c[1]) - 0.2, rng.uniform(0.6, 1.6),
                                       size, size, rng.uniform(0, np.pi), CLS_VEGETATION, -1, (45, 120, 45), 0.6))
        self.static = BoxSet.concat(sets)

    def centre_dist_at(self, c) -> float:
        i = int(np.clip(c[1] / self.surf_res, 0, self.surf_n - 1))
        j = int(np.clip(c[0] / self.surf_res, 0, self.surf_n - 1))
        return float(self.centre_dist[i, j])

    def parking_spots(self, rng, near: np.ndarray, radius: float):
        """Positions (x, y, yaw) in the parking strips within ``radius`` of ``near``."""
        cfg = self.cfg
        out = []
        off = cfg.lane_width_m + cfg.parking_width_m / 2
        for e, (a, b) in enumerate(self.edges):
            xy, s = self.edge_xy[e], self.edge_s[e]
            if np.min(np.linalg.norm(xy - near, axis=1)) > radius:
                continue
            tang = np.gradient(xy, axis=0)
            tang /= np.linalg.norm(tang, axis=1, keepdims=True)
            for side in (+1, -1):
                pos = self._node_trim(a) + rng.uniform(2, 10)
                while pos < s[-1] - self._node_trim(b) - 3:
                    i = int(np.searchsorted(s, pos))
                    u = tang[i]
                    nrm = np.array([-u[1], u[0]]) * side
                    c = xy[i] + nrm * off
                    if rng.random() < 0.4 and np.linalg.norm(c - near) < radius:
                        yaw = np.arctan2(u[1], u[0]) + (0 if side < 0 else np.pi)
                        out.append((c[0], c[1], yaw))
                    pos += rng.uniform(6.0, 9.0)
        return out
