"""Shared fixtures: synthetic datasets are generated, never committed."""
from __future__ import annotations

import os
from pathlib import Path

# Two cores are shared by the test process and the processes it starts (builds, Dask, DataLoader
# workers): one BLAS / OpenMP thread each avoids oversubscription that slows torch down many times.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
REAL_NUSCENES = SHARED_DATA / "nuscenes" / "scene-0523-keyframes"
REAL_WAYMO_POSE = SHARED_DATA / "waymo-v2" / "vehicle_pose"


def require(path: Path) -> Path:
    """Skip (with the reason) when real data under ../shared is absent, as in a user's clone."""
    if not path.exists():
        pytest.skip(f"real data not present at {path} (only the project's developers and CI have ../shared)")
    return path


@pytest.fixture(scope="session")
def synth_nuscenes(tmp_path_factory) -> Path:
    """A small synthetic nuScenes dataroot: 2 scenes (flat boston-seaport, sloped singapore-onenorth) x 3 s."""
    from ogmkit.synth.write_nuscenes import SynthConfig, generate

    root = tmp_path_factory.mktemp("synth") / "nuscenes"
    generate(root, SynthConfig(n_scenes=2, seconds=3.0, seed=7, camera_hz=4.0))
    return root


@pytest.fixture(scope="session")
def synth_store(synth_nuscenes, tmp_path_factory) -> Path:
    """The synthetic dataroot built into a store (cameras and maps included)."""
    from ogmkit.build import BuildConfig, build_store
    from ogmkit.sources.base import SourceSpec

    out = tmp_path_factory.mktemp("store") / "data.zarr"
    reports = build_store(SourceSpec("nuscenes", str(synth_nuscenes), "v1.0-synth"), out, BuildConfig())
    assert [r.status for r in reports] == ["built", "built"], reports
    return out
