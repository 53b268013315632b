"""``make demo``: the main job on the embedded default, a synthetic world in nuScenes format.

Steps (each later capability joins here): generate a synthetic nuScenes dataroot (2 scenes x 20 s),
open it with the official devkit, render a keyframe (LiDAR by class + six cameras), build the L-OGM
store (OGMs, cameras, maps), validate it, and render each scene as a GIF and a frame as a PNG. ogmkit
never imports the model zoo: ``make demo`` then runs ``lopr eval`` on the store (the fixed-frame
baseline's results table and forecast GIFs).
A rerun reuses a complete dataroot generated with the same parameters and resumes the store.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="demo_out")
    p.add_argument("--scenes", type=int, default=2)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args(argv)
    from .synth.write_nuscenes import SynthConfig, generate
    out = Path(a.out)
    root = out / "nuscenes"
    cfg = SynthConfig(n_scenes=a.scenes, seconds=a.seconds)
    t0 = time.perf_counter()
    manifest_path = root / "synth_manifest.json"
    reuse = False
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        from dataclasses import asdict
        reuse = old.get("config") == json.loads(json.dumps(asdict(cfg)))
    if reuse:
        print(f"[1/5] reusing the synthetic dataroot at {root}")
        manifest = json.loads(manifest_path.read_text())
    else:
        print(f"[1/5] generating {a.scenes} synthetic scenes x {a.seconds:.0f} s in nuScenes format ...", flush=True)
        manifest = generate(root, cfg, workers=a.workers, overwrite=True)
        print(f"      {manifest['bytes'] / 1e6:.0f} MB, {manifest['mean_points_per_sweep']:.0f} points per sweep, "
              f"{manifest['total_seconds']:.0f} s")
    print("[2/5] opening it with the official nuscenes-devkit ...", flush=True)
    from nuscenes.nuscenes import NuScenes
    nusc = NuScenes(version=cfg.version, dataroot=str(root), verbose=False)
    for s in nusc.scene:
        loc = nusc.get("log", s["log_token"])["location"]
        print(f"      {s['name']}: {loc}, {s['nbr_samples']} keyframes; {s['description']}")
    print(f"      {len(nusc.sample_data)} sample_data, {len(nusc.sample_annotation)} annotations, "
          f"{len(nusc.lidarseg)} lidarseg label files")
    print("[3/5] rendering a keyframe ...", flush=True)
    from .synth.preview import render_keyframe
    pics = [render_keyframe(root, cfg.version, out / f"keyframe_{s['name']}.png", sample_index=10, scene_index=i)
            for i, s in enumerate(nusc.scene)]
    print("[4/5] building the L-OGM store (ogmkit build nuscenes) ...", flush=True)
    from .build import BuildConfig, LocalExecutor, build_store, summary_dict
    from .sources.base import SourceSpec
    from .store import validate_store
    store = out / "data.zarr"
    reports = build_store(SourceSpec("nuscenes", str(root), cfg.version), store, BuildConfig(),
                          executor=LocalExecutor(a.workers), overwrite=not reuse)
    s = summary_dict(reports)
    print(f"      {s['built']} built, {s['skipped']} skipped, {s['failed']} failed, {s['frames']} frames")
    faults = validate_store(store)
    print("      ogmkit validate: " + ("valid" if not faults else "; ".join(faults)))
    print("[5/5] rendering the scenes (ogmkit viz) ...", flush=True)
    from .viz import render_scene
    anims = [render_scene(store, r.name, out / f"{r.name}.gif", stride=2, maps=True, trajectory_s=2.0)
             for r in reports if r.status != "failed"]
    frame = render_scene(store, reports[0].name, out / "frame.png", frames=slice(200, 201), cameras=True,
                         maps=True, trajectory_s=3.0)
    print(f"\ndone in {time.perf_counter() - t0:.0f} s. Outputs:")
    print(f"  dataroot : {root}   (NuScenes(version='{cfg.version}', dataroot='{root}'))")
    print(f"  store    : {store}   (ogmkit info {store})")
    for pic in pics + anims + [frame]:
        print(f"  picture  : {pic}")
    print(f"  next     : lopr eval --data {store} --split all --models fixed_frame --out {out / 'results'}"
          "   (make demo runs it)")


if __name__ == "__main__":
    main()
