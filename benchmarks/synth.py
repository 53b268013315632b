"""Generation speed and size of the synthetic nuScenes world.

    python benchmarks/synth.py [--scenes 2] [--seconds 20] [--workers 1] [--json]

Prints total seconds, seconds per scene, LiDAR sweeps per second, points per sweep and dataroot size.
The issue's target: 2 scenes x 20 s in under 2 minutes on one core (--workers 1).
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from ogmkit.synth.write_nuscenes import SynthConfig, generate


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--scenes", type=int, default=2)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--no-cameras", action="store_true")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp())
    try:
        # Warm the Numba cache so compile time is not counted.
        generate(tmp / "warm", SynthConfig(n_scenes=1, seconds=0.5, cameras=False))
        t0 = time.perf_counter()
        m = generate(tmp / "ds", SynthConfig(n_scenes=a.scenes, seconds=a.seconds, cameras=not a.no_cameras),
                     workers=a.workers)
        total = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    sweeps = sum(s["sweeps"] for s in m["scenes"])
    res = dict(scenes=a.scenes, seconds_per_scene=a.seconds, workers=a.workers, cameras=not a.no_cameras,
               total_seconds=round(total, 2), sweeps_per_second=round(sweeps / total, 2),
               mean_points_per_sweep=round(m["mean_points_per_sweep"], 1), bytes=m["bytes"],
               per_scene_seconds=[s["seconds"] for s in m["scenes"]])
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:24s} {v}")


if __name__ == "__main__":
    main()
