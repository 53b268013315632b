"""tools/entering_cells.py: the classes of the cells that enter the grid, by map layer."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_entering_cells_counts_every_uncovered_cell_once_by_layer(synth_store):
    sys.path.insert(0, str(REPO / "tools"))
    try:
        from entering_cells import entering_cell_shares
    finally:
        sys.path.remove(str(REPO / "tools"))
    out = entering_cell_shares(str(synth_store), future=4, every=1)
    assert out["windows"] > 0
    for layer in ("drivable", "off_road"):
        r = out[layer]
        assert r["cells"] > 0
        assert sum(r[f"{c}_pct"] for c in ("occupied", "occluded", "free")) == pytest.approx(100.0, abs=0.05)
    # the road ahead is mostly seen free; that is what makes the drivable layer informative at all
    assert out["drivable"]["free_pct"] > out["drivable"]["occupied_pct"]
    fewer = entering_cell_shares(str(synth_store), future=4, every=3)
    assert fewer["windows"] < out["windows"] and fewer["drivable"]["cells"] < out["drivable"]["cells"]


def test_entering_cells_cli_prints_json_and_names_a_missing_store(synth_store, tmp_path):
    run = lambda *a: subprocess.run([sys.executable, str(REPO / "tools" / "entering_cells.py"), *a],  # noqa: E731
                                    capture_output=True, text=True, cwd=REPO)
    r = run("--data", str(synth_store), "--future", "4", "--every", "2", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["off_road"]["cells"] > 0
    r = run("--data", str(tmp_path / "missing.zarr"))
    assert r.returncode == 2 and "missing.zarr" in r.stderr and len(r.stderr.strip().splitlines()) == 1
