"""Pictures a run writes: rows of occupancy grids in the :mod:`ogmkit.viz` colours."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["save_image_grid", "image_grid"]


def image_grid(rows: Sequence[np.ndarray], labels: Sequence[str] | None = None, zoom: int = 2) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 picture of occupancy grids: ``rows[r]`` is ``(N, H, W)`` probabilities,
    drawn left to right with the :mod:`ogmkit.viz` colours (free white, occupied black, unknown 0.5
    pale blue), rows separated by a white gap; ``labels`` are drawn at the left of each row."""
    from ogmkit.schema import encode_ogm
    from ogmkit.viz import draw_text, ogm_lut

    lut = ogm_lut()
    gap = 4
    strips = []
    for r, frames in enumerate(rows):
        frames = np.asarray(frames, np.float32)
        tiles = []
        for f in frames:
            rgb = lut[encode_ogm(np.clip(f, 0, 1))]
            rgb = np.repeat(np.repeat(rgb, zoom, 0), zoom, 1)
            tiles.append(rgb)
            tiles.append(np.full((rgb.shape[0], gap, 3), 255, np.uint8))
        strip = np.concatenate(tiles[:-1], 1)
        if labels is not None and r < len(labels):
            strip = draw_text(strip, labels[r], xy=(3, 2), size=12)
        strips.append(strip)
        strips.append(np.full((gap, strip.shape[1], 3), 255, np.uint8))
    return np.concatenate(strips[:-1], 0)


def save_image_grid(path: str | os.PathLike, rows: Sequence[np.ndarray], labels: Sequence[str] | None = None,
                    zoom: int = 2) -> Path:
    """Write :func:`image_grid` as a PNG (atomically)."""
    from PIL import Image

    img = image_grid(rows, labels, zoom)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial.png")
    Image.fromarray(img).save(tmp)
    os.replace(tmp, path)
    return path
