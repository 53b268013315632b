"""Ground segmentation: kernel = reference, accuracy on toy and synthetic-world sweeps, real data."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ogmkit import reference as ref
from ogmkit.geometry import matrix_from_pose, transform_points
from ogmkit.ground import (
    NUSCENES_EGO_BOX,
    RADIAL_DEFAULTS,
    ground_labels,
    ground_metrics,
    prefilter,
    radial_ground,
    ransac_ground,
    segment_ground,
)
from ogmkit.kernels.ground import sector_tables, sectors_kernel

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nuscenes" / "scene-0523-keyframes"
SENSOR = np.array([0.986, 0.0, 1.84])


# ----------------------------------------------------------------- toy sweeps
def terrain(x, y, kind):
    if kind == "flat":
        return 0.02 * np.sin(x / 3.0) * np.cos(y / 4.0)
    # a valley: 6 % up ahead and 4 % up behind, plus a rolling side slope --
    # no single plane fits it
    return 0.06 * np.maximum(x, 0) + 0.04 * np.maximum(-x, 0) + 0.25 * np.sin(y / 12.0)


def toy_sweep(seed: int, kind: str = "flat", n_boxes: int = 14):
    """Points (ego frame) of a simple scene: terrain rings plus boxes; returns (points, is_ground)."""
    rng = np.random.default_rng(seed)
    elev = np.deg2rad(np.linspace(-25.0, -1.5, 24))
    az = np.linspace(0, 2 * np.pi, 540, endpoint=False)
    ee, aa = np.meshgrid(elev + rng.normal(0, 1e-3, elev.shape), az, indexing="ij")
    # cast each beam onto the terrain (fixed point: the terrain is smooth and gentle)
    rr = SENSOR[2] / np.tan(-ee)
    for _ in range(8):
        gx = SENSOR[0] + rr * np.cos(aa)
        gy = SENSOR[1] + rr * np.sin(aa)
        rr = np.maximum((SENSOR[2] - terrain(gx, gy, kind)) / np.tan(-ee), 0.5)
    gx = SENSOR[0] + rr * np.cos(aa)
    gy = SENSOR[1] + rr * np.sin(aa)
    keep = (rr > 2.5) & (rr < 60)
    gx, gy = gx[keep], gy[keep]
    gz = terrain(gx, gy, kind) + rng.normal(0, 0.015, gx.shape)
    pts = [np.c_[gx, gy, gz]]
    lab = [np.ones(gx.size, bool)]
    for _ in range(n_boxes):
        r = rng.uniform(5, 35)
        a = rng.uniform(0, 2 * np.pi)
        cx, cy = SENSOR[0] + r * np.cos(a), SENSOR[1] + r * np.sin(a)
        lx, ly, lz = rng.choice([[4.2, 1.8, 1.5], [0.4, 0.4, 2.5], [8.0, 0.3, 2.0], [1.0, 1.0, 0.8]])
        base = terrain(np.array([cx]), np.array([cy]), kind)[0] + rng.uniform(0.0, 0.05)
        m = 600
        fx = rng.uniform(-lx / 2, lx / 2, m)
        fy = rng.uniform(-ly / 2, ly / 2, m)
        fz = rng.uniform(0.15, lz, m)  # lidar rarely sees the very bottom
        side = rng.integers(0, 4, m)
        fx = np.where(side == 0, -lx / 2, np.where(side == 1, lx / 2, fx))
        fy = np.where(side == 2, -ly / 2, np.where(side == 3, ly / 2, fy))
        pts.append(np.c_[cx + fx, cy + fy, base + fz])
        lab.append(np.zeros(m, bool))
        inside = (np.abs(pts[0][:, 0] - cx) < lx / 2) & (np.abs(pts[0][:, 1] - cy) < ly / 2)
        pts[0] = pts[0][~inside]
        lab[0] = lab[0][~inside]
    p = np.concatenate(pts).astype(np.float32)
    return p, np.concatenate(lab)


# --------------------------------------------------------------- polar bins
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_sectors=st.sampled_from([4, 8, 12, 180, 360, 1080]))
def test_sector_kernel_matches_reference_and_atan2(seed, n_sectors):
    rng = np.random.default_rng(seed)
    xy = rng.normal(0, 10, (2000, 2))
    xy[:10] = [[1, 0], [0, 1], [-1, 0], [0, -1], [1, 1], [-1, 1], [-1, -1], [1, -1], [0, 0], [5, 1e-12]]
    te, lut = sector_tables(n_sectors)
    k = sectors_kernel(xy, 0.0, 0.0, n_sectors, te, lut)
    r = ref.sectors(xy[:, 0], xy[:, 1], n_sectors)
    np.testing.assert_array_equal(k, r)
    assert k.min() >= 0 and k.max() < n_sectors
    # uniform angular bins, up to rounding right at an edge
    ang = np.mod(np.arctan2(xy[:, 1], xy[:, 0]), 2 * np.pi) / (2 * np.pi / n_sectors)
    far_from_edge = np.abs(ang - np.round(ang)) > 1e-9
    np.testing.assert_array_equal(k[far_from_edge], np.floor(ang[far_from_edge]).astype(int) % n_sectors)


# ------------------------------------------------------- kernel = reference
def _ref_radial(pts, keep, origin, **prm):
    p = dict(RADIAL_DEFAULTS, **prm)
    return ref.radial_ground(
        pts, keep, origin[0], origin[1], p["n_sectors"], p["ring_m"], p["max_range_m"], p["z0_m"],
        p["max_step_m"], p["max_spread_m"], p["max_slope"], p["point_tol_m"],
    )


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    kind=st.sampled_from(["flat", "valley"]),
    n_sectors=st.sampled_from([8, 180, 360]),
    ring_m=st.floats(0.2, 1.5),
    max_step=st.floats(0.05, 0.5),
    max_slope=st.floats(0.0, 0.3),
    max_range=st.floats(5.0, 80.0),
    nan_frac=st.floats(0.0, 0.1),
)
def test_radial_kernel_matches_reference(seed, kind, n_sectors, ring_m, max_step, max_slope, max_range, nan_frac):
    pts, _ = toy_sweep(seed, kind, n_boxes=4)
    rng = np.random.default_rng(seed)
    pts[rng.random(len(pts)) < nan_frac, rng.integers(0, 3)] = np.nan
    keep = rng.random(len(pts)) > 0.05
    prm = dict(n_sectors=n_sectors, ring_m=ring_m, max_step_m=max_step, max_slope=max_slope, max_range_m=max_range)
    got, gh = radial_ground(pts, keep, SENSOR[:2], **prm)
    want, gh_ref = _ref_radial(pts, keep, SENSOR, **prm)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(gh, gh_ref)
    assert not got[~keep].any()
    assert not got[~np.isfinite(pts).all(axis=1)].any()


# ------------------------------------------------------------- accuracy
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_radial_beats_plane_fit_on_slopes(seed):
    flat, flat_lab = toy_sweep(seed, "flat")
    slope, slope_lab = toy_sweep(seed, "valley")
    r_flat = ground_metrics(segment_ground(flat, origin_xy=SENSOR[:2]), flat_lab)
    r_slope = ground_metrics(segment_ground(slope, origin_xy=SENSOR[:2]), slope_lab)
    p_flat = ground_metrics(segment_ground(flat, "ransac", origin_xy=SENSOR[:2]), flat_lab)
    p_slope = ground_metrics(segment_ground(slope, "ransac", origin_xy=SENSOR[:2]), slope_lab)
    assert r_flat["f1"] >= 0.95 and r_slope["f1"] >= 0.95, (r_flat, r_slope)
    assert p_flat["f1"] >= 0.95, p_flat
    assert r_slope["f1"] > p_slope["f1"] + 0.05, (r_slope, p_slope)


def test_ransac_returns_a_horizontal_plane_on_flat_ground():
    pts, lab = toy_sweep(5, "flat")
    mask, plane = ransac_ground(pts, origin_xy=SENSOR[:2])
    n = plane[:3] / np.linalg.norm(plane[:3])
    assert abs(n[2]) > 0.99
    assert ground_metrics(mask, lab)["f1"] > 0.95
    # too few candidates: nothing is ground
    mask, plane = ransac_ground(pts[:2])
    assert plane is None and not mask.any()


# ------------------------------------------------------------ pre-filters
@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    use_ego=st.booleans(),
    z_range=st.one_of(st.none(), st.tuples(st.floats(-5, 0), st.floats(0, 5))),
    max_range=st.one_of(st.none(), st.floats(1, 50)),
)
def test_prefilter_matches_reference(seed, use_ego, z_range, max_range):
    rng = np.random.default_rng(seed)
    p = rng.normal(0, 8, (3000, 4)).astype(np.float32)
    p[rng.random(3000) < 0.05, rng.integers(0, 3)] = np.nan
    p[rng.random(3000) < 0.02, 2] = np.inf
    p[:200, :2] = rng.uniform(-1.5, 3.5, (200, 2))  # some in the ego box
    box = NUSCENES_EGO_BOX if use_ego else None
    got = prefilter(p, ego_box=box, z_range=z_range, max_range_m=max_range, centre_xy=(1.0, 0.0))
    keep, n_bad, n_ego, n_z, n_r = ref.prefilter(
        p, box.as_tuple() if box else None, z_range, max_range, (1.0, 0.0)
    )
    np.testing.assert_array_equal(got.keep, keep)
    assert (got.n_nonfinite, got.n_ego, got.n_height, got.n_range) == (n_bad, n_ego, n_z, n_r)
    assert got.n_kept + n_bad + n_ego + n_z + n_r == len(p)


def test_api_errors_and_nan():
    pts, _ = toy_sweep(3)
    pts[::7] = np.nan
    m = segment_ground(pts, origin_xy=SENSOR[:2])
    assert m.dtype == bool and m.shape == (len(pts),)
    assert not m[::7].any()
    assert not segment_ground(pts, "ransac")[::7].any()
    with pytest.raises(ValueError):
        segment_ground(pts, "mrf")
    with pytest.raises(TypeError):
        segment_ground(pts, max_stepp_m=0.2)
    with pytest.raises(ValueError):
        segment_ground(pts, n_sectors=10)  # not a multiple of 4
    with pytest.raises(ValueError):
        segment_ground(pts[:, :2])
    with pytest.raises(ValueError):
        segment_ground(pts, keep=np.ones(3, bool))
    assert not segment_ground(np.zeros((0, 3), np.float32)).any()


# -------------------------------------------------------------- real data
def load_real_sweeps():
    if not REAL.exists():
        pytest.skip(f"real nuScenes keyframes not present at {REAL} (../shared is only on developer machines)")
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-mini", dataroot=str(REAL), verbose=False)
    out = []
    for s in nusc.sample:
        sd = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pts = np.fromfile(os.path.join(nusc.dataroot, sd["filename"]), dtype=np.float32).reshape(-1, 5)
        ego = transform_points(matrix_from_pose(cs["translation"], cs["rotation"]), pts).astype(np.float32)
        out.append((ego, np.asarray(cs["translation"])))
    return out


@pytest.mark.realdata
def test_real_nuscenes_ground_is_plausible():
    for pts, sensor in load_real_sweeps():
        assert np.isfinite(pts).all()
        pf = prefilter(pts, centre_xy=sensor[:2])
        assert pf.n_ego > 1000  # the roof and body of the car
        g = segment_ground(pts, keep=pf.keep, origin_xy=sensor[:2])
        r = np.hypot(pts[:, 0], pts[:, 1])
        road = pf.keep & (np.abs(pts[:, 2]) < 0.15) & (r < 20)
        high = pf.keep & (pts[:, 2] > 1.0)
        assert g[road].mean() > 0.9
        assert g[high].mean() < 0.05
        assert 0.2 < g[pf.keep].mean() < 0.9


# ------------------------------------------------------ synthetic world
@pytest.fixture(scope="session")
def synth_dataroot(request, tmp_path_factory):
    """A tiny synthetic nuScenes dataroot (flat boston-seaport + sloped singapore-onenorth)."""
    try:
        from ogmkit.synth.write_nuscenes import SynthConfig, generate
    except ImportError as e:  # the generator is developed in parallel
        pytest.skip(f"ogmkit.synth.write_nuscenes is not importable: {e}")
    try:  # the project-wide fixture, if there is one, saves a second generation
        return Path(request.getfixturevalue("synth_nuscenes")), "v1.0-synth"
    except pytest.FixtureLookupError:
        root = tmp_path_factory.mktemp("ground_synth") / "nuscenes"
        generate(root, SynthConfig(n_scenes=2, seconds=2.0, seed=3, cameras=False))
        return root, "v1.0-synth"


def test_radial_f1_on_synthetic_world(synth_dataroot):
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from ground_seg import evaluate

    root, version = synth_dataroot
    res = evaluate(str(root), version, methods=("radial", "ransac"))
    scores = res["scores"]
    assert {"boston-seaport", "singapore-onenorth"} <= set(scores)
    for loc in ("boston-seaport", "singapore-onenorth", "all"):
        assert scores[loc]["radial"]["f1"] >= 0.95, (loc, scores[loc])
    # the plane fit is no better than the radial method on the sloped scene
    sl = scores["singapore-onenorth"]
    assert sl["radial"]["f1"] >= sl["ransac"]["f1"], sl


def test_ground_labels():
    lab = np.array([0, 17, 24, 25, 26, 27, 28, 30], np.uint8)
    np.testing.assert_array_equal(ground_labels(lab), [0, 0, 1, 1, 1, 1, 0, 0])
    m = ground_metrics(np.array([1, 1, 0, 0], bool), np.array([1, 0, 1, 0], bool))
    assert m["precision"] == 0.5 and m["recall"] == 0.5 and m["f1"] == 0.5
