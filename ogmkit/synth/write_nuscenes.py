"""Write the synthetic world as a nuScenes v1.0 dataroot that the official devkit opens unchanged.

Layout written (``DIR`` = the dataroot)::

    DIR/<version>/*.json                    the 13 nuScenes tables + lidarseg.json
    DIR/samples/LIDAR_TOP/*.pcd.bin         keyframe sweeps (2 Hz), float32 x, y, z, intensity, ring
    DIR/sweeps/LIDAR_TOP/*.pcd.bin          the other sweeps (20 Hz in all)
    DIR/samples/CAM_*/*.jpg, sweeps/CAM_*/  six cameras (``camera_hz``, default 4 Hz)
    DIR/lidarseg/<version>/*_lidarseg.bin   per-point uint8 labels of every keyframe sweep
    DIR/maps/expansion/<map_name>.json      map expansion (drivable area, lanes, crossings, ...)
    DIR/maps/<token>.png                    semantic prior (drivable area at 0.1 m)
    DIR/synth_manifest.json                 generation parameters, timings, sizes

The dataroot is written under ``DIR.partial`` and renamed to ``DIR`` when complete, so an
interrupted generation never leaves a dataroot that looks complete.

Run as ``ogmkit synth nuscenes --out DIR`` or ``python -m ogmkit.synth.write_nuscenes --out DIR``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .agents import KIND_EGO, KIND_PARKED, KIND_PEDESTRIAN, simulate
from .sensors import LidarSpec, ego_pose_matrix, lidar_sweep, nuscenes_cameras, quat_from_matrix, render_camera
from .world import LOCATIONS, TERRAIN_OF_LOCATION, BoxSet, World, WorldConfig, stable_seed, world_overrides

# The 32 nuScenes-lidarseg categories, in index order.
CATEGORIES = [
    ("noise", "Any lidar return that does not correspond to a physical object."),
    ("animal", "All animals."),
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.construction_worker", "Construction worker."),
    ("human.pedestrian.personal_mobility", "A small electric or self-propelled vehicle."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.wheelchair", "Wheelchairs."),
    ("movable_object.barrier", "Temporary road barrier."),
    ("movable_object.debris", "Movable object that is left on the driveable surface."),
    ("movable_object.pushable_pullable", "Objects that a pedestrian may push or pull."),
    ("movable_object.trafficcone", "All types of traffic cone."),
    ("static_object.bicycle_rack", "Area or device intended to park or secure the bicycles."),
    ("vehicle.bicycle", "Human or electric powered 2-wheeled vehicle."),
    ("vehicle.bus.bendy", "Bendy bus subcategory."),
    ("vehicle.bus.rigid", "Rigid bus subcategory."),
    ("vehicle.car", "Vehicle designed primarily for personal use."),
    ("vehicle.construction", "Vehicles primarily designed for construction."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles."),
    ("vehicle.motorcycle", "Gasoline or electric powered 2-wheeled vehicle."),
    ("vehicle.trailer", "Any vehicle trailer."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo."),
    ("flat.driveable_surface", "Surfaces should be regular and flat."),
    ("flat.other", "All other forms of horizontal ground-level structures."),
    ("flat.sidewalk", "Sidewalk, pedestrian walkways, bike paths, etc."),
    ("flat.terrain", "Natural horizontal surfaces such as ground level horizontal vegetation."),
    ("static.manmade", "Includes man-made structures but not limited to: buildings, walls, poles."),
    ("static.other", "Points in the background that are not distinguishable."),
    ("static.vegetation", "Any vegetation in the frame that is higher than the ground."),
    ("vehicle.ego", "The vehicle on which the cameras, radar and lidar are mounted."),
]
ATTRIBUTES = [
    ("cb5118da1ab342aa947717dc53544259", "vehicle.moving"),
    ("c3246a1e22a14fcb878aa61e69ae3329", "vehicle.stopped"),
    ("58aa28b1c2a54dc88e169808c07331e3", "vehicle.parked"),
    ("a14936d865eb4216b396adae8cb3939c", "cycle.with_rider"),
    ("5a655f9751944309a277276b8f473452", "cycle.without_rider"),
    ("03aa62109bf043afafdea7d875dd4f43", "pedestrian.sitting_lying_down"),
    ("4d8821270b4a47e3a8a300cbec48188e", "pedestrian.standing"),
    ("ab83627ff28b465b85c427162dec722f", "pedestrian.moving"),
]
ATTR = {name: tok for tok, name in ATTRIBUTES}
VISIBILITY = [("1", "v0-40", "visibility of whole object is between 0 and 40%"),
              ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
              ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
              ("4", "v80-100", "visibility of whole object is between 80 and 100%")]

LIDAR_HZ = 20
KEYFRAME_EVERY = 10        #: keyframes at 2 Hz
ANNOTATION_RANGE_M = 80.0
BASE_TIMESTAMP_US = 1_765_000_000_000_000


def token(*parts) -> str:
    """A deterministic 32-hex-digit token, like nuScenes' tokens."""
    return hashlib.md5("|".join(str(p) for p in parts).encode()).hexdigest()


@dataclass
class SynthConfig:
    """What ``ogmkit synth nuscenes`` generates."""

    n_scenes: int = 2
    seconds: float = 20.0
    seed: int = 0
    version: str = "v1.0-synth"
    camera_hz: float = 4.0
    cameras: bool = True
    camera_width: int = 400
    camera_height: int = 225
    locations: tuple = ()          #: empty: round robin over the four map names
    world_size_m: float = 800.0
    jpeg_quality: int = 90
    #: the building layout: a name of world.WORLD_STYLES ("suburb", "downtown") or WorldConfig overrides
    world: str | dict = "suburb"

    def location_of(self, i: int) -> str:
        locs = self.locations or LOCATIONS
        return locs[i % len(locs)]


@dataclass
class SceneOutput:
    """Table rows of one scene (written by the parent process)."""

    name: str
    rows: dict = field(default_factory=dict)
    n_sweeps: int = 0
    n_points: list = field(default_factory=list)
    seconds: float = 0.0


_WORLDS: dict = {}


def get_world(location: str, seed: int, size_m: float, style: str | dict = "suburb") -> World:
    over = world_overrides(style)
    key = (location, seed, size_m, tuple(sorted(over.items())))
    if key not in _WORLDS:
        _WORLDS[key] = World(WorldConfig(location=location, seed=seed, size_m=size_m, **over))
    return _WORLDS[key]


def _quat_yaw(yaw: float) -> list:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _points_in_box(pts_world: np.ndarray, x, y, zc, L, W, H, yaw) -> int:
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = pts_world[:, 0] - x, pts_world[:, 1] - y
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    return int(((np.abs(lx) <= L / 2) & (np.abs(ly) <= W / 2) & (np.abs(pts_world[:, 2] - zc) <= H / 2)).sum())


def generate_scene(root: Path, cfg: SynthConfig, index: int, progress=None) -> SceneOutput:
    """Simulate scene ``index`` and write its files under ``root``; return its table rows."""
    t_start = time.perf_counter()
    location = cfg.location_of(index)
    world = get_world(location, cfg.seed, cfg.world_size_m, cfg.world)
    scene_seed = stable_seed("scene", cfg.seed, index)
    rng = np.random.default_rng(scene_seed)
    agents = simulate(world, scene_seed, cfg.seconds)
    name = f"synth-{index:04d}"
    logfile = f"synth{index:04d}-2026-12-14-00-00-00-{location}"
    base_ts = BASE_TIMESTAMP_US + index * 100_000_000
    n_sweeps = int(round(cfg.seconds * LIDAR_HZ))
    n_keys = (n_sweeps - 1) // KEYFRAME_EVERY + 1
    spec = LidarSpec()
    cams = nuscenes_cameras(cfg.camera_width, cfg.camera_height) if cfg.cameras else []
    out = SceneOutput(name=name)
    R = {k: [] for k in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                         "sample_annotation", "instance", "lidarseg")}
    log_tok = token("log", cfg.seed, index)
    scene_tok = token("scene", cfg.seed, index)
    R["log"].append(dict(token=log_tok, logfile=logfile, vehicle="synth", date_captured="2026-12-14",
                         location=location))
    # Calibrated sensors of this scene.
    cs_lidar = token("cs", cfg.seed, index, "LIDAR_TOP")
    E = spec.ego_from_sensor()
    R["calibrated_sensor"].append(dict(token=cs_lidar, sensor_token=token("sensor", "LIDAR_TOP"),
                                       translation=[float(a) for a in E[:3, 3]],
                                       rotation=[float(a) for a in quat_from_matrix(E[:3, :3])],
                                       camera_intrinsic=[]))
    cs_cam = {}
    for cam in cams:
        Ec = cam.ego_from_camera()
        cs_cam[cam.channel] = token("cs", cfg.seed, index, cam.channel)
        R["calibrated_sensor"].append(dict(token=cs_cam[cam.channel], sensor_token=token("sensor", cam.channel),
                                           translation=[float(a) for a in Ec[:3, 3]],
                                           rotation=[float(a) for a in quat_from_matrix(Ec[:3, :3])],
                                           camera_intrinsic=cam.intrinsic().tolist()))
    sample_ts = [base_ts + k * KEYFRAME_EVERY * 50_000 for k in range(n_keys)]
    sample_tok = [token("sample", cfg.seed, index, k) for k in range(n_keys)]
    for k in range(n_keys):
        R["sample"].append(dict(token=sample_tok[k], timestamp=sample_ts[k],
                                prev=sample_tok[k - 1] if k else "",
                                next=sample_tok[k + 1] if k + 1 < n_keys else "", scene_token=scene_tok))

    def sample_of(ts: int, key: int | None) -> str:
        if key is not None:
            return sample_tok[key]
        k = int(np.searchsorted(sample_ts, ts))       # sweeps belong to the next keyframe, as in nuScenes
        return sample_tok[min(k, n_keys - 1)]

    def add_sd(channel, cs_tok, ts, fmt, key, filename, world_from_ego, h=0, w=0, seq=None):
        tok = token("sd", cfg.seed, index, channel, ts)
        R["ego_pose"].append(dict(token=tok, timestamp=int(ts),
                                  rotation=[float(a) for a in quat_from_matrix(world_from_ego[:3, :3])],
                                  translation=[float(a) for a in world_from_ego[:3, 3]]))
        R["sample_data"].append(dict(token=tok, sample_token=sample_of(ts, key), ego_pose_token=tok,
                                     calibrated_sensor_token=cs_tok, timestamp=int(ts), fileformat=fmt,
                                     is_key_frame=key is not None, height=h, width=w, filename=filename,
                                     prev="", next=""))
        if seq is not None:
            if seq:
                seq[-1]["next"] = tok
                R["sample_data"][-1]["prev"] = seq[-1]["token"]
            seq.append(R["sample_data"][-1])
        return tok

    def ego_at(tsec):
        pose, _ = agents.state_at(tsec)
        return ego_pose_matrix(world, *pose[0])

    # --- LiDAR sweeps
    lidar_seq = []
    ann_prev = {}
    inst_anns: dict[int, list] = {}
    for k in range(n_sweeps):
        ts = base_ts + k * 50_000
        tsec = k * 0.05
        key = k // KEYFRAME_EVERY if k % KEYFRAME_EVERY == 0 else None
        T = ego_at(tsec)
        boxes = BoxSet.concat([world.static, agents.boxes_at(world, tsec)])
        pts, labels, inst = lidar_sweep(world, boxes, T, spec, rng)
        folder = "samples" if key is not None else "sweeps"
        fn = f"{folder}/LIDAR_TOP/{logfile}__LIDAR_TOP__{ts}.pcd.bin"
        pts.tofile(root / fn)
        out.n_points.append(len(pts))
        sd_tok = add_sd("LIDAR_TOP", cs_lidar, ts, "pcd", key, fn, T, seq=lidar_seq)
        if key is not None:
            lfn = f"lidarseg/{cfg.version}/{sd_tok}_lidarseg.bin"
            labels.astype(np.uint8).tofile(root / lfn)
            R["lidarseg"].append(dict(token=sd_tok, sample_data_token=sd_tok, filename=lfn))
            _annotate(R, cfg, index, world, agents, tsec, T, pts, spec, sample_tok[key], ann_prev, inst_anns)
        if progress is not None:
            progress(name, k + 1, n_sweeps)
    # --- Cameras
    if cams:
        from PIL import Image
        period_us = int(round(1e6 / cfg.camera_hz))
        for cam in cams:
            offset = int(round(((-cam.yaw_deg) % 360.0) / 360.0 * 50_000))
            n_frames = int((n_sweeps * 50_000 - offset) // period_us) + 1
            frame_ts = np.array([base_ts + offset + j * period_us for j in range(n_frames)])
            keys = {int(np.argmin(np.abs(frame_ts - st))): kk for kk, st in enumerate(sample_ts)}
            seq = []
            for j, ts in enumerate(frame_ts):
                tsec = (ts - base_ts) / 1e6
                T = ego_at(tsec)
                boxes = BoxSet.concat([world.static, agents.boxes_at(world, tsec)])
                img = render_camera(world, boxes, T, cam)
                key = keys.get(j)
                folder = "samples" if key is not None else "sweeps"
                fn = f"{folder}/{cam.channel}/{logfile}__{cam.channel}__{ts}.jpg"
                Image.fromarray(img).save(root / fn, quality=cfg.jpeg_quality)
                add_sd(cam.channel, cs_cam[cam.channel], int(ts), "jpg", key, fn, T,
                       h=cam.height, w=cam.width, seq=seq)
    # --- Instances
    for a, anns in inst_anns.items():
        R["instance"].append(dict(token=token("inst", cfg.seed, index, a),
                                  category_token=token("category", CATEGORIES[int(agents.cls[a])][0]),
                                  nbr_annotations=len(anns), first_annotation_token=anns[0],
                                  last_annotation_token=anns[-1]))
    R["scene"].append(dict(token=scene_tok, log_token=log_tok, nbr_samples=n_keys,
                           first_sample_token=sample_tok[0], last_sample_token=sample_tok[-1], name=name,
                           description=_describe(world, agents, location)))
    out.rows = R
    out.n_sweeps = n_sweeps
    out.seconds = time.perf_counter() - t_start
    return out


def _annotate(R, cfg, index, world, agents, tsec, T_ego, pts_sensor, spec, sample_token, ann_prev, inst_anns):
    pose, speed = agents.state_at(tsec)
    world_from_sensor = T_ego @ spec.ego_from_sensor()
    pw = pts_sensor[:, :3].astype(np.float64) @ world_from_sensor[:3, :3].T + world_from_sensor[:3, 3]
    ego_xy = pose[0, :2]
    for a in range(agents.n):
        if agents.kind[a] == KIND_EGO:
            continue
        x, y, yaw = pose[a]
        if np.hypot(x - ego_xy[0], y - ego_xy[1]) > ANNOTATION_RANGE_M:
            continue
        L, W, H = agents.size[a]
        z0 = float(world.ground_height(np.array([x]), np.array([y]))[0]) if agents.kind[a] == KIND_PEDESTRIAN \
            else float(world.ground_height(np.array([x]), np.array([y]), with_curb=False)[0])
        zc = z0 + H / 2
        n_pts = _points_in_box(pw, x, y, zc, L + 0.1, W + 0.1, H + 0.1, yaw)
        vis = "1" if n_pts == 0 else ("2" if n_pts < 10 else ("3" if n_pts < 50 else "4"))
        if agents.kind[a] == KIND_PEDESTRIAN:
            attr = ATTR["pedestrian.moving"] if speed[a] > 0.2 else ATTR["pedestrian.standing"]
        elif agents.kind[a] == KIND_PARKED:
            attr = ATTR["vehicle.parked"]
        else:
            attr = ATTR["vehicle.moving"] if speed[a] > 0.5 else ATTR["vehicle.stopped"]
        tok = token("ann", cfg.seed, index, a, sample_token)
        prev = ann_prev.get(a, "")
        if prev:
            R["sample_annotation"][prev[1]]["next"] = tok
        R["sample_annotation"].append(dict(
            token=tok, sample_token=sample_token, instance_token=token("inst", cfg.seed, index, a),
            visibility_token=vis, attribute_tokens=[attr], translation=[float(x), float(y), float(zc)],
            size=[float(W), float(L), float(H)], rotation=_quat_yaw(float(yaw)),
            prev=prev[0] if prev else "", next="", num_lidar_pts=n_pts, num_radar_pts=0))
        ann_prev[a] = (tok, len(R["sample_annotation"]) - 1)
        inst_anns.setdefault(a, []).append(tok)


def _describe(world, agents, location) -> str:
    n_veh = int((agents.kind == 1).sum())
    n_ped = int((agents.kind == KIND_PEDESTRIAN).sum())
    n_cross = int(agents.crossing.sum())
    return (f"synthetic, {TERRAIN_OF_LOCATION[location]} terrain, {n_veh} moving vehicles, "
            f"{n_ped} pedestrians ({n_cross} crossing), 4-way and T intersections")


def _map_geometry(world: World):
    """The world's map layers as shapely geometry for the map expansion writer."""
    from shapely.geometry import LineString, Point, Polygon
    from shapely.ops import unary_union

    from .nuscenes_map import LaneSpec, MapGeometry
    cfg = world.cfg
    lines = [LineString(xy) for xy in world.edge_xy]
    drivable = unary_union([ln.buffer(cfg.road_half_m, quad_segs=4) for ln in lines]).simplify(0.05)
    outer = unary_union([ln.buffer(cfg.road_half_m + cfg.sidewalk_width_m, quad_segs=4) for ln in lines])
    walk = outer.difference(drivable).simplify(0.05)
    polys = lambda g: list(g.geoms) if hasattr(g, "geoms") else [g]  # noqa: E731
    intersections, segments = [], []
    for node in range(len(world.nodes)):
        if world.node_degree[node] >= 3:
            disk = Point(world.nodes[node]).buffer(world._node_trim(node), quad_segs=8)
            intersections += [p for p in polys(drivable.intersection(disk)) if p.area > 1.0]
    inter_union = unary_union(intersections) if intersections else None
    for e, xy in enumerate(world.edge_xy):
        seg = LineString(xy).buffer(cfg.road_half_m, cap_style="flat")
        if inter_union is not None:
            seg = seg.difference(inter_union)
        segments += [p for p in polys(seg.simplify(0.05)) if p.area > 1.0]
    lanes = []
    for ln in world.lanes:
        poly = LineString(ln.xy).buffer(cfg.lane_width_m / 2, cap_style="flat").simplify(0.05)
        lanes.append(LaneSpec(centerline=ln.xy, polygon=poly,
                              is_connector=ln.is_connector, incoming=list(ln.incoming),
                              outgoing=list(ln.outgoing), width_m=cfg.lane_width_m))
    crossings = [Polygon(c["polygon"]) for c in world.crossings]
    stops = [(Polygon(s["polygon"]), [s["crossing"]]) for s in world.stop_lines]
    return MapGeometry(canvas_edge=(cfg.size_m, cfg.size_m), drivable_area=polys(drivable),
                       road_segments=segments, intersections=intersections, lanes=lanes,
                       ped_crossings=crossings, walkways=polys(walk), stop_lines=stops,
                       road_dividers=[xy for xy in world.edge_xy])


def _write_location_map(tmp: Path, cfg: SynthConfig, loc: str) -> tuple[str, str, str, float]:
    """The map expansion JSON and the mask PNG of location ``loc``: (loc, map token, PNG file name, seconds)."""
    from .nuscenes_map import write_map_expansion, write_map_mask_png

    t0 = time.perf_counter()
    world = get_world(loc, cfg.seed, cfg.world_size_m, cfg.world)
    geom = _map_geometry(world)
    write_map_expansion(tmp, loc, geom, seed=cfg.seed)
    mtok = token("map", cfg.seed, loc)
    fn = f"maps/{mtok}.png"
    write_map_mask_png(tmp, fn, geom, resolution_m=0.1)
    return loc, mtok, fn, time.perf_counter() - t0


def generate(out: str | Path, cfg: SynthConfig | None = None, workers: int = 1, overwrite: bool = False,
             progress=None) -> dict:
    """Generate a nuScenes dataroot at ``out``. Returns the manifest (also written as JSON)."""
    cfg = cfg or SynthConfig()
    out = Path(out)
    if cfg.camera_hz < 2.0 and cfg.cameras:
        raise ValueError(f"camera_hz must be >= 2 (the keyframe rate), got {cfg.camera_hz}")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out} exists and is not empty; pass overwrite=True (--overwrite) to replace it")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    t0 = time.perf_counter()
    dirs = [cfg.version, "samples/LIDAR_TOP", "sweeps/LIDAR_TOP", f"lidarseg/{cfg.version}", "maps/expansion"]
    if cfg.cameras:
        for cam in nuscenes_cameras():
            dirs += [f"samples/{cam.channel}", f"sweeps/{cam.channel}"]
    for d in dirs:
        (tmp / d).mkdir(parents=True, exist_ok=True)
    locations = sorted({cfg.location_of(i) for i in range(cfg.n_scenes)})
    t_map = 0.0
    if workers > 1 and cfg.n_scenes > 1:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            futs = [ex.submit(generate_scene, tmp, cfg, i) for i in range(cfg.n_scenes)]
            # The maps too (one task per location, behind the scenes): the parent need not build the worlds again.
            map_futs = [ex.submit(_write_location_map, tmp, cfg, loc) for loc in locations]
            scenes = []
            for f in futs:
                scenes.append(f.result())
                if progress is not None:
                    progress(scenes[-1].name, scenes[-1].n_sweeps, scenes[-1].n_sweeps)
            maps = [f.result() for f in map_futs]
    else:
        scenes = [generate_scene(tmp, cfg, i, progress) for i in range(cfg.n_scenes)]
        maps = [_write_location_map(tmp, cfg, loc) for loc in locations]
    tables = {k: [] for k in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                              "sample_annotation", "instance", "lidarseg")}
    for sc in scenes:
        for k, rows in sc.rows.items():
            tables[k] += rows
    tables["category"] = [dict(token=token("category", n), name=n, description=d, index=i)
                          for i, (n, d) in enumerate(CATEGORIES)]
    tables["attribute"] = [dict(token=t, name=n, description="") for t, n in ATTRIBUTES]
    tables["visibility"] = [dict(token=t, level=lv, description=d) for t, lv, d in VISIBILITY]
    sensors = [("LIDAR_TOP", "lidar")] + ([(c.channel, "camera") for c in nuscenes_cameras()] if cfg.cameras else [])
    tables["sensor"] = [dict(token=token("sensor", ch), channel=ch, modality=m) for ch, m in sensors]
    # Maps: one per location used, shared by every log recorded there.
    tables["map"] = []
    for loc, mtok, fn, seconds in maps:
        logs = [r["token"] for r in tables["log"] if r["location"] == loc]
        tables["map"].append(dict(token=mtok, log_tokens=logs, category="semantic_prior", filename=fn))
        t_map += seconds
    for name, rows in tables.items():
        with open(tmp / cfg.version / f"{name}.json", "w") as f:
            json.dump(rows, f, indent=0)
    size = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file())
    manifest = dict(
        generator="ogmkit.synth.write_nuscenes", config=asdict(cfg), workers=workers,
        scenes=[dict(name=s.name, location=cfg.location_of(i), terrain=TERRAIN_OF_LOCATION[cfg.location_of(i)],
                     sweeps=s.n_sweeps, mean_points_per_sweep=float(np.mean(s.n_points)),
                     seconds=round(s.seconds, 2)) for i, s in enumerate(scenes)],
        map_seconds=round(t_map, 2), total_seconds=round(time.perf_counter() - t0, 2), bytes=size,
        mean_points_per_sweep=float(np.mean([p for s in scenes for p in s.n_points])),
    )
    with open(tmp / "synth_manifest.json", "w") as f:
        json.dump(manifest, f, indent=2)
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return manifest


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--scenes", type=int, default=2)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--version", default="v1.0-synth")
    p.add_argument("--camera-hz", type=float, default=4.0)
    p.add_argument("--no-cameras", action="store_true")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    cfg = SynthConfig(n_scenes=a.scenes, seconds=a.seconds, seed=a.seed, version=a.version,
                      camera_hz=a.camera_hz, cameras=not a.no_cameras)
    m = generate(a.out, cfg, workers=a.workers, overwrite=a.overwrite)
    print(json.dumps({k: m[k] for k in ("total_seconds", "bytes", "mean_points_per_sweep")}))


if __name__ == "__main__":
    main()
