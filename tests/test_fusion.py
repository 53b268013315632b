"""Fusion: DS / log-odds updates and the warp equal their references; temporal behaviour."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ogmkit import reference as ref
from ogmkit.geometry import matrix_from_pose, relative_se2, se2, se2_from_pose, transform_points
from ogmkit.grid import GridSpec
from ogmkit.kernels.fusion import ds_update_kernel, logodds_update_kernel
from ogmkit.occupancy import Measurement, OccupancyFusion, inverse_sensor_model, logit, measure_sweep, warp_grid

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nuscenes" / "scene-0523-keyframes"


def random_counts(rng, shape):
    hits = (rng.random(shape) < 0.2) * rng.integers(1, 5, shape)
    passes = (rng.random(shape) < 0.6) * rng.integers(1, 50, shape)
    return hits.astype(np.int32), passes.astype(np.int32)


# ------------------------------------------------------ kernels = reference
@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    p_occ=st.floats(0.5, 0.99),
    p_free=st.floats(0.5, 0.99),
    ageing=st.floats(0.0, 1.0),
)
def test_ds_kernel_equals_reference(seed, p_occ, p_free, ageing):
    rng = np.random.default_rng(seed)
    shape = (17, 23)
    mo = rng.random(shape)
    mf = rng.random(shape) * (1 - mo)
    hits, passes = random_counts(rng, shape)
    want_o, want_f = ref.ds_update(mo, mf, hits, passes, p_occ, p_free, ageing)
    got_o, got_f = mo.copy(), mf.copy()
    ds_update_kernel(got_o, got_f, hits, passes, p_occ, p_free, ageing)
    np.testing.assert_allclose(got_o, want_o, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(got_f, want_f, rtol=1e-12, atol=1e-14)
    assert (got_o >= 0).all() and (got_f >= 0).all() and (got_o + got_f <= 1 + 1e-12).all()


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), decay=st.floats(0.5, 1.0))
def test_logodds_kernel_equals_reference(seed, decay):
    rng = np.random.default_rng(seed)
    shape = (11, 7)
    lo = rng.normal(0, 2, shape)
    hits, passes = random_counts(rng, shape)
    args = (logit(0.7), logit(0.4), logit(0.12), logit(0.97))
    want = ref.logodds_update(lo, hits, passes, *args, decay)
    got = lo.copy()
    logodds_update_kernel(got, hits, passes, *args, decay)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    dx=st.floats(-5, 5),
    dy=st.floats(-5, 5),
    yaw=st.floats(-0.5, 0.5),
    h=st.integers(2, 40),
    w=st.integers(2, 40),
)
def test_warp_kernel_equals_scipy(seed, dx, dy, yaw, h, w):
    grid = GridSpec((h, w), 0.5)
    src = np.random.default_rng(seed).random((2, h, w))
    t = se2(dx, dy, yaw)
    got = warp_grid(src, t, grid)
    m = grid.cell_from_ego @ t @ grid.ego_from_cell
    want = ref.warp_bilinear(src, m)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_warp_exact_cases():
    grid = GridSpec((8, 10), 1.0)
    a = np.random.default_rng(0).random((8, 10))
    np.testing.assert_array_equal(warp_grid(a, np.eye(3), grid), a)
    # the ego moved 2 m forward: what was 2 rows up is now under the same cell
    moved = warp_grid(a, se2(2.0, 0.0, 0.0), grid)
    np.testing.assert_allclose(moved[2:], a[:-2])
    np.testing.assert_allclose(moved[:2], 0.0)
    # half a cell to the left: the mean of two neighbours (sub-cell, not an integer shift)
    half = warp_grid(a, se2(0.0, 0.5, 0.0), grid)
    np.testing.assert_allclose(half[:, 1:], 0.5 * (a[:, :-1] + a[:, 1:]))


# ------------------------------------------------------------ temporal
@pytest.mark.parametrize("model", ["ds", "logodds"])
def test_zero_motion_identical_sweeps_converge(model):
    grid = GridSpec((40, 40), 0.5)
    y = np.linspace(-4, 4, 200)
    wall = np.c_[np.full_like(y, 6.0), y, np.ones_like(y)]
    meas = inverse_sensor_model(wall, np.zeros(len(y), bool), (0.0, 0.0), grid)
    fus = OccupancyFusion(grid, model)
    p0 = fus.probability
    assert (p0 == 0.5).all()
    history = []
    for _ in range(200):
        history.append(fus.update(meas, np.eye(3)).astype(np.float64))
    p = history[-1]
    st_ = meas.state
    assert (p[st_ == 0] == 0.5).all()  # never observed: unknown
    assert (p[st_ == 1] > 0.9).all() and (p[st_ == -1] < 0.15).all()
    step = np.abs(history[-1] - history[-2]).max()
    assert step < 1e-6  # converged, not drifting
    # monotone approach to the fixed point
    occ = st_ == 1
    diffs = np.diff([h[occ].mean() for h in history])
    assert (diffs >= -1e-7).all()
    if model == "ds":
        m_o, m_f = fus.masses
        fixed = 0.95 / (1 - 0.05 * 0.9)  # m = 0.95 + 0.05 * 0.9 m
        np.testing.assert_allclose(m_o[occ], fixed, rtol=1e-6)
        np.testing.assert_allclose(p[occ], 0.5 * fixed + 0.5, rtol=1e-6)
    else:
        np.testing.assert_allclose(p[occ], 0.97, rtol=1e-6)
        np.testing.assert_allclose(p[st_ == -1], 0.12, rtol=1e-6)


def test_ageing_fades_to_unknown():
    grid = GridSpec((10, 10), 1.0)
    fus = OccupancyFusion(grid, "ds")
    hits = np.zeros((10, 10), np.int32)
    hits[3, 3] = 1
    fus.update((hits, np.ones_like(hits)))
    empty = np.zeros_like(hits)
    for _ in range(60):
        p = fus.update((empty, empty))
    assert np.abs(p - 0.5).max() < 0.01
    assert 0.5 < p[3, 3]


def test_moving_ego_keeps_static_obstacle_in_place():
    grid = GridSpec((60, 60), 1 / 3)
    fus = OccupancyFusion(grid, "ds")
    pole_world = np.array([8.0, 2.0])
    pose = np.eye(3)
    for k in range(6):
        new_pose = se2(0.37 * k, 0.05 * k, 0.02 * k)  # global_from_ego, moving forward and turning
        pole = (np.linalg.inv(new_pose) @ np.r_[pole_world, 1.0])[:2]
        ring = pole + 0.05 * np.c_[np.cos(np.linspace(0, 6.28, 30)), np.sin(np.linspace(0, 6.28, 30))]
        pts = np.c_[ring, np.zeros(30)].astype(np.float32)
        meas = inverse_sensor_model(pts, np.zeros(30, bool), (0.0, 0.0), grid)
        p = fus.update(meas, relative_se2(pose, new_pose) if k else None)
        pose = new_pose
    r, c = np.unravel_index(np.argmax(p), p.shape)
    expect = grid.cell_index(pole[None])[0]
    assert abs(r - expect[0]) <= 1 and abs(c - expect[1]) <= 1
    assert p.max() > 0.95


def test_channels_and_validation():
    grid = GridSpec((6, 6), 1.0)
    fus = OccupancyFusion(grid)
    h, pz = random_counts(np.random.default_rng(1), (6, 6))
    fus.update(Measurement(h, pz))
    ch = fus.channels(["p_occ", "m_occ", "m_free", "m_unknown", "hits", "passes"])
    assert ch["p_occ"].dtype == np.float32 and ((ch["p_occ"] >= 0) & (ch["p_occ"] <= 1)).all()
    np.testing.assert_allclose(ch["m_occ"] + ch["m_free"] + ch["m_unknown"], 1.0, atol=1e-6)
    np.testing.assert_array_equal(ch["hits"], h)
    np.testing.assert_allclose(ch["p_occ"], 0.5 * ch["m_occ"] + 0.5 * (1 - ch["m_free"]), atol=1e-6)
    with pytest.raises(KeyError):
        fus.channels(["nope"])
    with pytest.raises(AttributeError):
        fus.log_odds
    lo = OccupancyFusion(grid, "logodds")
    lo.update((h, pz))
    assert "log_odds" in lo.channels(["log_odds"])
    with pytest.raises(ValueError):
        OccupancyFusion(grid, "bayes")
    with pytest.raises(ValueError):
        fus.update((np.zeros((3, 3), np.int32), np.zeros((3, 3), np.int32)))


def test_relative_pose_helpers():
    a = se2(10.0, -3.0, 0.4)
    b = se2(11.0, -2.0, 0.5)
    rel = relative_se2(a, b)
    np.testing.assert_allclose(a @ rel, b)
    q = [np.cos(0.2), 0, 0, np.sin(0.2)]  # yaw 0.4
    np.testing.assert_allclose(se2_from_pose([10.0, -3.0, 5.0], q), a, atol=1e-12)


# ------------------------------------------------------------ real data
@pytest.mark.realdata
def test_real_scene_temporal_fusion():
    if not REAL.exists():
        pytest.skip(f"real nuScenes keyframes not present at {REAL} (../shared is only on developer machines)")
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-mini", dataroot=str(REAL), verbose=False)
    grid = GridSpec()
    fus = {m: OccupancyFusion(grid, m) for m in ("ds", "logodds")}
    prev = None
    for s in nusc.sample:
        sd = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        pts = np.fromfile(os.path.join(nusc.dataroot, sd["filename"]), dtype=np.float32).reshape(-1, 5)
        ego = transform_points(matrix_from_pose(cs["translation"], cs["rotation"]), pts).astype(np.float32)
        meas = measure_sweep(ego, cs["translation"][:2], grid).measurement
        pose = se2_from_pose(ep["translation"], ep["rotation"])
        rel = relative_se2(prev, pose) if prev is not None else None
        for f in fus.values():
            p = f.update(meas, rel)
            assert np.isfinite(p).all() and (p >= 0).all() and (p <= 1).all()
        prev = pose
    for f in fus.values():
        p = f.probability
        assert (p > 0.7).sum() > 100 and (p < 0.3).sum() > 2000
