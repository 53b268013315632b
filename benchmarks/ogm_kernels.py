"""Frames per second of the occupancy kernels on one core, against the NumPy reference.

Stages, on a nuScenes-size sweep (the first real LIDAR_TOP keyframe of
``../shared/data/nuscenes/scene-0523-keyframes``, 34,400 points; a synthetic
stand-in when it is absent) and a 128 x 128 grid at 1/3 m:

* ``ground``: pre-filter (NaN, ego box, height band) + radial ground segmentation;
* ``ism``: the inverse sensor model (exact traversal of every kept return);
* ``both``: the two together, as :func:`ogmkit.occupancy.measure_sweep` runs them;
* ``ism_counts`` / ``both_counts``: the same with ``counts=True`` (exact pass
  counts: every cell step of every ray) instead of the default state-only
  traversal (same cell states, checked in the run);
* ``fusion``: one Dempster-Shafer update with a sub-cell warp (for information);
* the same ``ground`` / ``ism`` / ``both`` with :mod:`ogmkit.reference`.

A Waymo-size sweep (~172,000 points) is made of five copies of the nuScenes
sweep turned by a fifth of its azimuth step about the sensor.  With
``--dataroot`` the first keyframe of that (synthetic) dataroot is timed too.

Numba runs on one thread.  Times are CPU time of the benchmarking thread
(``time.thread_time``), the median of several batches; wall-clock medians are
reported beside them.

    python benchmarks/ogm_kernels.py [--json] [--dataroot DIR --version v1.0-synth]
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ogmkit import reference as ref  # noqa: E402
from ogmkit.geometry import matrix_from_pose, se2, transform_points  # noqa: E402
from ogmkit.grid import GridSpec  # noqa: E402
from ogmkit.ground import NUSCENES_EGO_BOX, RADIAL_DEFAULTS, prefilter, segment_ground  # noqa: E402
from ogmkit.occupancy import OccupancyFusion, inverse_sensor_model, measure_sweep  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "nuscenes" / "scene-0523-keyframes"
NUSCENES_SENSOR = np.array([0.985793, 0.0, 1.84019])


def real_sweep():
    """``(points_ego (N, 5) float32, sensor_xyz, source)`` of the first real keyframe."""
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-mini", dataroot=str(REAL), verbose=False)
    return keyframe(nusc, 0) + (f"nuScenes {nusc.scene[0]['name']} keyframe 0",)


def keyframe(nusc, index: int):
    s = nusc.sample[index]
    sd = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pts = np.fromfile(os.path.join(nusc.dataroot, sd["filename"]), dtype=np.float32).reshape(-1, 5)
    ego = transform_points(matrix_from_pose(cs["translation"], cs["rotation"]), pts).astype(np.float32)
    return ego, np.asarray(cs["translation"], dtype=np.float64)


def stand_in_sweep(n: int = 34_720, seed: int = 0):
    """A nuScenes-like sweep without data: 32 beams x 1085 azimuths over ground and boxes."""
    rng = np.random.default_rng(seed)
    elev = np.deg2rad(np.linspace(-30.0, 10.0, 32))
    az = np.linspace(0, 2 * np.pi, n // 32, endpoint=False)
    ee, aa = np.meshgrid(elev, az, indexing="ij")
    r = np.where(ee < 0, NUSCENES_SENSOR[2] / np.tan(-np.minimum(ee, -1e-3)), 200.0)
    r = np.minimum(r, rng.uniform(3, 60, r.shape) * (rng.random(r.shape) < 0.3) + 1e3 * (rng.random(r.shape) >= 0.3))
    r = np.minimum(r, 100.0)
    x = NUSCENES_SENSOR[0] + r * np.cos(ee) * np.cos(aa)
    y = NUSCENES_SENSOR[1] + r * np.cos(ee) * np.sin(aa)
    z = NUSCENES_SENSOR[2] + r * np.sin(ee)
    pts = np.c_[x.ravel(), y.ravel(), z.ravel(), np.zeros((x.size, 2))].astype(np.float32)
    return pts, NUSCENES_SENSOR.copy(), "synthetic stand-in (no real data found)"


def waymo_size(points: np.ndarray, sensor: np.ndarray, copies: int = 5) -> np.ndarray:
    """``copies`` copies of a sweep, each turned about the sensor by a fraction of the azimuth step."""
    step = 2 * np.pi / 1085 / copies
    out = []
    for k in range(copies):
        t = se2(*sensor[:2], k * step) @ se2(-sensor[0], -sensor[1], 0.0)
        p = points.copy()
        p[:, :2] = (points[:, :2].astype(np.float64) @ t[:2, :2].T + t[:2, 2]).astype(np.float32)
        out.append(p)
    return np.concatenate(out)


def timeit(fn, frames: int, batches: int = 7) -> dict:
    fn()  # compile / warm up
    cpu, wall = [], []
    for _ in range(batches):
        c0, w0 = time.thread_time(), time.perf_counter()
        for _ in range(frames):
            fn()
        cpu.append((time.thread_time() - c0) / frames)
        wall.append((time.perf_counter() - w0) / frames)
    c, w = float(np.median(cpu)), float(np.median(wall))
    return {"ms": 1e3 * c, "frames_per_s": 1.0 / c, "wall_ms": 1e3 * w, "wall_frames_per_s": 1.0 / w,
            "best_ms": 1e3 * float(min(cpu))}


def stages(points, sensor, grid, frames):
    o = sensor[:2]
    pf = prefilter(points, centre_xy=o)
    ground = segment_ground(points, keep=pf.keep, origin_xy=o)

    def f_ground():
        k = prefilter(points, centre_xy=o).keep
        return segment_ground(points, keep=k, origin_xy=o)

    def f_ism():
        return inverse_sensor_model(points, ground, o, grid, keep=pf.keep)

    def f_both():
        return measure_sweep(points, o, grid)

    def f_ism_counts():
        return inverse_sensor_model(points, ground, o, grid, keep=pf.keep, counts=True)

    def f_both_counts():
        return measure_sweep(points, o, grid, counts=True)

    meas = f_ism()
    full = f_ism_counts()
    assert np.array_equal(meas.state, full.state), "state-only traversal disagrees with the full one"
    fus = OccupancyFusion(grid)
    fus.update(meas)
    motion = se2(0.5, 0.02, 0.01)

    def f_fusion():
        return fus.update(meas, motion)

    return {
        "ground": timeit(f_ground, frames),
        "ism": timeit(f_ism, frames),
        "both": timeit(f_both, frames),
        "ism_counts": timeit(f_ism_counts, frames),
        "both_counts": timeit(f_both_counts, frames),
        "fusion": timeit(f_fusion, frames),
        "cell_steps": int(meas.cell_steps),
        "cell_steps_counts": int(full.passes.sum() + full.hits.sum()),
        "points": int(len(points)),
        "rays": int(pf.keep.sum()),
        "ground_points": int(ground.sum()),
    }


def reference_stages(points, sensor, grid, frames=2):
    o = sensor[:2]
    prm = RADIAL_DEFAULTS
    box = NUSCENES_EGO_BOX.as_tuple()

    def r_ground():
        keep = ref.prefilter(points, box, (-3.0, 4.0), None, tuple(o))[0]
        g, _ = ref.radial_ground(points, keep, o[0], o[1], prm["n_sectors"], prm["ring_m"], prm["max_range_m"],
                                 prm["z0_m"], prm["max_step_m"], prm["max_spread_m"], prm["max_slope"],
                                 prm["point_tol_m"])
        return keep, g

    keep, g = r_ground()

    def r_ism():
        return ref.ism_counts(points, keep, g, grid, o)

    def r_both():
        k, gg = r_ground()
        return ref.ism_counts(points, k, gg, grid, o)

    return {"ground": timeit(r_ground, frames, 3), "ism": timeit(r_ism, frames, 3), "both": timeit(r_both, frames, 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--frames", type=int, default=100, help="frames per timing batch (kernels)")
    ap.add_argument("--dataroot", default=None, help="also time the first keyframe of this dataroot")
    ap.add_argument("--version", default="v1.0-synth")
    a = ap.parse_args(argv)
    numba.set_num_threads(1)
    grid = GridSpec()
    if REAL.exists():
        pts, sensor, source = real_sweep()
    else:
        pts, sensor, source = stand_in_sweep()
    kern = stages(pts, sensor, grid, a.frames)
    refs = reference_stages(pts, sensor, grid)
    wpts = waymo_size(pts, sensor)
    wk = stages(wpts, sensor, grid, max(a.frames // 5, 5))
    out = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, numba {numba.__version__}, "
        f"1 numba thread",
        "source": source,
        "grid": grid.to_attr()["shape"],
        "nuscenes": kern,
        "reference": refs,
        "waymo": wk,
        "kernel_frames_per_s": kern["both"]["frames_per_s"],
        "reference_frames_per_s": refs["both"]["frames_per_s"],
        "speedup": kern["both"]["frames_per_s"] / refs["both"]["frames_per_s"],
        "ground_frames_per_s": kern["ground"]["frames_per_s"],
        "ism_frames_per_s": kern["ism"]["frames_per_s"],
        "counts_kernel_frames_per_s": kern["both_counts"]["frames_per_s"],
        "counts_speedup": kern["both_counts"]["frames_per_s"] / refs["both"]["frames_per_s"],
        "state_over_counts_ism": kern["ism"]["frames_per_s"] / kern["ism_counts"]["frames_per_s"],
        "waymo_kernel_frames_per_s": wk["both"]["frames_per_s"],
        "waymo_points": wk["points"],
    }
    if a.dataroot:
        from nuscenes.nuscenes import NuScenes

        nusc = NuScenes(version=a.version, dataroot=a.dataroot, verbose=False)
        sp, ss = keyframe(nusc, 0)
        syn = stages(sp, ss, grid, a.frames)
        out["synthetic"] = syn
        out["synthetic_kernel_frames_per_s"] = syn["both"]["frames_per_s"]
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"{out['date']}  {out['machine']}")
    print(f"sweep: {source}: {kern['points']} points, {kern['rays']} rays after the pre-filter; grid {out['grid']}")
    print(f"{'stage':<10}{'kernel ms':>10}{'kernel fps':>12}{'ref ms':>10}{'ref fps':>9}{'speed-up':>10}{'wall fps':>10}")
    for s in ("ground", "ism", "both"):
        k, r = kern[s], refs[s]
        print(f"{s:<10}{k['ms']:>10.3f}{k['frames_per_s']:>12.0f}{r['ms']:>10.1f}{r['frames_per_s']:>9.2f}"
              f"{k['frames_per_s'] / r['frames_per_s']:>10.0f}{k['wall_frames_per_s']:>10.0f}")
    for s, r in (("ism_counts", "ism"), ("both_counts", "both")):
        k, rr = kern[s], refs[r]
        print(f"{s:<12}{k['ms']:>8.3f}{k['frames_per_s']:>12.0f}{rr['ms']:>10.1f}{rr['frames_per_s']:>9.2f}"
              f"{k['frames_per_s'] / rr['frames_per_s']:>10.0f}{k['wall_frames_per_s']:>10.0f}")
    print(f"cell steps per sweep: {kern['cell_steps']} (state-only traversal) against {kern['cell_steps_counts']} "
          f"(every cell of every ray, counts=True); state-only ISM {out['state_over_counts_ism']:.2f}x the full one")
    print(f"{'fusion':<10}{kern['fusion']['ms']:>10.3f}{kern['fusion']['frames_per_s']:>12.0f}  (DS update + warp)")
    print(f"waymo-size sweep ({wk['points']} points, {wk['rays']} rays): ground {wk['ground']['ms']:.3f} ms, "
          f"ism {wk['ism']['ms']:.3f} ms, both {wk['both']['ms']:.3f} ms = {wk['both']['frames_per_s']:.0f} frames/s")
    if "synthetic" in out:
        sy = out["synthetic"]
        print(f"synthetic keyframe ({sy['points']} points): both {sy['both']['ms']:.3f} ms = "
              f"{sy['both']['frames_per_s']:.0f} frames/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
