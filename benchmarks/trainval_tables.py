"""A trainval-sized nuScenes table fixture, for measuring what indexing full nuScenes costs.

    python benchmarks/trainval_tables.py TEMPLATE_DATAROOT OUT_DATAROOT [--scenes 850]

Copies the tables of a (synthetic) template dataroot until they have nuScenes trainval's row counts:
``--scenes`` scenes of the template's sweeps (400 per 20 s scene at 20 Hz), plus six camera channels
at 12 Hz and five radar channels at 13 Hz as ``sample_data`` rows (each with its ``ego_pose`` row),
and the template's annotations scaled to ``--annotations`` in all (trainval: about 1.17 M). Every
copy gets fresh tokens; the sensor files are shared: ``samples/``, ``sweeps/`` and ``maps/`` are
symbolic links to the template's, and camera / radar rows name files that do not exist (build the
fixture with ``--no-cameras``). Rows are streamed to disk, so generating needs little memory.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
LINKS = ("token", "sample_token", "ego_pose_token", "prev", "next", "scene_token", "log_token", "first_sample_token",
         "last_sample_token", "instance_token", "first_annotation_token", "last_annotation_token")


class _Writer:
    """A JSON list written row by row."""

    def __init__(self, path: Path):
        self.fh, self.first = open(path, "w"), True
        self.fh.write("[")

    def add(self, row: dict) -> None:
        self.fh.write(("" if self.first else ",") + json.dumps(row, separators=(",", ":")))
        self.first = False

    def close(self) -> None:
        self.fh.write("]")
        self.fh.close()


def _renamed(row: dict, k: int) -> dict:
    out = dict(row)
    for key in LINKS:
        if out.get(key):
            out[key] = f"{out[key][:24]}{k:08x}"
    return out


def _sensor_rows(cs_template: dict) -> tuple[list, list]:
    sensors, calibs = [], []
    for i, ch in enumerate(CAMERAS + RADARS):
        s_tok, c_tok = f"{i:02d}sensor{'0' * 24}"[:32], f"{i:02d}calib{'0' * 25}"[:32]
        cam = ch.startswith("CAM")
        sensors.append({"token": s_tok, "channel": ch, "modality": "camera" if cam else "radar"})
        calibs.append({**cs_template, "token": c_tok, "sensor_token": s_tok,
                       "camera_intrinsic": [[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]] if cam else []})
    return sensors, calibs


def _extra_rows(lidar: list[dict], poses: dict, calib_of: dict, k: int, scene_no: int, seconds: float):
    """Camera and radar sample_data (and ego_pose) rows of one scene copy, chained per channel."""
    t0, t1 = lidar[0]["timestamp"], lidar[-1]["timestamp"]
    keys = [r for r in lidar if r["is_key_frame"]]
    for ch, rate in [(c, 12.0) for c in CAMERAS] + [(r, 13.0) for r in RADARS]:
        n = int(seconds * rate)
        c = (CAMERAS + RADARS).index(ch)
        toks = [f"e{c:02x}{scene_no:06x}{i:023x}"[:32] for i in range(n)]   # unique: channel, scene, index
        for i in range(n):
            ts = int(t0 + (t1 - t0) * i / max(n - 1, 1))
            near = min(keys, key=lambda r: abs(r["timestamp"] - ts))
            pose = dict(poses[lidar[min(i * len(lidar) // n, len(lidar) - 1)]["ego_pose_token"]], token=toks[i],
                        timestamp=ts)
            yield "ego_pose", pose
            yield "sample_data", {
                "token": toks[i], "sample_token": f"{near['sample_token'][:24]}{k:08x}", "ego_pose_token": toks[i],
                "calibrated_sensor_token": calib_of[ch], "timestamp": ts, "fileformat": "jpg" if ch[0] == "C" else "pcd",
                "is_key_frame": abs(near["timestamp"] - ts) < 0.5e6 / rate, "height": 900 if ch[0] == "C" else 0,
                "width": 1600 if ch[0] == "C" else 0,
                "filename": f"sweeps/{ch}/{near['sample_token']}__{ch}__{ts}.{'jpg' if ch[0] == 'C' else 'pcd'}",
                "prev": toks[i - 1] if i else "", "next": toks[i + 1] if i + 1 < n else ""}


def make_fixture(template: Path, out: Path, version: str = "v1.0-synth", scenes: int = 850,
                 annotations: int = 1_170_000) -> dict:
    """Write the fixture (module docstring); returns row counts and seconds."""
    t_start = time.perf_counter()
    src = {p.stem: json.loads(p.read_text()) for p in (template / version).glob("*.json")}
    (out / version).mkdir(parents=True, exist_ok=True)
    for d in ("samples", "sweeps", "maps"):
        if (template / d).exists() and not (out / d).exists():
            os.symlink((template / d).resolve(), out / d)
    sensors, calibs = _sensor_rows(src["calibrated_sensor"][0])
    calib_of = {s["channel"]: c["token"] for s, c in zip(sensors, calibs)}
    copies = -(-scenes // len(src["scene"]))
    ann_per_copy = max(1, annotations // copies)
    poses = {p["token"]: p for p in src["ego_pose"]}
    by_scene: dict[str, list] = {}
    sample_scene = {s["token"]: s["scene_token"] for s in src["sample"]}
    for r in src["sample_data"]:
        by_scene.setdefault(sample_scene[r["sample_token"]], []).append(r)
    w = {t: _Writer(out / version / f"{t}.json") for t in ("scene", "log", "sample", "sample_data", "ego_pose",
                                                         "sample_annotation", "instance")}
    counts = dict.fromkeys(w, 0)

    def add(table, row):
        w[table].add(row)
        counts[table] += 1

    n_scene = 0
    for k in range(copies):
        for sc in src["scene"]:
            if n_scene == scenes:
                break
            n_scene += 1
            add("scene", {**_renamed(sc, k), "name": f"{sc['name']}-{k:04d}"})
            lidar = sorted(by_scene[sc["token"]], key=lambda r: r["timestamp"])
            seconds = (lidar[-1]["timestamp"] - lidar[0]["timestamp"]) / 1e6
            for r in lidar:
                add("sample_data", _renamed(r, k))
                add("ego_pose", _renamed(poses[r["ego_pose_token"]], k))
            for table, row in _extra_rows(lidar, poses, calib_of, k, n_scene, seconds):
                add(table, row)
        for table in ("log", "sample", "instance"):
            for row in src[table]:
                add(table, _renamed(row, k))
        for row in src["sample_annotation"][:ann_per_copy]:
            add("sample_annotation", _renamed(row, k))
    for wr in w.values():
        wr.close()
    for table in ("category", "attribute", "visibility", "map"):
        if table in src:
            rows = src[table]
            if table == "map":
                rows = [{**m, "log_tokens": [f"{t[:24]}{k:08x}" for k in range(copies) for t in m["log_tokens"]]}
                        for m in rows]
            (out / version / f"{table}.json").write_text(json.dumps(rows))
    (out / version / "sensor.json").write_text(json.dumps(src["sensor"] + sensors))
    (out / version / "calibrated_sensor.json").write_text(json.dumps(src["calibrated_sensor"] + calibs))
    mb = sum(p.stat().st_size for p in (out / version).glob("*.json")) / 1e6
    return {"rows": counts, "table_mb": round(mb, 1), "seconds": round(time.perf_counter() - t_start, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("template", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--version", default="v1.0-synth")
    ap.add_argument("--scenes", type=int, default=850)
    ap.add_argument("--annotations", type=int, default=1_170_000)
    a = ap.parse_args()
    print(json.dumps(make_fixture(a.template, a.out, a.version, a.scenes, a.annotations)))


if __name__ == "__main__":
    main()
