"""Agents of a synthetic scene: the ego vehicle, traffic, parked cars and pedestrians.

Vehicles follow lane centrelines through the world's lane graph with the intelligent driver model
(IDM: Treiber et al. 2000) for car following, a curvature speed limit (2 m/s^2 lateral) that makes
them slow down for turns, and a random choice at each intersection between left, straight and right
(probabilities 0.25 / 0.5 / 0.25 among the turns that exist). Vehicles also stop for pedestrians on
the road ahead. Pedestrians walk along the sidewalks (some stand still); about a third of them cross
the road at a pedestrian crossing. The motion is integrated and stored at 20 Hz; poses at
any other time are interpolated linearly (camera timestamps fall between LiDAR sweeps).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .world import (CLS_BUS, CLS_CAR, CLS_PEDESTRIAN, CLS_TRUCK, SURF_ROAD, BoxSet, World, _resample,
                    make_boxes, stable_seed)

SIM_DT = 0.05     #: integration step (s)
STORE_DT = 0.05   #: stored trajectory step (s)

KIND_EGO, KIND_VEHICLE, KIND_PARKED, KIND_PEDESTRIAN = 0, 1, 2, 3

VEHICLE_TYPES = [  # class, probability, length, width, height ranges
    (CLS_CAR, 0.78, (4.0, 4.9), (1.75, 1.95), (1.45, 1.75)),
    (CLS_TRUCK, 0.16, (5.5, 9.0), (2.1, 2.5), (2.4, 3.4)),
    (CLS_BUS, 0.06, (10.5, 12.5), (2.5, 2.6), (3.0, 3.3)),
]


@dataclass
class Agents:
    """Trajectories of every agent of a scene at 20 Hz. Agent 0 is the ego vehicle."""

    t: np.ndarray          #: (T,) seconds from the scene start
    pose: np.ndarray       #: (T, N, 3) x, y, yaw (rad, unwrapped)
    speed: np.ndarray      #: (T, N) m/s
    kind: np.ndarray       #: (N,) KIND_*
    cls: np.ndarray        #: (N,) lidarseg class
    size: np.ndarray       #: (N, 3) length, width, height
    color: np.ndarray      #: (N, 3) uint8
    crossing: np.ndarray   #: (N,) bool, pedestrians that cross the road

    @property
    def n(self) -> int:
        return len(self.kind)

    def state_at(self, time: float) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated (N, 3) poses and (N,) speeds at ``time`` seconds."""
        k = np.clip(time / STORE_DT, 0, len(self.t) - 1.000001)
        k0 = int(np.floor(k))
        a = k - k0
        pose = (1 - a) * self.pose[k0] + a * self.pose[k0 + 1]
        speed = (1 - a) * self.speed[k0] + a * self.speed[k0 + 1]
        return pose, speed

    def boxes_at(self, world: World, time: float, include_ego: bool = False) -> BoxSet:
        """The agents' geometry at ``time``: cars as a body and a cabin, others as one box."""
        pose, _ = self.state_at(time)
        keep = np.ones(self.n, bool) if include_ego else self.kind != KIND_EGO
        idx = np.nonzero(keep)[0]
        x, y, yaw = pose[idx, 0], pose[idx, 1], pose[idx, 2]
        L, W, H = self.size[idx, 0], self.size[idx, 1], self.size[idx, 2]
        surf = world.surface_at(x, y)
        z = world.ground_height(x, y, with_curb=False) + world.cfg.curb_height_m * (surf != SURF_ROAD)
        cls = self.cls[idx]
        is_car = cls == CLS_CAR
        is_ped = cls == CLS_PEDESTRIAN
        sets = []
        # Single boxes: pedestrians, trucks, buses (with ground clearance for vehicles).
        single = ~is_car
        clear = np.where(is_ped, 0.0, 0.35)
        if single.any():
            sets.append(make_boxes(x[single], y[single], z[single] + clear[single], H[single] - clear[single],
                                   L[single], W[single], yaw[single], cls[single], idx[single],
                                   self.color[idx][single], np.where(is_ped[single], 0.5, 0.7)))
        if is_car.any():
            c, s = np.cos(yaw[is_car]), np.sin(yaw[is_car])
            Lc, Wc, Hc, zc = L[is_car], W[is_car], H[is_car], z[is_car]
            sets.append(make_boxes(x[is_car], y[is_car], zc + 0.3, 0.6 * Hc - 0.3, Lc, Wc, yaw[is_car],
                                   CLS_CAR, idx[is_car], self.color[idx][is_car], 0.8))
            shift = -0.08 * Lc
            sets.append(make_boxes(x[is_car] + c * shift, y[is_car] + s * shift, zc + 0.6 * Hc, 0.4 * Hc,
                                   0.55 * Lc, 0.9 * Wc, yaw[is_car], CLS_CAR, idx[is_car],
                                   (self.color[idx][is_car] * 0.6).astype(np.uint8), 0.6))
        return BoxSet.concat(sets)


class _Route:
    """A vehicle's path: a concatenation of lanes and connectors, with its speed limit profile."""

    def __init__(self, world: World, lane_ids: list[int], v0: float):
        parts = [world.lanes[lane_ids[0]].xy]
        for lid in lane_ids[1:]:
            parts.append(world.lanes[lid].xy[1:])
        self.xy, self.s = _resample(np.vstack(parts), 0.5)
        d = np.gradient(self.xy, axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        kappa = np.abs(np.gradient(heading, self.s))
        kappa = np.convolve(kappa, np.ones(9) / 9, mode="same")
        self.vlim = np.minimum(v0, np.sqrt(2.0 / np.maximum(kappa, 1e-4)))
        self.heading = heading
        self.length = float(self.s[-1])

    def at(self, s):
        s = np.clip(s, 0, self.length)
        return (np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1]),
                np.interp(s, self.s, self.heading))

    def speed_cap(self, s: float, decel: float = 2.0, horizon: float = 40.0) -> float:
        i0 = int(np.searchsorted(self.s, s))
        i1 = int(np.searchsorted(self.s, s + horizon))
        if i0 >= len(self.s):
            return 0.0
        seg = slice(i0, max(i1, i0 + 1))
        return float(np.min(np.sqrt(self.vlim[seg] ** 2 + 2 * decel * np.maximum(self.s[seg] - s, 0))))


def _random_route(world: World, rng, start_lane: int, length: float) -> list[int]:
    ids = [start_lane]
    total = world.lanes[start_lane].s[-1]
    while total < length:
        lane = world.lanes[ids[-1]]
        if not lane.outgoing:
            break
        if lane.is_connector:
            nxt = lane.outgoing[0]
        else:
            turns = [world.lanes[c].turn for c in lane.outgoing]
            w = np.array([0.5 if t == "straight" else 0.25 for t in turns])
            nxt = lane.outgoing[int(rng.choice(len(turns), p=w / w.sum()))]
        ids.append(nxt)
        total += world.lanes[nxt].s[-1]
    return ids


def simulate(world: World, seed: int, seconds: float, n_vehicles_per_km: float = 28.0,
             n_pedestrians: int = 45, radius: float = 220.0) -> Agents:
    """Simulate one scene in ``world`` for ``seconds``; deterministic for (world, seed).

    Routes and pedestrian paths are planned for a fixed horizon (60 s, or the next multiple of 60 s
    for longer scenes), so every random draw is independent of ``seconds``: a short scene is exactly
    the beginning of a longer one with the same seed.
    """
    plan_s = 60.0 * max(1, int(np.ceil(seconds / 60.0)))
    rng = np.random.default_rng(stable_seed("agents", world.cfg.location, world.cfg.seed, seed))
    cfg = world.cfg
    centre = np.array([cfg.size_m / 2, cfg.size_m / 2])
    road_lanes = [i for i, ln in enumerate(world.lanes) if not ln.is_connector and ln.s[-1] > 30]
    # Ego: a lane near the centre, starting 20-60 m before its end so an intersection comes soon.
    dists = np.array([np.linalg.norm(world.lanes[i].xy.mean(0) - centre) for i in road_lanes])
    near = [road_lanes[i] for i in np.argsort(dists)[:12]]
    ego_lane = int(rng.choice(near))
    ego_len = world.lanes[ego_lane].s[-1]
    ego_s0 = float(max(0.0, ego_len - rng.uniform(20, 60)))
    horizon_m = 16.0 * (plan_s + 5) + 60
    ego_v0 = rng.uniform(7.0, 11.0)
    routes, s_pos, v, v0 = [], [], [], []
    kind, cls, size, color = [], [], [], []
    routes.append(_Route(world, _random_route(world, rng, ego_lane, ego_s0 + horizon_m), ego_v0))
    s_pos.append(ego_s0)
    v.append(ego_v0 * rng.uniform(0.6, 1.0))
    v0.append(ego_v0)
    kind.append(KIND_EGO)
    cls.append(CLS_CAR)
    size.append((4.08, 1.73, 1.56))
    color.append((255, 255, 255))
    ego_xy0 = np.array(routes[0].at(ego_s0)[:2])
    # Traffic, spawned on lanes within `radius` of the ego start (far beyond the grid).
    for lid in road_lanes:
        lane = world.lanes[lid]
        dmin = np.min(np.linalg.norm(lane.xy - ego_xy0, axis=1))
        if dmin > radius:
            continue
        pos = rng.exponential(1000.0 / n_vehicles_per_km)
        while pos < lane.s[-1] - 5:
            p = lane.xy[int(np.searchsorted(lane.s, pos))]
            if np.linalg.norm(p - ego_xy0) < radius and np.linalg.norm(p - ego_xy0) > 14.0:
                r = rng.random()
                acc = 0.0
                for c_, prob, lr, wr, hr in VEHICLE_TYPES:
                    acc += prob
                    if r <= acc:
                        break
                sz = (rng.uniform(*lr), rng.uniform(*wr), rng.uniform(*hr))
                vmax = rng.uniform(6.0, 13.0) if c_ == CLS_CAR else rng.uniform(5.0, 10.0)
                routes.append(_Route(world, _random_route(world, rng, lid, pos + horizon_m), vmax))
                s_pos.append(pos)
                v.append(vmax * rng.uniform(0.3, 1.0))
                v0.append(vmax)
                kind.append(KIND_VEHICLE)
                cls.append(c_)
                size.append(sz)
                color.append(tuple(int(a) for a in rng.integers(30, 230, 3)))
            pos += max(14.0, rng.exponential(1000.0 / n_vehicles_per_km))
    n_moving = len(routes)
    # Parked cars in the parking strips.
    parked = world.parking_spots(rng, ego_xy0, 150.0)
    parked = [p for p in parked if np.hypot(p[0] - ego_xy0[0], p[1] - ego_xy0[1]) > 6.0]
    # Pedestrians.
    peds = _pedestrian_paths(world, rng, ego_xy0, n_pedestrians, plan_s + 1.0)

    n_steps = int(round((seconds + 0.5) / STORE_DT)) + 1
    sub = int(round(STORE_DT / SIM_DT))
    n_total = n_moving + len(parked) + len(peds)
    pose = np.zeros((n_steps, n_total, 3))
    speed = np.zeros((n_steps, n_total))
    s_pos = np.array(s_pos, float)
    v = np.array(v, float)
    v0 = np.array(v0, float)
    lengths = np.array([sz[0] for sz in size])
    ped_speed = np.array([p[2] for p in peds]) if peds else np.zeros(0)
    ped_dist = np.zeros(len(peds))
    # IDM parameters.
    a_max, b_comf, s0, T_head = 1.5, 2.0, 2.5, 1.2
    park_xy = np.array([[p[0], p[1]] for p in parked]).reshape(-1, 2)
    park_len = np.full(len(parked), 4.5)
    for k in range(n_steps):
        for j in range(sub if k else 1):
            st = [r.at(si) for r, si in zip(routes, s_pos)]
            xy = np.array([[a[0], a[1]] for a in st])
            hd = np.array([a[2] for a in st])
            if j == 0:
                pose[k, :n_moving, 0:2] = xy
                pose[k, :n_moving, 2] = hd
                speed[k, :n_moving] = v
                for pi, (path, path_s, sp, _) in enumerate(peds):
                    pxy, pyaw = _ped_at(path, path_s, ped_dist[pi])
                    pose[k, n_moving + len(parked) + pi] = (pxy[0], pxy[1], pyaw)
                    speed[k, n_moving + len(parked) + pi] = sp
                if k == n_steps - 1:
                    break
            # Leaders: vehicles, parked cars and pedestrians ahead within the lane corridor.
            ped_xy = np.array([_ped_at(p[0], p[1], ped_dist[i])[0] for i, p in enumerate(peds)]).reshape(-1, 2)
            obs_xy = np.vstack([xy, park_xy, ped_xy])
            obs_v = np.concatenate([v, np.zeros(len(parked)), np.zeros(len(peds))])
            obs_len = np.concatenate([lengths, park_len, np.full(len(peds), 0.6)])
            u = np.stack([np.cos(hd), np.sin(hd)], 1)
            d = obs_xy[None, :, :] - xy[:, None, :]
            along = (d * u[:, None, :]).sum(-1)
            lat = np.abs(d[..., 0] * u[:, None, 1] - d[..., 1] * u[:, None, 0])
            corridor = np.concatenate([np.full(n_moving, 1.6), np.full(len(parked), 1.2),
                                       np.full(len(peds), 2.2)])
            ok = (along > 0.1) & (along < 45.0) & (lat < corridor[None, :])
            ok[np.arange(n_moving), np.arange(n_moving)] = False
            gap = np.where(ok, along - (lengths[:, None] + obs_len[None, :]) / 2, np.inf)
            lead = np.argmin(gap, axis=1)
            g = gap[np.arange(n_moving), lead]
            dv = v - obs_v[lead]
            cap = np.array([r.speed_cap(si) for r, si in zip(routes, s_pos)])
            vdes = np.maximum(np.minimum(v0, cap), 0.5)
            s_star = s0 + v * T_head + v * dv / (2 * np.sqrt(a_max * b_comf))
            inter = np.where(np.isfinite(g), (np.maximum(s_star, 0) / np.maximum(g, 0.1)) ** 2, 0.0)
            acc = a_max * (1 - (v / vdes) ** 4 - inter)
            acc = np.clip(acc, -8.0, a_max)
            v = np.maximum(0.0, v + acc * SIM_DT)
            s_pos = s_pos + v * SIM_DT
            ped_dist = ped_dist + ped_speed * SIM_DT
    for pi, (x, y, yaw) in enumerate(parked):
        pose[:, n_moving + pi] = (x, y, yaw)
    for pi in range(len(parked)):
        kind.append(KIND_PARKED)
        cls.append(CLS_CAR)
        size.append((rng.uniform(4.0, 4.8), rng.uniform(1.75, 1.9), rng.uniform(1.45, 1.7)))
        color.append(tuple(int(a) for a in rng.integers(30, 230, 3)))
    crossing = np.zeros(n_total, bool)
    for pi, (_, _, _, crosses) in enumerate(peds):
        kind.append(KIND_PEDESTRIAN)
        cls.append(CLS_PEDESTRIAN)
        size.append((rng.uniform(0.5, 0.7), rng.uniform(0.5, 0.7), rng.uniform(1.55, 1.9)))
        color.append(tuple(int(a) for a in rng.integers(40, 220, 3)))
        crossing[n_moving + len(parked) + pi] = crosses
    pose[..., 2] = np.unwrap(pose[..., 2], axis=0)
    return Agents(t=np.arange(n_steps) * STORE_DT, pose=pose, speed=speed, kind=np.array(kind),
                  cls=np.array(cls, np.uint8), size=np.array(size, float),
                  color=np.array(color, np.uint8), crossing=crossing)


def _ped_at(path, path_s, dist):
    dist = min(dist, path_s[-1])
    i = min(int(np.searchsorted(path_s, dist)), len(path_s) - 1)
    i0 = max(i - 1, 0)
    x = np.interp(dist, path_s, path[:, 0])
    y = np.interp(dist, path_s, path[:, 1])
    d = path[min(i0 + 1, len(path) - 1)] - path[i0]
    return np.array([x, y]), float(np.arctan2(d[1], d[0])) if np.any(d) else 0.0


def _pedestrian_paths(world: World, rng, near, n: int, seconds: float):
    """Walking paths (polyline, arc length, speed, crosses) on sidewalks near ``near``."""
    cfg = world.cfg
    off = cfg.road_half_m + 1.3
    out = []
    close = [e for e in range(len(world.edges))
             if np.min(np.linalg.norm(world.edge_xy[e] - near, axis=1)) < 110.0]
    if not close:
        return out
    tries = 0
    while len(out) < n and tries < 20 * n:
        tries += 1
        e = int(rng.choice(close))
        xy, s = world.edge_xy[e], world.edge_s[e]
        a, b = world.edges[e]
        trim_a, trim_b = world._node_trim(a), world._node_trim(b)
        if s[-1] - trim_a - trim_b < 15:
            continue
        side = rng.choice([-1.0, 1.0])
        from .world import _offset, _cut
        walk = _offset(_cut(xy, s, trim_a - 4.0, s[-1] - trim_b + 4.0), side * off)
        walk, ws = _resample(walk, 0.5)
        start = rng.uniform(0, ws[-1])
        if np.linalg.norm(walk[int(np.searchsorted(ws, start)) - 1] - near) > 110.0:
            continue
        sp = 0.0 if rng.random() < 0.15 else rng.uniform(1.0, 1.6)
        forward = rng.random() < 0.5
        need = sp * seconds + 2.0
        crosses = False
        # Crossers walk to the crossing at the node ahead, cross, and walk back on the other side.
        node = b if forward else a
        cross_list = [c for c in world.crossings if c["edge"] == e and c["node"] == node]
        if sp > 0 and cross_list and rng.random() < 0.4:
            cr = cross_list[0]
            cs = np.argmin(np.linalg.norm(walk - (cr["centre"] + _side_normal(cr, side) * off), axis=1))
            other = _offset(_cut(xy, s, trim_a - 4.0, s[-1] - trim_b + 4.0), -side * off)
            other, os_ = _resample(other, 0.5)
            co = np.argmin(np.linalg.norm(other - (cr["centre"] - _side_normal(cr, side) * off), axis=1))
            i0 = int(np.searchsorted(ws, start))
            if forward and cs > i0:
                part1 = walk[i0:cs + 1]
                part2 = other[co::-1]
            elif not forward and cs < i0:
                part1 = walk[cs:i0 + 1][::-1]
                part2 = other[co:]
            else:
                part1 = None
            if part1 is not None and len(part1) >= 2 and len(part2) >= 2:
                path, ps = _resample(np.vstack([part1, part2]), 0.25)
                crosses = True
        if not crosses:
            i0 = int(np.searchsorted(ws, start))
            seq = walk[i0:] if forward else walk[:i0 + 1][::-1]
            back = seq[::-1][1:]
            path, ps = _resample(np.vstack([seq, back, seq[1:]]) if len(seq) >= 2 else walk, 0.25)
        if ps[-1] < need and sp > 0:
            sp = max(0.0, (ps[-1] - 2.0) / seconds)
        out.append((path, ps, sp, crosses))
    return out


def _side_normal(cr, side):
    u = cr["direction"]
    return np.array([-u[1], u[0]]) * side
