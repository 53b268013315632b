"""Regenerate the pictures in docs/images (used by the README and docs) from synthetic data.

    .venv/bin/python tools/make_figures.py [--dataroot DIR]

Without --dataroot a small dataroot (2 scenes x 6 s) is generated in a temporary folder; it is then
built into a store and rendered with the project's own commands.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from ogmkit.build import BuildConfig, build_store
from ogmkit.sources.base import SourceSpec
from ogmkit.synth.preview import render_keyframe
from ogmkit.synth.write_nuscenes import SynthConfig, generate
from ogmkit.viz import render_nuscenes_sweep, render_scene

DOCS = Path(__file__).resolve().parents[1] / "docs" / "images"


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--dataroot", type=Path)
    a = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp())
    root = a.dataroot
    if root is None:
        root = tmp / "nuscenes"
        generate(root, SynthConfig(n_scenes=2, seconds=6.0, seed=0), workers=2)
    DOCS.mkdir(parents=True, exist_ok=True)
    print(render_keyframe(root, "v1.0-synth", DOCS / "keyframe.png", sample_index=10, scene_index=0))
    print(render_keyframe(root, "v1.0-synth", DOCS / "keyframe_sloped.png", sample_index=10, scene_index=1))
    store = tmp / "data.zarr"
    build_store(SourceSpec("nuscenes", str(root), "v1.0-synth"), store, BuildConfig())
    print(render_scene(store, "synth-0000", DOCS / "frame.png", frames=slice(100, 101), cameras=True, maps=True,
                       trajectory_s=3.0))
    print(render_scene(store, "synth-0001", DOCS / "scene.gif", frames=slice(0, 100), stride=2, maps=True,
                       trajectory_s=2.0))
    sd = json.loads((root / "v1.0-synth" / "sample_data.json").read_text())
    token = [r["token"] for r in sd if r["is_key_frame"] and "LIDAR_TOP" in r["filename"]][3]
    print(render_nuscenes_sweep(root, token, DOCS / "sweep.png"))


if __name__ == "__main__":
    main()
