"""What the store's integrity checks cost: the open check every reader runs, checked reads, validate.

    python benchmarks/store_checks.py [--scenes 12] [--frames 400] [--json]

Writes ``--scenes`` nuScenes-shaped scenes with :func:`ogmkit.store.write_scene` into a temporary
store: 400 frames (20 s at 20 Hz) of 128 x 128 OGM and map, poses, timestamps, tokens, and cameras
at 12 Hz (240 camera times x 6 views; zero images, so the file count is real but not the bytes),
about 340 chunk files per scene like a full nuScenes scene. Then times:

* the open check of :class:`lopr_models.data.StoreIndex` (root, scene list, per-scene metadata and
  one ``stat`` per chunk against the manifest), per scene and projected to nuScenes trainval (850
  scenes) and Waymo (1,150 segments);
* reading every 39-frame training window (5 + 15 at stride 2) through
  :class:`ogmkit.integrity.CheckedArray` against the same reads from the bare zarr array;
* ``validate`` and ``validate --deep`` (every chunk checksummed and decoded), per scene.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import cpu_name  # noqa: E402  (benchmarks/ is on sys.path when a script runs)


def write_store(path: Path, scenes: int, frames: int) -> float:
    from ogmkit.grid import GridSpec
    from ogmkit.store import write_scene

    rng = np.random.default_rng(0)
    cam_t = frames * 12 // 20
    t0 = time.perf_counter()
    for k in range(scenes):
        ogm = np.full((frames, 128, 128), 127, np.uint8)
        ogm[:, 40:90, 40:90] = rng.integers(0, 255, (frames, 50, 50), dtype=np.uint8) // 2 * 2 // 2
        pose = np.tile(np.eye(4), (frames, 1, 1))
        pose[:, 0, 3] = np.arange(frames) * 0.4
        ts = np.arange(frames, dtype=np.int64) * 50_000
        cams = dict(camera=np.zeros((cam_t, 6, 3, 224, 224), np.uint8),
                    camera_timestamp=np.repeat(np.arange(cam_t, dtype=np.int64)[:, None] * 83_333, 6, 1),
                    camera_index=np.repeat((np.arange(frames) * 12 // 20)[:, None], 6, 1).astype(np.int32),
                    camera_intrinsic=np.tile(np.eye(3, dtype=np.float32), (6, 1, 1)),
                    camera_extrinsic=np.tile(np.eye(4), (6, 1, 1)))
        write_scene(path, f"scene-{k:04d}", ogm, pose, ts, grid=GridSpec((128, 128), 1 / 3), location="bench",
                    map=(rng.random((frames, 3, 128, 128)) > 0.5).astype(np.uint8),
                    camera_channels=tuple(f"CAM_{i}" for i in range(6)), **cams)
    return (time.perf_counter() - t0) / scenes


def time_open(path: Path, repeats: int = 3) -> float:
    from lopr_models.data import StoreIndex

    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        StoreIndex(path)
        best = min(best, time.perf_counter() - t0)
    return best


def time_reads(path: Path, n_scenes: int, frames: int) -> tuple[float, float, int]:
    """Seconds for every window of every scene, checked and bare."""
    from ogmkit.store import checked_group, open_store

    root = open_store(path)
    starts = range(0, frames - 39, 8)
    checked = bare = 0.0
    for k in range(n_scenes):
        name = f"scene-{k:04d}"
        a, z = checked_group(root, name)["ogm"], root[f"scenes/{name}/ogm"]
        for arr, slot in ((a, 0), (z, 1)):
            t0 = time.perf_counter()
            for s in starts:
                arr[s:s + 39:2]
            dt = time.perf_counter() - t0
            if slot == 0:
                checked += dt
            else:
                bare += dt
    return checked, bare, n_scenes * len(starts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    from ogmkit.store import validate_store

    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "bench.zarr"
        write_s = write_store(store, args.scenes, args.frames)
        files = sum(1 for p in store.rglob("*") if p.is_file())
        open_s = time_open(store)
        checked, bare, windows = time_reads(store, min(args.scenes, 4), args.frames)
        t0 = time.perf_counter()
        assert validate_store(store) == []
        validate_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        assert validate_store(store, deep=True) == []
        deep_s = time.perf_counter() - t0
        mb = sum(p.stat().st_size for p in store.rglob("*") if p.is_file()) / 1e6
    per_scene = open_s / args.scenes
    res = {
        "cpu": cpu_name(), "scenes": args.scenes, "frames_per_scene": args.frames, "files": files, "store_mb": mb,
        "write_s_per_scene": write_s, "open_check_ms_per_scene": 1e3 * per_scene,
        "open_check_s_nuscenes_850": 850 * per_scene, "open_check_s_waymo_1150": 1150 * per_scene,
        "window_read_ms_checked": 1e3 * checked / windows, "window_read_ms_bare": 1e3 * bare / windows,
        "checked_read_overhead_pct": 100 * (checked - bare) / bare,
        "validate_s_per_scene": validate_s / args.scenes, "validate_deep_s_per_scene": deep_s / args.scenes,
        "validate_deep_mb_per_s": mb / deep_s,
    }
    if args.json:
        print(json.dumps(res, indent=1))
        return
    print(f"{args.scenes} scenes x {args.frames} frames, {files} files, {mb:.1f} MB ({res['cpu']})")
    print(f"write_scene: {write_s:.2f} s per scene")
    print(f"open check: {res['open_check_ms_per_scene']:.1f} ms per scene -> nuScenes trainval (850) "
          f"{res['open_check_s_nuscenes_850']:.1f} s, Waymo (1,150) {res['open_check_s_waymo_1150']:.1f} s")
    print(f"39-frame window read: checked {res['window_read_ms_checked']:.2f} ms, bare zarr "
          f"{res['window_read_ms_bare']:.2f} ms ({res['checked_read_overhead_pct']:+.1f} %)")
    print(f"validate: {res['validate_s_per_scene']:.3f} s per scene; --deep {res['validate_deep_s_per_scene']:.3f} s "
          f"per scene ({res['validate_deep_mb_per_s']:.0f} MB/s)")


if __name__ == "__main__":
    main()
