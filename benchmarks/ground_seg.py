"""Ground segmentation against nuScenes-lidarseg labels: precision / recall / F1 of "ground".

Reads every keyframe LIDAR_TOP sweep of a nuScenes-format dataroot (the synthetic
world's, or real nuScenes with lidarseg) through the devkit, moves it into the ego
frame, applies the pipeline's pre-filter and scores each method per location.
Ground truth: lidarseg classes 24-27 (flat.*).  Points the pre-filter drops count
as predicted non-ground (except the ego box's and NaN points, which are left out).

    python benchmarks/ground_seg.py [--dataroot DIR] [--version v1.0-synth] [--json]

Without ``--dataroot`` a small synthetic dataroot is generated in a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ogmkit.geometry import matrix_from_pose, transform_points  # noqa: E402
from ogmkit.ground import ground_labels, ground_metrics, prefilter, segment_ground  # noqa: E402

METHODS = ("radial", "ransac")


def iter_keyframes(nusc, max_samples: int | None = None):
    """Yield ``(location, points_ego (N, 5) float32, sensor_xyz, labels (N,) uint8)``."""
    n = 0
    for scene in nusc.scene:
        location = nusc.get("log", scene["log_token"])["location"]
        tok = scene["first_sample_token"]
        while tok:
            sample = nusc.get("sample", tok)
            sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pts = np.fromfile(os.path.join(nusc.dataroot, sd["filename"]), dtype=np.float32).reshape(-1, 5)
            lab_rec = nusc.get("lidarseg", sd["token"])
            labels = np.fromfile(os.path.join(nusc.dataroot, lab_rec["filename"]), dtype=np.uint8)
            if labels.shape[0] != pts.shape[0]:
                raise ValueError(f"{sd['filename']}: {pts.shape[0]} points but {labels.shape[0]} labels")
            ego = transform_points(matrix_from_pose(cs["translation"], cs["rotation"]), pts).astype(np.float32)
            yield location, ego, np.asarray(cs["translation"], dtype=np.float64), labels
            n += 1
            if max_samples is not None and n >= max_samples:
                return
            tok = sample["next"]


def evaluate(dataroot: str, version: str = "v1.0-synth", methods=METHODS, max_samples: int | None = None,
             params: dict | None = None) -> dict:
    """Scores per location and method: ``{location: {method: metrics}}`` plus ``"all"``."""
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    if not getattr(nusc, "lidarseg", None):
        raise SystemExit(f"{dataroot} ({version}) has no lidarseg labels")
    counts: dict = {}
    timing = {m: [] for m in methods}
    n_frames: dict = {}
    for location, pts, sensor, labels in iter_keyframes(nusc, max_samples):
        n_frames[location] = n_frames.get(location, 0) + 1
        pf = prefilter(pts, centre_xy=sensor[:2])
        base = prefilter(pts, z_range=None).keep  # evaluated points: finite, outside the ego box
        truth = ground_labels(labels)
        for m in methods:
            t0 = time.perf_counter()
            pred = segment_ground(pts, m, keep=pf.keep, origin_xy=sensor[:2], **(params or {}).get(m, {}))
            timing[m].append(time.perf_counter() - t0)
            r = ground_metrics(pred, truth, base)
            for key in (location, "all"):
                c = counts.setdefault(key, {}).setdefault(m, {"tp": 0, "fp": 0, "fn": 0, "n": 0})
                for k in c:
                    c[k] += r[k]
    out: dict = {"dataroot": str(dataroot), "version": version, "frames": n_frames, "scores": {}}
    for key, per_m in counts.items():
        out["scores"][key] = {}
        for m, c in per_m.items():
            p = c["tp"] / (c["tp"] + c["fp"]) if c["tp"] + c["fp"] else 1.0
            r = c["tp"] / (c["tp"] + c["fn"]) if c["tp"] + c["fn"] else 1.0
            f1 = 2 * p * r / (p + r) if p + r else 0.0
            out["scores"][key][m] = {"precision": p, "recall": r, "f1": f1, "points": c["n"]}
    out["ms_per_frame"] = {m: 1e3 * float(np.median(t)) for m, t in timing.items() if t}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataroot", default=None,
                    help="nuScenes-format dataroot with lidarseg; default: generate a small synthetic one "
                         "(2 scenes x 4 s, seed 0) in a temporary folder")
    ap.add_argument("--version", default="v1.0-synth")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--max-samples", type=int, default=None)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    if a.dataroot is None:
        import tempfile

        from ogmkit.synth.write_nuscenes import SynthConfig, generate

        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp) / "synth"
            generate(root, SynthConfig(n_scenes=2, seconds=4.0, seed=0, version=a.version, cameras=False))
            res = evaluate(str(root), a.version, tuple(a.methods.split(",")), a.max_samples)
            res["dataroot"] = "generated: synthetic world, 2 scenes x 4 s, seed 0"
    else:
        res = evaluate(a.dataroot, a.version, tuple(a.methods.split(",")), a.max_samples)
    if a.json:
        print(json.dumps(res))
        return 0
    print(f"dataroot {res['dataroot']} ({res['version']}), keyframes per location: {res['frames']}")
    print(f"{'location':<26}{'method':<8}{'precision':>10}{'recall':>10}{'F1':>8}{'points':>10}")
    for key, per_m in res["scores"].items():
        for m, s in per_m.items():
            print(f"{key:<26}{m:<8}{s['precision']:>10.4f}{s['recall']:>10.4f}{s['f1']:>8.4f}{s['points']:>10d}")
    print("median ms per frame: " + ", ".join(f"{m} {t:.2f}" for m, t in res["ms_per_frame"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
