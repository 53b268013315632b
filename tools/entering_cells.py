"""What the map could say about the cells that enter the grid: their Image-Similarity classes, split by
the map's drivable-area layer.

An ego-frame forecast moved along the planned trajectory leaves the cells it does not cover unknown
(``lopr_models.ego_frame.covered_cells``); a fill predicts them. If drivable and off-road entering cells
hold the same classes, the map cannot help a fill. For every ``every``-th window of a store (5 observed
+ ``future`` frames at 10 Hz), this counts the true future classes (occupied ``p >= 0.85``, occluded,
free ``p < 0.2``) of the entering cells, by layer, in percent::

    python tools/entering_cells.py --data data.zarr --split train --every 40 [--scenes synth-0000 ...] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

CLASSES = ("occupied", "occluded", "free")


def entering_cell_shares(data: str, split: str | None = None, scenes: list[str] | None = None, future: int = 30,
                         every: int = 40) -> dict:
    """``{layer: {"cells": n, "occupied_pct": ..., "occluded_pct": ..., "free_pct": ...}}`` for the
    layers ``drivable`` and ``off_road``, plus ``windows`` (how many were read)."""
    import torch

    from lopr_models.data import OGMSequenceDataset
    from lopr_models.ego_frame import covered_cells, future_poses, grid_geometry
    from lopr_models.metrics import discretize

    ds = OGMSequenceDataset(data, split=split, scenes=scenes, observed=5, future=future, maps=True,
                            trajectory=True, location=False)
    geometry = grid_geometry(ds.grid)
    counts = np.zeros((2, 3), np.int64)                      # (off-road, drivable) x classes
    picked = range(0, len(ds), max(1, int(every)))
    for i in picked:
        s = ds[i]
        moves = future_poses(torch.as_tensor(s["pose"])[None], 5, future, "planned")
        covered = covered_cells(moves, tuple(s["ogm"].shape[-2:]), *geometry)[0].numpy()
        cls = discretize(np.asarray(s["ogm"][5:], np.float32))         # 0 occupied, 1 occluded, 2 free
        drivable = np.asarray(s["map"][5:, 0]) > 0
        for layer in (0, 1):
            counts[layer] += np.bincount(cls[~covered & (drivable == bool(layer))], minlength=3)
    out: dict = {"windows": len(picked)}
    for layer, name in ((0, "off_road"), (1, "drivable")):
        n = int(counts[layer].sum())
        out[name] = {"cells": n, **{f"{c}_pct": round(100.0 * counts[layer, k] / max(n, 1), 2)
                                    for k, c in enumerate(CLASSES)}}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="an L-OGM store with maps and poses")
    ap.add_argument("--split", default=None, help="a split of the store (default: every scene)")
    ap.add_argument("--scenes", nargs="*", default=None, help="only these scenes")
    ap.add_argument("--future", type=int, default=30, help="future frames of a window (10 Hz)")
    ap.add_argument("--every", type=int, default=40, help="read every n-th window")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        out = entering_cell_shares(a.data, a.split, a.scenes, a.future, a.every)
    except (FileNotFoundError, ValueError) as e:
        print(f"entering_cells: {e}", file=sys.stderr)
        return 2
    out["seconds"] = round(time.perf_counter() - t0, 1)
    if a.json:
        print(json.dumps(out))
    else:
        print(f"{out['windows']} windows of {a.data}")
        for name in ("off_road", "drivable"):
            r = out[name]
            print(f"  {name:9s} {r['cells']:>10d} cells: " + ", ".join(f"{r[c + '_pct']:.1f} % {c}" for c in CLASSES))
    return 0


if __name__ == "__main__":
    sys.exit(main())
