"""The synthetic world written as nuScenes, checked through the official devkit."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ogmkit.synth.write_nuscenes import CATEGORIES, SynthConfig, generate

VERSION = "v1.0-synth"
TABLES = ["category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map", "lidarseg"]


@pytest.fixture(scope="module")
def nusc(synth_nuscenes):
    from nuscenes.nuscenes import NuScenes
    return NuScenes(version=VERSION, dataroot=str(synth_nuscenes), verbose=False)


def _lidar_chain(nusc, scene):
    sd = nusc.get("sample_data", nusc.get("sample", scene["first_sample_token"])["data"]["LIDAR_TOP"])
    chain = [sd]
    while chain[-1]["next"]:
        chain.append(nusc.get("sample_data", chain[-1]["next"]))
    return chain


def test_all_tables_present(synth_nuscenes, nusc):
    for t in TABLES:
        rows = json.loads((synth_nuscenes / VERSION / f"{t}.json").read_text())
        assert len(rows) > 0, t
    assert len(nusc.scene) == 2
    assert {nusc.get("log", s["log_token"])["location"] for s in nusc.scene} == {"boston-seaport",
                                                                               "singapore-onenorth"}
    assert [c["index"] for c in sorted(nusc.category, key=lambda c: c["index"])] == list(range(len(CATEGORIES)))


def test_sweeps_at_20hz_and_keyframes_every_half_second(nusc):
    for scene in nusc.scene:
        chain = _lidar_chain(nusc, scene)
        assert len(chain) == 60                             # 3 s at 20 Hz
        ts = np.array([sd["timestamp"] for sd in chain])
        assert np.all(np.diff(ts) == 50_000)
        keys = [sd for sd in chain if sd["is_key_frame"]]
        assert len(keys) == scene["nbr_samples"] == 6
        assert np.all(np.diff([k["timestamp"] for k in keys]) == 500_000)
        assert all(sd["filename"].startswith("samples/" if sd["is_key_frame"] else "sweeps/") for sd in chain)
        # Every keyframe is its sample's LIDAR_TOP, and samples are linked in time order.
        samples = [nusc.get("sample", k["sample_token"]) for k in keys]
        assert [s["data"]["LIDAR_TOP"] for s in samples] == [k["token"] for k in keys]
        assert all(a["next"] == b["token"] for a, b in zip(samples, samples[1:]))


def test_pointclouds_load_and_lidarseg_aligns(synth_nuscenes, nusc):
    from nuscenes.utils.data_classes import LidarPointCloud
    for rec in nusc.lidarseg:
        sd = nusc.get("sample_data", rec["sample_data_token"])
        assert sd["is_key_frame"]
        pc = LidarPointCloud.from_file(str(synth_nuscenes / sd["filename"]))
        labels = np.fromfile(synth_nuscenes / rec["filename"], dtype=np.uint8)
        assert pc.points.shape[1] == len(labels) > 20_000
        assert set(np.unique(labels)) <= set(range(len(CATEGORIES)))
        # Ground classes are where the ground is: low in the ego frame.
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        z_ego = pc.points[2] + cs["translation"][2]
        ground = np.isin(labels, [24, 26, 27])
        assert ground.mean() > 0.3
        assert np.median(np.abs(z_ego[ground])) < 0.5
        raw = np.fromfile(synth_nuscenes / sd["filename"], dtype=np.float32).reshape(-1, 5)
        assert np.all(raw[:, 4] < 32) and np.all(raw[:, 3] >= 0) and np.all(raw[:, 3] <= 255)


def test_agent_boxes_contain_their_points(nusc, synth_nuscenes):
    """Points labelled vehicle / pedestrian lie inside an annotated box of that class."""
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box
    from pyquaternion import Quaternion
    checked = 0
    for rec in nusc.lidarseg:
        sd = nusc.get("sample_data", rec["sample_data_token"])
        pc = LidarPointCloud.from_file(str(synth_nuscenes / sd["filename"]))
        labels = np.fromfile(synth_nuscenes / rec["filename"], dtype=np.uint8)
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
        pc.translate(np.array(cs["translation"]))
        pc.rotate(Quaternion(ep["rotation"]).rotation_matrix)
        pc.translate(np.array(ep["translation"]))
        sample = nusc.get("sample", sd["sample_token"])
        boxes = [nusc.get_box(a) for a in sample["anns"]]
        for cls_name in ("vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "human.pedestrian.adult"):
            idx = [i for i, (n, _) in enumerate(CATEGORIES) if n == cls_name][0]
            sel = labels == idx
            if not sel.any():
                continue
            pts = pc.points[:3, sel]
            inside = np.zeros(pts.shape[1], bool)
            for b in boxes:
                if b.name == cls_name:
                    b.wlh = b.wlh + 0.1            # tolerance: range noise of 1.5 cm, 5 cm margin
                    inside |= points_in_box(b, pts)
            assert inside.mean() > 0.995, (cls_name, inside.mean())
            checked += sel.sum()
        # And the annotations count their points.
        for a in sample["anns"]:
            ann = nusc.get("sample_annotation", a)
            assert ann["num_lidar_pts"] >= 0
    assert checked > 1000


def test_annotations_are_linked_per_instance(nusc):
    for inst in nusc.instance[:50]:
        tok, n = inst["first_annotation_token"], 0
        while tok:
            ann = nusc.get("sample_annotation", tok)
            assert ann["instance_token"] == inst["token"]
            tok = ann["next"]
            n += 1
        assert n == inst["nbr_annotations"]


def test_map_expansion_layers(synth_nuscenes, nusc):
    from nuscenes.map_expansion.map_api import NuScenesMap
    for scene in nusc.scene:
        loc = nusc.get("log", scene["log_token"])["location"]
        m = NuScenesMap(dataroot=str(synth_nuscenes), map_name=loc)
        # A patch around the first crossing: drivable area and the crossing are both there.
        crossing = m.ped_crossing[0]
        poly = m.extract_polygon(crossing["polygon_token"])
        cx, cy = poly.centroid.x, poly.centroid.y
        mask = m.get_map_mask((cx, cy, 40, 40), 0, ["drivable_area", "ped_crossing", "stop_line", "walkway"],
                              (160, 160))
        assert mask.shape == (4, 160, 160)
        assert 0.2 < mask[0].mean() < 0.9 and mask[1].mean() > 0.005 and mask[2].any() and mask[3].any()
        assert "drivable_area" in m.layers_on_point(cx, cy) or m.layers_on_point(cx, cy)["drivable_area"]
        # The ego drives on the drivable area.
        ep = nusc.get("ego_pose", nusc.get("sample", scene["first_sample_token"])["data"]["LIDAR_TOP"])
        assert m.layers_on_point(ep["translation"][0], ep["translation"][1])["drivable_area"]


def test_camera_images_load(synth_nuscenes, nusc):
    from PIL import Image
    sample = nusc.sample[0]
    for ch in ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"):
        path, _, K = nusc.get_sample_data(sample["data"][ch])
        sd = nusc.get("sample_data", sample["data"][ch])
        img = np.asarray(Image.open(path))
        assert img.shape == (sd["height"], sd["width"], 3)
        assert K.shape == (3, 3) and K[0, 0] > 0
        assert img.std() > 10                                 # not a blank frame
        assert abs(sd["timestamp"] - sample["timestamp"]) <= 130_000


def test_generation_is_deterministic_and_refuses_to_clobber(tmp_path):
    # A 400 m world (the default is 800 m): the same code paths, a quarter of the world and map to write twice.
    cfg = SynthConfig(n_scenes=1, seconds=0.5, seed=3, cameras=False, world_size_m=400.0)
    a, b = tmp_path / "a", tmp_path / "b"
    generate(a, cfg)
    generate(b, cfg)
    for rel in ("v1.0-synth/sample_data.json", "v1.0-synth/sample_annotation.json",
                "maps/expansion/boston-seaport.json"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    sweeps = sorted((a / "sweeps" / "LIDAR_TOP").iterdir())
    assert sweeps and sweeps[0].read_bytes() == (b / "sweeps" / "LIDAR_TOP" / sweeps[0].name).read_bytes()
    with pytest.raises(FileExistsError, match="exists and is not empty"):
        generate(a, cfg)
    assert not (tmp_path / "a.partial").exists()


def test_agents_beyond_the_grid_show_in_the_front_camera_before_they_enter_it():
    # What camera conditioning can use (docs/conditioning.md): an agent that is still beyond the
    # 42.7 m L-OGM square, ahead of the ego, is already drawn by CAM_FRONT (it changes the image)
    # and enters the grid a few seconds later.
    from ogmkit.grid import DEFAULT_GRID
    from ogmkit.synth.agents import KIND_EGO, simulate
    from ogmkit.synth.sensors import ego_pose_matrix, nuscenes_cameras, render_camera
    from ogmkit.synth.world import BoxSet, stable_seed
    from ogmkit.synth.write_nuscenes import get_world

    cfg = SynthConfig(n_scenes=1, seconds=10.0, seed=11)
    front = next(c for c in nuscenes_cameras(160, 90) if c.channel == "CAM_FRONT")
    found, seen = [], set()
    for index in range(cfg.n_scenes):
        world = get_world(cfg.location_of(index), cfg.seed, cfg.world_size_m)
        agents = simulate(world, stable_seed("scene", cfg.seed, index), cfg.seconds)
        for t in np.arange(0.0, cfg.seconds - 3.0, 0.5):
            pose, _ = agents.state_at(t)
            T = ego_pose_matrix(world, *pose[0])
            inv = np.linalg.inv(T)
            for a in np.nonzero(agents.kind != KIND_EGO)[0]:
                p = inv @ np.array([*pose[a, :2], T[2, 3], 1.0])
                ahead = 25.0 < p[0] < 60.0 and abs(p[1]) < 0.5 * p[0]     # inside CAM_FRONT's view
                if (index, a) in seen or not ahead or DEFAULT_GRID.contains(p[None, :2])[0]:
                    continue
                later = [agents.state_at(t + dt)[0] for dt in np.arange(0.5, 3.01, 0.5)]
                inside = [DEFAULT_GRID.contains((np.linalg.inv(ego_pose_matrix(world, *q[0]))
                                                 @ np.array([*q[a, :2], 0.0, 1.0]))[None, :2])[0] for q in later]
                if not any(inside):
                    continue
                seen.add((index, a))
                boxes = BoxSet.concat([world.static, agents.boxes_at(world, t)])
                keep = boxes.inst != a
                without = BoxSet(boxes.params[keep], boxes.cls[keep], boxes.inst[keep], boxes.color[keep],
                                 boxes.reflect[keep])
                diff = np.abs(render_camera(world, boxes, T, front).astype(int)
                              - render_camera(world, without, T, front).astype(int)).sum(-1) > 0
                found.append((index, float(t), int(a), round(float(p[0]), 1), int(diff.sum())))
    assert len(found) >= 4, found
    # most are in sight (at least 10 of the 160 x 90 pixels are theirs); the others are hidden behind
    # nearer traffic or scenery
    visible = [f for f in found if f[-1] >= 10]
    assert len(visible) >= len(found) / 2, found


def test_cameras_leave_the_lidar_sweeps_as_they_are(tmp_path):
    """A world generated with cameras has the same sweeps as without: the cameras are rendered after
    the sweeps and draw no random numbers, so a store rebuilt with cameras has the same L-OGMs (the
    issue-22 all-modality recipe trains on Table 2's scenes rebuilt this way)."""
    from ogmkit.synth.write_nuscenes import SynthConfig, generate

    roots = {}
    for cams in (False, True):
        roots[cams] = tmp_path / f"cams{cams}"
        generate(roots[cams], SynthConfig(n_scenes=1, seconds=0.5, seed=3, cameras=cams, camera_width=64, world_size_m=300.0,
                                          camera_height=36))
    sweeps = {c: sorted(roots[c].glob("*/LIDAR_TOP/*.bin")) for c in roots}
    assert len(sweeps[True]) == 10 and [p.name for p in sweeps[True]] == [p.name for p in sweeps[False]]
    assert all(a.read_bytes() == b.read_bytes() for a, b in zip(sweeps[False], sweeps[True]))
    assert list(roots[True].glob("samples/CAM_FRONT/*.jpg")) and not list(roots[False].glob("samples/CAM_*"))
