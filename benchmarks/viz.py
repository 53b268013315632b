"""Rendering speed of ``ogmkit viz``: a 20 s scene at 10 Hz (200 frames) to GIF and MP4.

    python benchmarks/viz.py [--store STORE --scene NAME] [--json]

Without --store, a synthetic dataroot of one 20 s scene is generated and built first (not timed).
Target (issue 6): a 20 s scene at 10 Hz to GIF "in seconds, not minutes".
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--store", type=Path)
    p.add_argument("--scene")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    from ogmkit.store import SceneReader, open_store
    from ogmkit.viz import render_scene
    tmp = Path(tempfile.mkdtemp())
    try:
        store, scene = a.store, a.scene
        if store is None:
            from ogmkit.build import BuildConfig, build_store
            from ogmkit.sources.base import SourceSpec
            from ogmkit.synth.write_nuscenes import SynthConfig, generate
            generate(tmp / "ds", SynthConfig(n_scenes=1, seconds=20.0, seed=3))
            store = tmp / "data.zarr"
            build_store(SourceSpec("nuscenes", str(tmp / "ds"), "v1.0-synth"), store, BuildConfig())
        root = open_store(store)
        scene = scene or sorted(root["scenes"].group_keys())[0]
        rate = SceneReader(root, scene).attrs["rate_hz"]
        stride = max(1, int(round(rate / 10.0)))
        render_scene(store, scene, tmp / "warm.gif", frames=slice(0, 10))
        res = {}
        for label, kw, suffix in (("gif_ogm", {}, ".gif"), ("gif_cameras_maps", dict(cameras=True, maps=True), ".gif"),
                                  ("mp4_ogm", {}, ".mp4")):
            t0 = time.perf_counter()
            out = render_scene(store, scene, tmp / f"{label}{suffix}", stride=stride, trajectory_s=2.0, **kw)
            dt = time.perf_counter() - t0
            n = len(range(SceneReader(root, scene).n_frames)[::stride])
            res[f"{label}_seconds"] = round(dt, 2)
            res[f"{label}_frames_per_s"] = round(n / dt, 1)
            res[f"{label}_bytes"] = out.stat().st_size
        res["frames"] = n
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:32s} {v}")


if __name__ == "__main__":
    main()
