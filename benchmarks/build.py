"""End-to-end build speed: frames per second per core on a synthetic dataroot.

    python benchmarks/build.py [--dataroot DIR --version V] [--json]

Runs ``build_store`` in one process with one Numba thread (so "per core"), after a warm-up build that
compiles the kernels, twice: OGM only (no cameras, no maps) and with six cameras and maps. Without
--dataroot a synthetic dataroot of 2 scenes x 10 s is generated first (not timed).
Targets (issue 4): >= 200 frames/s OGM only, >= 40 frames/s with cameras and maps.
Waymo: a synthetic Waymo v2 segment (64 x 2650 range images, 10 Hz) is generated (not timed) and built
OGM only (`waymo_frames_per_s`); skip with --no-waymo.

Worker scaling (skip with --no-scaling): the demo dataroot (2 scenes x 20 s at 20 Hz = 800 frames)
built OGM only by ``ogmkit build`` in a fresh process with ``--workers 1`` and ``--workers 2``,
alternately, ``--repeats`` times: median wall time, CPU time of the process and its workers per
frame (``cpu_s_per_frame_*``), ``speedup_2_workers`` = wall(1) / wall(2). Fresh processes, because
that is what a user runs: the table reading and the workers' start-up count. The same on
``--scaling-large-scenes`` scenes (default 8, the ``*_8_scenes`` figures), and from the two sizes
the fixed cost of a build (``fixed_s_1_worker``: interpreter, imports, kernels, exit), which bounds
the speed-up of a small build (Amdahl): ``speedup_bound_2_workers`` = (fixed + 2 x scene) / (fixed + scene).

Trainval-sized tables (``--trainval-fixture``, off by default: several GB of memory and minutes):
:mod:`trainval_tables` copies the demo dataroot's tables to nuScenes trainval's row counts
(``--fixture-scenes``, default 850); a fresh process then indexes it (table load and one
descriptor per scene: ``index_s``, ``main_rss_mb``) and builds two scenes with two workers from
descriptors (``worker_rss_mb``: the workers' peak resident memory), beside the same two-scene build
from the demo dataroot's small tables (``worker_rss_mb_small_tables``).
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


def _timed_build(dataroot: Path, out: Path, workers: int) -> tuple[float, float]:
    """(wall s, CPU s of the process and its workers) of one ``ogmkit build`` in a fresh process."""
    import resource
    import subprocess
    import sys

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "ogmkit.cli.main", "build", "nuscenes", "--dataroot", str(dataroot),
                    "--version", "v1.0-synth", "--out", str(out), "--no-cameras", "--no-maps", "--workers",
                    str(workers), "--overwrite"], check=True, capture_output=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)


def index_and_build(dataroot: Path) -> dict:
    """In a fresh process: index every scene (tables + descriptors), then build two with two workers."""
    from ogmkit.build import BuildConfig, LocalExecutor, build_store, open_source, peak_rss_mb
    from ogmkit.sources.base import SourceSpec

    spec = SourceSpec("nuscenes", str(dataroot), "v1.0-synth")
    ex = LocalExecutor(2).start()
    t0 = time.perf_counter()
    src = open_source(spec)
    names = src.scenes()
    descriptors = [src.describe(s) for s in names]
    index_s = time.perf_counter() - t0
    main_rss = peak_rss_mb()
    out = Path(tempfile.mkdtemp()) / "fx.zarr"
    reports = build_store(spec, out, BuildConfig(cameras=False, maps=False), scenes=names[:2], executor=ex)
    ex.close()
    shutil.rmtree(out.parent, ignore_errors=True)
    assert all(r.status == "built" for r in reports), reports
    return {"scenes": len(names), "index_s": round(index_s, 2), "main_rss_mb": round(main_rss),
            "descriptor_kb": round(sum(len(__import__("pickle").dumps(d)) for d in descriptors) / len(names) / 1e3, 1),
            "worker_rss_mb": round(max(r.peak_rss_mb for r in reports))}


def trainval_index(tmp: Path, scenes: int, seconds: float, world_m: float = 800.0) -> dict:
    import subprocess
    import sys

    from trainval_tables import make_fixture

    template = demo_dataroot(tmp, seconds, world_m=world_m)
    fixture = make_fixture(template, tmp / "trainval", scenes=scenes)
    here = str(Path(__file__).resolve())
    run = lambda root: json.loads(subprocess.run([sys.executable, here, "--index-child", str(root)], check=True,
                                                 capture_output=True, text=True).stdout.splitlines()[-1])
    small, big = run(template), run(tmp / "trainval")
    return {"fixture_rows": fixture["rows"], "fixture_table_mb": fixture["table_mb"],
            "fixture_generate_s": fixture["seconds"], "fixture_scenes": big["scenes"], "index_s": big["index_s"],
            "main_rss_mb": big["main_rss_mb"], "worker_rss_mb": big["worker_rss_mb"],
            "descriptor_kb_per_scene": big["descriptor_kb"], "index_s_small_tables": small["index_s"],
            "main_rss_mb_small_tables": small["main_rss_mb"], "worker_rss_mb_small_tables": small["worker_rss_mb"]}


def demo_dataroot(tmp: Path, seconds: float, scenes: int = 2, world_m: float = 800.0) -> Path:
    """The demo dataroot (``scenes`` scenes, 2 by default, OGM only) of ``seconds`` seconds in a ``world_m``
    world (800 m, the generator's default), generated once per run."""
    from ogmkit.synth.write_nuscenes import SynthConfig, generate

    root = tmp / f"demo-{scenes}x{seconds:g}s-{world_m:g}m"
    if not root.exists():
        generate(root, SynthConfig(n_scenes=scenes, seconds=seconds, seed=11, cameras=False, world_size_m=world_m),
                 workers=2)
    return root


def _scaling_on(root: Path, tmp: Path, frames: int, repeats: int, suffix: str = "") -> dict:
    """Median wall and CPU of fresh ``ogmkit build`` processes with 1 and 2 workers, alternately."""
    import statistics

    _timed_build(root, tmp / "scale_warm.zarr", 2)                     # kernels compiled, files cached
    runs = {1: [], 2: []}
    for _ in range(repeats):
        for w in (1, 2):
            runs[w].append(_timed_build(root, tmp / f"scale{w}.zarr", w))
    wall = {w: statistics.median(r[0] for r in runs[w]) for w in runs}
    cpu = {w: statistics.median(r[1] for r in runs[w]) for w in runs}
    return {f"scaling_frames{suffix}": frames, f"wall_s_1_worker{suffix}": round(wall[1], 2),
            f"wall_s_2_workers{suffix}": round(wall[2], 2), f"speedup_2_workers{suffix}": round(wall[1] / wall[2], 3),
            f"cpu_s_per_frame_1_worker{suffix}": round(cpu[1] / frames, 5),
            f"cpu_s_per_frame_2_workers{suffix}": round(cpu[2] / frames, 5),
            f"cpu_ratio_2_to_1{suffix}": round(cpu[2] / cpu[1], 3)}


def worker_scaling(tmp: Path, repeats: int, large_scenes: int) -> dict:
    """On the demo dataroot (2 scenes x 20 s) and, when ``large_scenes``, on one of that many 20 s
    scenes; from the two sizes, the fixed cost of a 1-worker build (start-up and exit, what a
    second worker cannot share): ``fixed_s_1_worker`` = wall(2 scenes) - 2 x (wall per scene)."""
    if repeats == 0:
        return {}
    res = _scaling_on(demo_dataroot(tmp, 20.0), tmp, 800, repeats)
    res["scaling_repeats"] = repeats
    if large_scenes:
        suffix = f"_{large_scenes}_scenes"
        res.update(_scaling_on(demo_dataroot(tmp, 20.0, large_scenes), tmp, 400 * large_scenes, repeats, suffix))
        per_scene = (res["wall_s_1_worker" + suffix] - res["wall_s_1_worker"]) / (large_scenes - 2)
        res["wall_s_per_scene_1_worker"] = round(per_scene, 3)
        fixed = res["wall_s_1_worker"] - 2 * per_scene
        res["fixed_s_1_worker"] = round(fixed, 2)
        # Amdahl: the most two workers could gain on two equal scenes with this fixed part
        res["speedup_bound_2_workers"] = round((fixed + 2 * per_scene) / (fixed + per_scene), 3)
    return res


def per_core_rates(a, tmp: Path) -> dict:
    """Frames per second per core: OGM only, with cameras and maps, and Waymo (one process)."""
    import numba
    numba.set_num_threads(1)
    from ogmkit.build import BuildConfig, build_store, open_source
    from ogmkit.sources.base import SourceSpec
    from ogmkit.synth.write_nuscenes import SynthConfig, generate

    root = a.dataroot
    if root is None:
        root = tmp / "ds"
        generate(root, SynthConfig(n_scenes=2, seconds=a.seconds, seed=11), workers=2)
    spec = SourceSpec("nuscenes", str(root), a.version)
    scenes = open_source(spec).scenes()
    build_store(spec, tmp / "warm.zarr", BuildConfig(), scenes=scenes[:1])      # compile + table load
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
    return res


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--dataroot", type=Path)
    p.add_argument("--version", default="v1.0-synth")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-waymo", action="store_true")
    p.add_argument("--no-scaling", action="store_true")
    p.add_argument("--no-base", action="store_true", help="skip the per-core rates (OGM, cameras, Waymo)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scaling-large-scenes", type=int, default=8,
                   help="also time worker scaling on this many 20 s scenes (0: only the demo's 2)")
    p.add_argument("--trainval-fixture", action="store_true")
    p.add_argument("--fixture-scenes", type=int, default=850)
    p.add_argument("--fixture-seconds", type=float, default=20.0, help="length of the fixture's template scenes")
    p.add_argument("--fixture-world-m", type=float, default=800.0,
                   help="edge of the template scenes' world (default 800 m; smaller: a faster smoke run)")
    p.add_argument("--index-child", type=Path, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.index_child:
        print(json.dumps(index_and_build(a.index_child)))
        return
    tmp = Path(tempfile.mkdtemp())
    try:
        res = {} if a.no_base else per_core_rates(a, tmp)
        if not a.no_scaling:
            res.update(worker_scaling(tmp, a.repeats, a.scaling_large_scenes))
        if a.trainval_fixture:
            res.update(trainval_index(tmp, a.fixture_scenes, a.fixture_seconds, a.fixture_world_m))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:36s} {v}")


if __name__ == "__main__":
    main()
