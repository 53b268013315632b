"""End-to-end build speed: frames per second per core on a synthetic dataroot.

    python benchmarks/build.py [--dataroot DIR --version V] [--json]

Runs ``build_store`` in one process with one Numba thread (so "per core"), after a warm-up build that
compiles the kernels, twice: OGM only (no cameras, no maps) and with six cameras and maps. Without
--dataroot a synthetic dataroot of 2 scenes x 10 s is generated first (not timed).
Targets (issue 4): >= 200 frames/s OGM only, >= 40 frames/s with cameras and maps.
Waymo: a synthetic Waymo v2 segment (64 x 2650 range images, 10 Hz) is generated (not timed) and built
OGM only (`waymo_frames_per_s`); skip with --no-waymo.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--dataroot", type=Path)
    p.add_argument("--version", default="v1.0-synth")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-waymo", action="store_true")
    a = p.parse_args(argv)
    import numba
    numba.set_num_threads(1)
    from ogmkit.build import BuildConfig, build_store, open_source
    from ogmkit.sources.base import SourceSpec
    from ogmkit.synth.write_nuscenes import SynthConfig, generate

    tmp = Path(tempfile.mkdtemp())
    try:
        root = a.dataroot
        if root is None:
            root = tmp / "ds"
            generate(root, SynthConfig(n_scenes=2, seconds=a.seconds, seed=11), workers=2)
        spec = SourceSpec("nuscenes", str(root), a.version)
        scenes = open_source(spec).scenes()
        build_store(spec, tmp / "warm.zarr", BuildConfig(), scenes=scenes[:1])      # compile + devkit load
        res = {}
        for label, cfg in (("ogm_only", BuildConfig(cameras=False, maps=False)),
                           ("with_cameras_maps", BuildConfig(cameras=True, maps=True))):
            out = tmp / f"{label}.zarr"
            t0 = time.perf_counter()
            reports = build_store(spec, out, cfg, scenes=scenes)
            dt = time.perf_counter() - t0
            frames = sum(r.frames for r in reports)
            assert all(r.status == "built" for r in reports), reports
            size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
            res[f"{label}_frames_per_s"] = round(frames / dt, 1)
            res[f"{label}_bytes_per_frame"] = round(size / frames)
        res.update(frames=frames, scenes=len(scenes), numba_threads=numba.get_num_threads(), dataroot=str(root))
        if not a.no_waymo:
            from ogmkit.synth.write_waymo import WaymoSynthConfig, generate_waymo
            wroot = tmp / "waymo"
            generate_waymo(wroot, config=WaymoSynthConfig.from_nuscenes(
                SynthConfig(n_scenes=1, seconds=a.seconds, seed=11, cameras=False)))
            wspec = SourceSpec("waymo", str(wroot), "training")
            wscenes = open_source(wspec).scenes()
            build_store(wspec, tmp / "wwarm.zarr", BuildConfig(cameras=False, maps=False), scenes=wscenes)
            t0 = time.perf_counter()
            reports = build_store(wspec, tmp / "waymo.zarr", BuildConfig(cameras=False, maps=False), scenes=wscenes)
            dt = time.perf_counter() - t0
            res["waymo_frames_per_s"] = round(sum(r.frames for r in reports) / dt, 1)
            res["waymo_frames"] = sum(r.frames for r in reports)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:36s} {v}")


if __name__ == "__main__":
    main()
