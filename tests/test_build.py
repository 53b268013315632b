"""ogmkit build nuscenes: synthetic dataroot -> store -> validate, alignment, resume, bad input."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import REAL_NUSCENES, require
from ogmkit.build import BuildConfig, DaskExecutor, build_scene, build_store
from ogmkit.splits import scenes_of_split
from ogmkit.cli.main import app
from ogmkit.schema import MAP_LAYERS
from ogmkit.sources.base import SourceError, SourceSpec
from ogmkit.store import SceneReader, StoreLock, StoreLocked, open_store, validate_store

VERSION = "v1.0-synth"
runner = CliRunner()


def flat(s: str) -> str:
    return " ".join(s.split())


@pytest.fixture(scope="module")
def store(synth_store):
    return synth_store


def read_all(path: Path) -> dict:
    root = open_store(path)
    out = {}
    for name in sorted(root["scenes"].group_keys()):
        g = root[f"scenes/{name}"]
        out[name] = {k: g[k][:] for k in g.array_keys()}
        out[name]["attrs"] = json.dumps(dict(g.attrs), sort_keys=True)
    return out


def test_store_validates_with_all_arrays(store):
    assert validate_store(store) == []
    root = open_store(store)
    assert root.attrs["grid"]["shape"] == [128, 128]
    assert np.allclose(root.attrs["grid"]["cell_from_ego"], [[-3, 0, 63.5], [0, -3, 63.5], [0, 0, 1]])
    for name in ("synth-0000", "synth-0001"):
        r = SceneReader(root, name)
        assert r.n_frames == 60 and r.attrs["rate_hz"] == 20.0
        g = r.group
        assert g["ogm"].shape == (60, 128, 128) and g["ogm"].dtype == np.uint8
        assert g["ego_pose"].shape == (60, 4, 4) and g["timestamp"].shape == (60,)
        assert g["map"].shape == (60, len(MAP_LAYERS), 128, 128)
        assert g["camera"].shape[1:] == (6, 3, 224, 224) and g["camera_index"].shape == (60, 6)
        assert g["is_keyframe"][:].sum() == 6
        assert r.attrs["modalities"] == {"ogm": True, "map": True, "camera": True}
        p = r.ogm()
        assert (p >= 0.85).any() and (p < 0.2).mean() > 0.3 and np.isclose(p, 0.5).any()
        imgs = r.camera_images(30)
        assert imgs.shape == (6, 3, 224, 224) and imgs.std() > 10


def test_xarray_opens_every_scene(store):
    xr = pytest.importorskip("xarray")
    for name in ("synth-0000", "synth-0001"):
        ds = xr.open_zarr(store, group=f"scenes/{name}")
        assert ds["ogm"].dims == ("time", "y", "x")
        assert float(ds["ogm"].max()) <= 1.0 and ds["ogm"].attrs["units"] == "1"
        assert ds["camera"].dims == ("camera_time", "view", "rgb", "cam_y", "cam_x")
        assert ds.attrs["location"] in ("boston-seaport", "singapore-onenorth")
    meta = json.loads((store / "zarr.json").read_text())
    assert "consolidated_metadata" in meta and meta["consolidated_metadata"]["metadata"]


def test_occupied_cells_cover_agent_boxes(store, synth_nuscenes):
    """>= 95 % of the boxes with >= 20 LiDAR points inside the grid show occupied cells in their footprint."""
    from nuscenes.nuscenes import NuScenes
    nusc = NuScenes(version=VERSION, dataroot=str(synth_nuscenes), verbose=False)
    root = open_store(store)
    hit = total = 0
    for name in ("synth-0000", "synth-0001"):
        r = SceneReader(root, name)
        tokens = r.group["token"][:]
        keys = np.nonzero(r.group["is_keyframe"][:])[0]
        ogm = r.ogm()
        for t in keys:
            sd = nusc.get("sample_data", str(tokens[t]))
            ego_from_world = np.linalg.inv(r.ego_pose(t))
            for a in nusc.get("sample", sd["sample_token"])["anns"]:
                ann = nusc.get("sample_annotation", a)
                if ann["num_lidar_pts"] < 20:
                    continue
                box = nusc.get_box(a)
                corners = box.bottom_corners().T                       # (4, 3) world
                xy = (corners @ ego_from_world[:3, :3].T + ego_from_world[:3, 3])[:, :2]
                if not r.grid.contains(xy).all():
                    continue
                # Cells whose centre lies in the footprint (box shrunk by nothing, grown by half a cell).
                rc = r.grid.cell_from_ego_points(xy)
                lo = np.floor(rc.min(0)).astype(int)
                hi = np.ceil(rc.max(0)).astype(int)
                patch = ogm[t, max(lo[0], 0):hi[0] + 1, max(lo[1], 0):hi[1] + 1]
                total += 1
                hit += bool((patch >= 0.85).any())
    assert total >= 20
    assert hit / total >= 0.95, (hit, total)


def test_map_raster_matches_the_world(store):
    """The drivable-area layer agrees with the synthetic world's road raster at the ego's pose."""
    from ogmkit.synth.world import SURF_ROAD
    from ogmkit.synth.write_nuscenes import get_world
    root = open_store(store)
    for name, loc in (("synth-0000", "boston-seaport"), ("synth-0001", "singapore-onenorth")):
        r = SceneReader(root, name)
        world = get_world(loc, 7, 800.0)
        centres = r.grid.cell_centres().reshape(-1, 2)
        for t in (0, 59):
            T = r.ego_pose(t)
            w = centres @ T[:2, :2].T + T[:2, 3]
            truth = (world.surface_at(w[:, 0], w[:, 1]) == SURF_ROAD).reshape(r.grid.shape)
            agree = (r.group["map"][t, 0] > 0) == truth
            assert agree.mean() > 0.97, (name, t, agree.mean())


def test_planned_trajectory_reader(store):
    r = SceneReader(open_store(store), "synth-0000")
    poses = r.ego_pose()
    traj = r.planned_trajectory(10, horizon=15, stride=2)
    assert traj.shape == (15, 3)
    expect = np.linalg.inv(poses[10]) @ poses[12]
    assert np.allclose(traj[0], expect[:3, 3], atol=1e-4)
    assert traj[:, 0].max() > 1.0                       # the ego drives forward
    tail = r.planned_trajectory(58, horizon=5)
    assert np.allclose(tail[1:], tail[-1])              # past the end the last pose repeats


def test_rerun_skips_complete_scenes(store, synth_nuscenes):
    reports = build_store(SourceSpec("nuscenes", str(synth_nuscenes), VERSION), store, BuildConfig())
    assert [r.status for r in reports] == ["skipped", "skipped"]


def test_second_writer_is_refused(store, synth_nuscenes):
    with StoreLock(store):
        with pytest.raises(StoreLocked, match="being written by another build"):
            build_store(SourceSpec("nuscenes", str(synth_nuscenes), VERSION), store, BuildConfig())
        r = runner.invoke(app, ["build", "nuscenes", "--dataroot", str(synth_nuscenes), "--version", VERSION,
                                "--out", str(store)])
        assert r.exit_code == 3 and "being written by another build" in flat(r.output)


def _build_cmd(dataroot, out):
    return [sys.executable, "-m", "ogmkit.cli.main", "build", "nuscenes", "--dataroot", str(dataroot),
            "--version", VERSION, "--out", str(out), "--workers", "1"]


@pytest.mark.parametrize("when", ["during the first scene", "after the first scene"])
def test_killed_build_resumes_to_the_same_store(store, synth_nuscenes, tmp_path, when):
    out = tmp_path / "killed.zarr"
    proc = subprocess.Popen(_build_cmd(synth_nuscenes, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    target = out / "scenes" / ("synth-0000" if when == "after the first scene" else ".partial-synth-0000")
    while not target.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    if when == "during the first scene":
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert target.exists() or (out / "scenes" / "synth-0000").exists()
    assert validate_store(out) != [] or when == "after the first scene"
    done = subprocess.run(_build_cmd(synth_nuscenes, out), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert validate_store(out) == []
    a, b = read_all(out), read_all(store)
    assert a.keys() == b.keys()
    for name in a:
        for k in b[name]:
            if k == "attrs":
                assert a[name][k] == b[name][k]
            else:
                assert np.array_equal(a[name][k], b[name][k]), (name, k)


# ----------------------------------------------------------------------------- bad input
@pytest.fixture()
def broken(synth_nuscenes, tmp_path):
    """A hard-linked copy of the dataroot; files are replaced (never edited in place)."""
    root = tmp_path / "ds"
    shutil.copytree(synth_nuscenes, root, copy_function=os.link)
    return root


def _scene_lidar_file(root: Path, scene_index: int, keyframe: bool = False, k: int = 3) -> Path:
    sd = json.loads((root / VERSION / "sample_data.json").read_text())
    tag = f"synth{scene_index:04d}"
    files = sorted(r["filename"] for r in sd if "LIDAR_TOP" in r["filename"] and tag in r["filename"]
                   and r["is_key_frame"] == keyframe)
    return root / files[k]


def _replace(path: Path, data: bytes):
    path.unlink()
    path.write_bytes(data)


def _build(root, out, *extra):
    return runner.invoke(app, ["build", "nuscenes", "--dataroot", str(root), "--version", VERSION,
                               "--out", str(out), *extra])


def test_truncated_sweep_fails_only_its_scene(broken, tmp_path):
    f = _scene_lidar_file(broken, 0)
    _replace(f, f.read_bytes()[:-7])
    r = _build(broken, tmp_path / "o.zarr", "--no-cameras")
    out = flat(r.output)
    assert r.exit_code == 1
    assert "failed synth-0000" in out and f.name in out and "truncated or corrupt" in out
    root = open_store(tmp_path / "o.zarr")
    assert list(root["scenes"].group_keys()) == ["synth-0001"]


def test_missing_sweep_file_fails_its_scene(broken, tmp_path):
    f = _scene_lidar_file(broken, 1)
    f.unlink()
    reports = build_store(SourceSpec("nuscenes", str(broken), VERSION), tmp_path / "o.zarr", BuildConfig(cameras=False))
    st = {r.name: r for r in reports}
    assert st["synth-0000"].status == "built" and st["synth-0001"].status == "failed"
    assert "synth-0001" in st["synth-0001"].message and f.name in st["synth-0001"].message


def test_nan_points_are_dropped_and_reported(broken, tmp_path):
    f = _scene_lidar_file(broken, 0)
    pts = np.fromfile(f, dtype=np.float32).reshape(-1, 5)
    pts[:50, :3] = np.nan
    pts[50:60, 0] = np.inf
    _replace(f, pts.tobytes())
    res = build_scene(SourceSpec("nuscenes", str(broken), VERSION), "synth-0000", BuildConfig(cameras=False))
    assert any("60 NaN/inf LiDAR points dropped" in n for n in res.attrs["notes"])
    assert np.isfinite(res.arrays["ogm"]).all()


def test_missing_camera_file_makes_camera_absent(broken, tmp_path):
    sd = json.loads((broken / VERSION / "sample_data.json").read_text())
    cam = sorted(r["filename"] for r in sd if "CAM_BACK_LEFT" in r["filename"] and "synth0000" in r["filename"])[1]
    (broken / cam).unlink()
    reports = build_store(SourceSpec("nuscenes", str(broken), VERSION), tmp_path / "o.zarr", BuildConfig())
    assert all(r.status == "built" for r in reports)
    r0 = SceneReader(open_store(tmp_path / "o.zarr"), "synth-0000")
    assert r0.attrs["modalities"]["camera"] is False and "camera" not in set(r0.group.array_keys())
    assert any(Path(cam).name in n and "camera absent" in n for n in r0.attrs["notes"])
    assert SceneReader(open_store(tmp_path / "o.zarr"), "synth-0001").attrs["modalities"]["camera"] is True
    assert validate_store(tmp_path / "o.zarr") == []


def test_missing_map_expansion_makes_map_absent(broken, tmp_path):
    (broken / "maps" / "expansion" / "singapore-onenorth.json").unlink()
    r = _build(broken, tmp_path / "o.zarr", "--no-cameras")
    assert r.exit_code == 0, r.output
    assert "singapore-onenorth.json" in flat(r.output)
    root = open_store(tmp_path / "o.zarr")
    assert SceneReader(root, "synth-0001").attrs["modalities"]["map"] is False
    assert SceneReader(root, "synth-0000").attrs["modalities"]["map"] is True


def test_missing_table_and_unknown_version_are_clear_errors(broken, tmp_path):
    r = _build(broken, tmp_path / "o.zarr", "--version", "v1.0-nope")
    assert r.exit_code == 2 and "no version folder 'v1.0-nope'" in flat(r.output) and "v1.0-synth" in flat(r.output)
    (broken / VERSION / "ego_pose.json").unlink()
    r = _build(broken, tmp_path / "o.zarr")
    assert r.exit_code == 2 and "missing table" in flat(r.output) and "ego_pose.json" in flat(r.output)


def test_split_selection(synth_nuscenes, tmp_path):
    assert scenes_of_split("train", "nuscenes", ["synth-0000", "synth-0001", "synth-0004"]) == \
        ["synth-0000", "synth-0001"]
    assert "scene-0523" in scenes_of_split("train", "nuscenes") + scenes_of_split("val", "nuscenes")
    assert len(scenes_of_split("train", "nuscenes")) == 700 and len(scenes_of_split("val", "nuscenes")) == 150
    r = _build(synth_nuscenes, tmp_path / "o.zarr", "--split", "nonexistent")
    assert r.exit_code == 2 and "unknown split" in flat(r.output)
    lst = tmp_path / "scenes.txt"
    lst.write_text("synth-0001\n")
    r = _build(synth_nuscenes, tmp_path / "o.zarr", "--split", str(lst), "--no-cameras", "--no-maps")
    assert r.exit_code == 0, r.output
    assert list(open_store(tmp_path / "o.zarr")["scenes"].group_keys()) == ["synth-0001"]


def test_dask_executor_matches_local(store, synth_nuscenes, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None,
                                  processes=True) as cluster, distributed.Client(cluster) as client:
        out = tmp_path / "dask.zarr"
        reports = build_store(SourceSpec("nuscenes", str(synth_nuscenes), VERSION), out, BuildConfig(),
                              scenes=["synth-0001"], executor=DaskExecutor(client=client))
    assert [r.status for r in reports] == ["built"]
    a, b = read_all(out)["synth-0001"], read_all(store)["synth-0001"]
    for k in b:
        assert (a[k] == b[k]) if k == "attrs" else np.array_equal(a[k], b[k]), k


def test_real_keyframes_only_cut_builds(tmp_path):
    root = require(REAL_NUSCENES)
    r = _build(root, tmp_path / "real.zarr", "--version", "v1.0-mini")
    out = flat(r.output)
    assert r.exit_code == 0, r.output
    assert "keyframes only" in out and "map" in out
    assert validate_store(tmp_path / "real.zarr") == []
    sr = SceneReader(open_store(tmp_path / "real.zarr"), "scene-0523")
    assert sr.n_frames == 10 and 1.9 < sr.attrs["rate_hz"] < 2.1
    p = sr.ogm()
    assert np.isfinite(p).all() and (p >= 0.85).any() and (p < 0.2).mean() > 0.3
    assert sr.attrs["modalities"] == {"ogm": True, "map": False, "camera": False}


def test_source_errors_name_scene_and_file(broken):
    from ogmkit.sources.nuscenes import read_pcd_bin
    f = _scene_lidar_file(broken, 0, keyframe=True, k=0)
    _replace(f, b"\x00" * 13)
    with pytest.raises(SourceError, match=f"scene synth-0000: .*{f.name}.*truncated"):
        read_pcd_bin(f, "synth-0000")
