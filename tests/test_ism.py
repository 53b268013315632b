"""Inverse sensor model: exact traversal = reference, geometry properties, real sweeps."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ogmkit import reference as ref
from ogmkit.geometry import matrix_from_pose, transform_points
from ogmkit.grid import GridSpec
from ogmkit.occupancy import (
    ego_footprint_mask,
    inverse_sensor_model,
    measure_sweep,
    missing_ray_azimuths,
)

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nuscenes" / "scene-0523-keyframes"


def random_sweep(seed, grid: GridSpec, n: int, spread: float = 1.5, ground_frac: float = 0.5):
    """Random returns around a random origin inside the grid (some far outside it)."""
    rng = np.random.default_rng(seed)
    ext = np.array(grid.extent_m)
    lo = np.array([grid.x_min, grid.y_min])
    origin = lo + rng.uniform(0.02, 0.98, 2) * ext
    pts = np.empty((n, 3), np.float32)
    pts[:, :2] = origin + rng.normal(0, 1, (n, 2)) * ext * spread * rng.uniform(0, 1, (n, 1))
    pts[:, 2] = rng.normal(0, 1, n)
    ground = rng.random(n) < ground_frac
    return pts, ground, origin


# ----------------------------------------------------- kernel = reference
@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    h=st.integers(1, 48),
    w=st.integers(1, 48),
    res=st.floats(0.1, 1.0),
    n=st.integers(1, 400),
    spread=st.floats(0.05, 3.0),
    ground_frac=st.floats(0, 1),
)
def test_kernel_equals_reference_on_random_sweeps(seed, h, w, res, n, spread, ground_frac):
    grid = GridSpec((h, w), res)
    pts, ground, origin = random_sweep(seed, grid, n, spread, ground_frac)
    keep = np.random.default_rng(seed + 1).random(n) > 0.1
    m = inverse_sensor_model(pts, ground, origin, grid, keep=keep, counts=True)
    hits, passes = ref.ism_counts(pts, keep, ground, grid, origin)
    np.testing.assert_array_equal(m.hits, hits)
    np.testing.assert_array_equal(m.passes, passes)
    assert m.n_rays == keep.sum()
    # the state-only traversal (the default): same states and hits, 0 / 1 passes
    fast = inverse_sensor_model(pts, ground, origin, grid, keep=keep)
    assert not fast.counts and fast.n_rays == m.n_rays
    np.testing.assert_array_equal(fast.state, m.state)  # m: counts equal to the reference
    np.testing.assert_array_equal(fast.hits, hits)
    free = hits == 0  # on occupied cells the state-only passes are not needed, nor exact
    np.testing.assert_array_equal(fast.passes[free], (passes[free] > 0).astype(np.int32))
    # every traced ray leaves exactly one pass or hit in its own end cell (in-grid returns)
    assert m.hits.sum() == (keep & ~ground & grid.contains(pts[:, :2].astype(np.float64))).sum()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 500))
def test_kernel_equals_reference_with_origin_on_grid_lines(seed, n):
    # the nuScenes sensor sits at y = 0, exactly on the middle column line of a centred grid
    grid = GridSpec((128, 128), 1 / 3)
    pts, ground, _ = random_sweep(seed, grid, n)
    for origin in [(0.986, 0.0), (0.0, 0.0), (grid.x_max - 1e-9, grid.y_min + 1e-9)]:
        m = inverse_sensor_model(pts, ground, origin, grid, counts=True)
        hits, passes = ref.ism_counts(pts, np.ones(n, bool), ground, grid, origin)
        np.testing.assert_array_equal(m.hits, hits)
        np.testing.assert_array_equal(m.passes, passes)
        fast = inverse_sensor_model(pts, ground, origin, grid)
        np.testing.assert_array_equal(fast.state, m.state)
        np.testing.assert_array_equal(fast.hits, hits)


def lidar_like_case(seed, size, on_line):
    """``(grid, rng, origin)``: a 1/3 m grid of ``size`` cells, the sensor on a grid line (as on
    nuScenes) or anywhere."""
    grid = GridSpec((size, size), 1 / 3)
    rng = np.random.default_rng(seed)
    origin = (0.986, 0.0) if on_line else tuple(rng.uniform(-0.45, 0.45, 2) * np.array(grid.extent_m))
    return grid, rng, origin


def lidar_like_sweep(seed, n_az, n_beams, origin, grid):
    """Rings of ground returns, clutter and long rays, sorted by azimuth like a spinning LiDAR."""
    rng = np.random.default_rng(seed)
    az = np.repeat(np.sort(rng.uniform(0, 2 * np.pi, n_az)), n_beams)
    ring = np.tile(np.geomspace(1.0, 60.0, n_beams), n_az) * rng.uniform(0.97, 1.03, n_az * n_beams)
    obstacle = rng.random(n_az * n_beams) < 0.3
    r = np.where(obstacle, np.minimum(ring, rng.uniform(0.5, 40.0, ring.shape)), ring)
    pts = np.zeros((r.size, 3), np.float32)
    pts[:, 0] = origin[0] + r * np.cos(az)
    pts[:, 1] = origin[1] + r * np.sin(az)
    return pts, ~obstacle


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_az=st.integers(1, 400), n_beams=st.integers(1, 32),
       size=st.integers(8, 160), on_line=st.booleans(), free_missing=st.booleans())
def test_state_traversal_equals_full_traversal_on_lidar_like_sweeps(seed, n_az, n_beams, size, on_line, free_missing):
    # dense sweeps are where the certificate skips most of the work; the sensor on a grid line
    # (nuScenes) or anywhere, with and without the free rays of missing directions
    grid, _, origin = lidar_like_case(seed, size, on_line)
    pts, ground = lidar_like_sweep(seed, n_az, n_beams, origin, grid)
    full = inverse_sensor_model(pts, ground, origin, grid, counts=True, free_missing=free_missing)
    fast = inverse_sensor_model(pts, ground, origin, grid, free_missing=free_missing)
    np.testing.assert_array_equal(fast.state, full.state)
    np.testing.assert_array_equal(fast.hits, full.hits)
    assert (fast.n_rays, fast.n_virtual_rays) == (full.n_rays, full.n_virtual_rays)
    if n_az * n_beams > 2000:  # the certificate does its job on dense sweeps
        assert fast.cell_steps < 0.5 * int(full.passes.sum() + full.hits.sum())


# ------------------------------------------------------------- geometry
def test_single_wall_free_in_front_occupied_on_it_unknown_behind():
    grid = GridSpec((60, 60), 0.5)  # 30 m square, ego at the centre
    y = np.linspace(-6, 6, 400)
    wall = np.c_[np.full_like(y, 10.0), y, np.ones_like(y)]
    m = inverse_sensor_model(wall, np.zeros(len(y), bool), (0.0, 0.0), grid)
    st_ = m.state
    row_wall = grid.cell_index(np.array([[10.0, 0.0]]))[0, 0]
    cols = grid.cell_index(np.c_[np.zeros(9), np.linspace(-4, 4, 9)])[:, 1]
    assert (st_[row_wall, cols] == 1).all()  # on the wall: occupied
    c = grid.cell_centres()
    wedge = (c[..., 0] > 0.5) & (c[..., 0] < 9.5) & (np.abs(c[..., 1]) < 0.55 * c[..., 0])
    assert (st_[wedge] == -1).all()  # in front, inside the wall's shadow cone: free
    behind = grid.cell_index(np.c_[np.linspace(11, 14, 4), np.zeros(4)])[:, 0]
    assert (st_[np.ix_(behind, cols)] == 0).all()  # behind it: unknown
    assert (st_[grid.cell_index(np.array([[-5.0, 0.0]]))[0, 0]] == 0).all()  # nothing behind the ego
    # ground returns on the same spots mark free, never occupied
    mg = inverse_sensor_model(wall, np.ones(len(y), bool), (0.0, 0.0), grid)
    assert mg.hits.sum() == 0 and (mg.state[row_wall, cols] == -1).all()


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 300), h=st.integers(2, 40), w=st.integers(2, 40))
def test_mirroring_points_mirrors_the_grid(seed, n, h, w):
    grid = GridSpec((h, w), 0.4)  # centred: mirror lines are grid lines
    pts, ground, origin = random_sweep(seed, grid, n)
    base = inverse_sensor_model(pts, ground, origin, grid)
    flip_y = pts * np.array([1, -1, 1], np.float32)
    m_y = inverse_sensor_model(flip_y, ground, (origin[0], -origin[1]), grid)
    np.testing.assert_array_equal(m_y.hits, base.hits[:, ::-1])
    np.testing.assert_array_equal(m_y.passes, base.passes[:, ::-1])
    flip_x = pts * np.array([-1, 1, 1], np.float32)
    m_x = inverse_sensor_model(flip_x, ground, (-origin[0], origin[1]), grid)
    np.testing.assert_array_equal(m_x.hits, base.hits[::-1])
    np.testing.assert_array_equal(m_x.passes, base.passes[::-1])


def test_rays_leaving_the_grid_are_clipped():
    grid = GridSpec((20, 20), 1.0)
    # (not exactly diagonal: through lattice corners the kernel, like Amanatides-Woo,
    # also counts one side cell, which the crossing-sort reference does not)
    far = np.array([[1000.0, 0.5, 0.0], [-1e6, -1.1e6, 0.0], [3.2, 1e9, 0.0]], np.float32)
    m = inverse_sensor_model(far, np.zeros(3, bool), (0.5, 0.5), grid, counts=True)
    assert m.hits.sum() == 0
    # the first ray runs straight ahead along one column to the top edge
    col = grid.cell_index(np.array([[0.0, 0.5]]))[0, 1]
    row0 = grid.cell_index(np.array([[0.5, 0.5]]))[0, 0]
    assert (m.passes[: row0 + 1, col] >= 1).all()
    hits, passes = ref.ism_counts(far, np.ones(3, bool), np.zeros(3, bool), grid, (0.5, 0.5))
    np.testing.assert_array_equal(m.passes, passes)
    np.testing.assert_array_equal(inverse_sensor_model(far, np.zeros(3, bool), (0.5, 0.5), grid).state, m.state)


def test_free_missing_rays_and_ego_marking():
    grid = GridSpec()
    origin = (0.986, 0.0)
    empty = np.zeros((0, 3), np.float32)
    m = inverse_sensor_model(empty, np.zeros(0, bool), origin, grid)
    assert not m.observed.any()
    m = inverse_sensor_model(empty, np.zeros(0, bool), origin, grid, free_missing=True)
    assert m.n_virtual_rays == 1080 and m.hits.sum() == 0
    assert m.observed.mean() > 0.95  # rays every 1/3 degree reach nearly every cell
    # one return straight ahead: its bin is not missing
    pt = np.array([[10.0, 0.01, 0.5]], np.float32)
    az = missing_ray_azimuths(pt, np.ones(1, bool), origin, 1080)
    assert len(az) == 1079 and not np.any(np.abs(az) < np.deg2rad(1 / 3))
    # explicit directions (e.g. from a range image)
    m = inverse_sensor_model(empty, np.zeros(0, bool), origin, grid, free_missing=True, missing_azimuths=[0.0])
    row0 = grid.cell_index(np.array(origin)[None])[0, 0]
    assert m.n_virtual_rays == 1 and m.observed.sum() == row0 + 1  # straight ahead to the top edge
    # the ego footprint, marked occupied
    m = inverse_sensor_model(pt, np.zeros(1, bool), origin, grid, mark_ego=True)
    ego = ego_footprint_mask(grid)
    assert ego.sum() == 12 * 6 and (m.state[ego] == 1).all()


def test_bad_inputs():
    grid = GridSpec((10, 10), 1.0)
    pts = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError):
        inverse_sensor_model(pts, np.zeros(3, bool), (100.0, 0.0), grid)
    with pytest.raises(ValueError):
        inverse_sensor_model(pts, np.zeros(2, bool), (0.0, 0.0), grid)
    nan = np.array([[np.nan, 1, 0], [1, np.inf, 0], [2.0, 2.0, 0]], np.float32)
    m = inverse_sensor_model(nan, np.zeros(3, bool), (0.0, 0.0), grid)
    assert m.n_rays == 1 and m.hits.sum() == 1


# ------------------------------------------------------------ real sweeps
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
def test_real_sweeps_through_both_kernels():
    grid = GridSpec()
    near = np.hypot(*np.moveaxis(grid.cell_centres(), -1, 0)) < 12.0
    sweeps = load_real_sweeps()
    assert len(sweeps) == 10
    for k, (pts, sensor) in enumerate(sweeps):
        r = measure_sweep(pts, sensor[:2], grid, free_missing=True)
        m = r.measurement
        assert np.isfinite(pts).all() and r.prefilter.n_nonfinite == 0
        kept = r.prefilter.keep
        road = kept & (np.abs(pts[:, 2]) < 0.15) & (np.hypot(pts[:, 0], pts[:, 1]) < 20)
        assert r.ground[road].mean() > 0.9  # most points near the road height are ground
        s = m.state
        assert (s[near] == 1).sum() > 20  # occupied cells around the ego
        assert (s == -1).mean() > 0.3 and (s == 1).mean() < 0.2
        assert m.n_rays == kept.sum()
        if k == 0:  # the reference agrees on real data too (without the inferred free rays)
            plain = inverse_sensor_model(pts, r.ground, sensor[:2], grid, keep=kept, counts=True)
            hits, passes = ref.ism_counts(pts, kept, r.ground, grid, sensor[:2])
            np.testing.assert_array_equal(plain.hits, hits)
            np.testing.assert_array_equal(plain.passes, passes)
            np.testing.assert_array_equal(m.hits, hits)
            fast = inverse_sensor_model(pts, r.ground, sensor[:2], grid, keep=kept)
            np.testing.assert_array_equal(fast.state, plain.state)  # the state-only traversal
            assert fast.cell_steps < 0.2 * passes.sum()  # ... skips most cell steps here


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_bins=st.sampled_from([4, 360, 1080, 2048]))
def test_azimuth_bins_equal_reference(seed, n_bins):
    from ogmkit.kernels.ground import sector_tables
    from ogmkit.kernels.raycast import azimuth_occupancy_kernel

    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 20, (3000, 3)).astype(np.float32)
    valid = rng.random(3000) > 0.2
    te, lut = sector_tables(n_bins)
    got = azimuth_occupancy_kernel(pts, valid, 0.986, 0.0, n_bins, te, lut)
    np.testing.assert_array_equal(got, ref.azimuth_counts(pts, valid, (0.986, 0.0), n_bins))
    az = missing_ray_azimuths(pts, valid, (0.986, 0.0), n_bins)
    assert len(az) == (got == 0).sum()


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_az=st.integers(1, 300), n_beams=st.integers(1, 32),
       size=st.integers(8, 160), on_line=st.booleans(), ego=st.booleans())
def test_fused_measure_sweep_equals_the_separate_kernels(seed, n_az, n_beams, size, on_line, ego):
    # measure_sweep runs the pre-filter and the radial binning in one pass and labels the ground in
    # the ISM's first pass; the results must be those of prefilter -> segment_ground -> ISM
    from ogmkit.ground import NUSCENES_EGO_BOX, prefilter, segment_ground

    grid, rng, origin = lidar_like_case(seed, size, on_line)
    xy, _ = lidar_like_sweep(seed, n_az, n_beams, origin, grid)
    pts = np.zeros((len(xy), 4), np.float32)
    pts[:, :2] = xy[:, :2]
    pts[:, 2] = rng.normal(0.0, 0.6, len(xy)) * (rng.random(len(xy)) < 0.5)
    pts[rng.random(len(xy)) < 0.01, 1] = np.nan
    box = NUSCENES_EGO_BOX if ego else None
    got = measure_sweep(pts, origin, grid, ego_box=box, max_range_m=30.0)
    pf = prefilter(pts, ego_box=box, max_range_m=30.0, centre_xy=origin)
    ground = segment_ground(pts, keep=pf.keep, origin_xy=origin)
    m = inverse_sensor_model(pts, ground, origin, grid, keep=pf.keep, counts=True)
    np.testing.assert_array_equal(got.prefilter.keep, pf.keep)
    assert (got.prefilter.n_nonfinite, got.prefilter.n_ego, got.prefilter.n_height, got.prefilter.n_range) == (
        pf.n_nonfinite, pf.n_ego, pf.n_height, pf.n_range)
    np.testing.assert_array_equal(got.ground, ground)
    np.testing.assert_array_equal(got.measurement.state, m.state)
    np.testing.assert_array_equal(got.measurement.hits, m.hits)
    full = measure_sweep(pts, origin, grid, ego_box=box, max_range_m=30.0, counts=True)
    np.testing.assert_array_equal(full.measurement.passes, m.passes)
    np.testing.assert_array_equal(full.ground, ground)
