"""GridSpec: the one axis convention and its exact transforms."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ogmkit.grid import DEFAULT_GRID, GridSpec


def test_defaults():
    g = GridSpec()
    assert g.shape == (128, 128)
    assert g.resolution_m == pytest.approx(1 / 3)
    assert g.extent_m == pytest.approx((128 / 3, 128 / 3))
    assert g.x_max == pytest.approx(64 / 3) and g.y_max == pytest.approx(64 / 3)
    assert g.x_min == pytest.approx(-64 / 3) and g.y_min == pytest.approx(-64 / 3)
    assert DEFAULT_GRID == g


def test_matrix_is_the_agreed_one_and_inverse():
    g = GridSpec()
    r = g.resolution_m
    expect = np.array([[-1 / r, 0, g.x_max / r - 0.5], [0, -1 / r, g.y_max / r - 0.5], [0, 0, 1]])
    np.testing.assert_allclose(g.cell_from_ego, expect)
    np.testing.assert_allclose(g.cell_from_ego @ g.ego_from_cell, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(g.ego_from_cell, np.linalg.inv(expect), atol=1e-12)


def test_axes_forward_is_up_left_is_left():
    g = GridSpec()
    # cell (0, 0) is the far-forward, far-left corner
    x, y = g.ego_from_cell_points(np.array([0.0, 0.0]))
    assert x == pytest.approx(g.x_max - g.resolution_m / 2)
    assert y == pytest.approx(g.y_max - g.resolution_m / 2)
    ahead = g.cell_index(np.array([[10.0, 0.1]]))[0]
    behind = g.cell_index(np.array([[-10.0, 0.1]]))[0]
    left = g.cell_index(np.array([[0.1, 10.0]]))[0]
    right = g.cell_index(np.array([[0.1, -10.0]]))[0]
    assert ahead[0] < 64 < behind[0]
    assert left[1] < 64 < right[1]
    # the ego origin sits at the centre, on the corner of the four middle cells
    np.testing.assert_allclose(g.cell_from_ego_points(np.array([0.0, 0.0])), [63.5, 63.5])


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(1, 300),
    w=st.integers(1, 300),
    res=st.floats(0.05, 2.0),
    off=st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
    seed=st.integers(0, 2**32 - 1),
)
def test_points_match_matrix(h, w, res, off, seed):
    g = GridSpec((h, w), res, off)
    xy = np.random.default_rng(seed).uniform(-50, 50, size=(64, 2))
    hom = np.c_[xy, np.ones(len(xy))] @ g.cell_from_ego.T
    rc = g.cell_from_ego_points(xy)
    np.testing.assert_allclose(rc, hom[:, :2], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(g.ego_from_cell_points(rc), xy, rtol=1e-9, atol=1e-9)
    idx = g.cell_index(xy)
    np.testing.assert_array_equal(idx, np.floor(rc + 0.5).astype(int))
    inside = g.contains(xy)
    expect = (xy[:, 0] < g.x_max) & (xy[:, 0] > g.x_min) & (xy[:, 1] < g.y_max) & (xy[:, 1] > g.y_min)
    assert (inside == expect).all()


def test_cell_centres():
    g = GridSpec((4, 6), 0.5)
    c = g.cell_centres()
    assert c.shape == (4, 6, 2)
    np.testing.assert_allclose(g.cell_from_ego_points(c)[..., 0], np.arange(4)[:, None] * np.ones((1, 6)))
    np.testing.assert_allclose(g.cell_from_ego_points(c)[..., 1], np.ones((4, 1)) * np.arange(6)[None, :])


@pytest.mark.parametrize("g", [GridSpec(), GridSpec((100, 60), 0.25, (-10.0, 2.5)), GridSpec((7, 9), 0.4)])
def test_attr_roundtrip(g):
    a = g.to_attr()
    assert set(a) == {"shape", "resolution_m", "cell_from_ego"}
    s = json.dumps(a)
    back = GridSpec.from_attr(json.loads(s))
    assert back == g
    np.testing.assert_allclose(back.cell_from_ego, g.cell_from_ego)


def test_from_attr_rejects_other_conventions():
    a = GridSpec().to_attr()
    a["cell_from_ego"][0][0] *= -1  # x would run down the rows
    with pytest.raises(ValueError):
        GridSpec.from_attr(a)
    with pytest.raises(ValueError):
        GridSpec.from_attr({"shape": [10, 10], "resolution_m": 0.5, "cell_from_ego": [[1, 0], [0, 1]]})
    # a missing matrix means the centred grid
    assert GridSpec.from_attr({"shape": [10, 12], "resolution_m": 0.5}) == GridSpec((10, 12), 0.5)


def test_frozen_and_validated():
    g = GridSpec()
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.resolution_m = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        GridSpec((0, 10))
    with pytest.raises(ValueError):
        GridSpec(resolution_m=-1.0)
    assert hash(GridSpec()) == hash(GridSpec())


def test_ego_offset_moves_the_grid():
    g = GridSpec(ego_offset_m=(-10.0, 0.0))  # ego 10 m behind the centre: sees further ahead
    assert g.x_max == pytest.approx(64 / 3 + 10)
    assert g.x_min == pytest.approx(-64 / 3 + 10)
    assert g.contains(np.array([[30.0, 0.0]]))[0]
    assert not GridSpec().contains(np.array([[30.0, 0.0]]))[0]
