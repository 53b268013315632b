"""Regenerate the pictures in docs/images (and the README) from a synthetic dataroot.

    .venv/bin/python tools/make_figures.py [--dataroot DIR]

Without --dataroot a small dataroot (2 scenes x 6 s) is generated in a temporary folder.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from ogmkit.synth.preview import render_keyframe
from ogmkit.synth.write_nuscenes import SynthConfig, generate

DOCS = Path(__file__).resolve().parents[1] / "docs" / "images"


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--dataroot", type=Path)
    a = p.parse_args(argv)
    root = a.dataroot
    if root is None:
        root = Path(tempfile.mkdtemp()) / "nuscenes"
        generate(root, SynthConfig(n_scenes=2, seconds=6.0, seed=0), workers=2)
    DOCS.mkdir(parents=True, exist_ok=True)
    print(render_keyframe(root, "v1.0-synth", DOCS / "keyframe.png", sample_index=10, scene_index=0))
    print(render_keyframe(root, "v1.0-synth", DOCS / "keyframe_sloped.png", sample_index=10, scene_index=1))


if __name__ == "__main__":
    main()
