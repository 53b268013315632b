"""World styles of the synthetic city: the suburb default is the world generated before, downtown
puts its buildings side by side at the sidewalk."""
from __future__ import annotations

import hashlib

import numpy as np
import pytest

from ogmkit.synth.world import CLS_MANMADE, WORLD_STYLES, World, WorldConfig, world_overrides

SMALL = dict(location="singapore-onenorth", seed=3, size_m=400.0)   #: 27 suburb lots, 55 downtown


def _world(style: str) -> World:
    return World(WorldConfig(**SMALL, **world_overrides(style)))


def _buildings(world: World) -> np.ndarray:
    """``(N, 8)`` box parameters of the buildings (man-made boxes wider than any wall or pole)."""
    p = world.static.params
    return p[(world.static.cls == CLS_MANMADE) & (p[:, 5] > 3.0)]


def _corners(box: np.ndarray) -> np.ndarray:
    cx, cy, _, _, hl, hw, c, s = box
    local = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]])
    return local @ np.array([[c, s], [-s, c]]) + [cx, cy]


def _setbacks(world: World) -> np.ndarray:
    """Each building's distance from the sidewalk's outer edge (its nearest corner)."""
    edge = world.cfg.road_half_m + world.cfg.sidewalk_width_m
    return np.array([min(world.centre_dist_at(q) for q in _corners(b)) - edge for b in _buildings(world)])


def test_the_default_world_is_the_one_generated_before():
    # Stores, tests and published tables were generated with the suburb world: a style that changed
    # it would silently change them. The fingerprint is of the world built before styles existed.
    w = World(WorldConfig(**{**SMALL, "size_m": 300.0}))
    h = hashlib.sha256(np.round(w.static.params, 4).tobytes() + w.static.cls.tobytes()).hexdigest()
    assert (len(w.static), h[:16]) == (111, "bc5498712a57c84b")
    assert WORLD_STYLES["suburb"] == {} and World(WorldConfig(**SMALL)).cfg == _world("suburb").cfg


def test_downtown_buildings_front_the_sidewalk_side_by_side():
    suburb, downtown = _world("suburb"), _world("downtown")
    lo, hi = WORLD_STYLES["downtown"]["building_setback_m"]
    near = _setbacks(downtown)
    # the nearest corner of a lot on a curve can sit a little closer or farther than its setback
    assert np.median(near) == pytest.approx((lo + hi) / 2, abs=0.3)
    assert np.median(_setbacks(suburb)) > 2.0
    assert len(_buildings(downtown)) > 1.3 * len(_buildings(suburb))


def test_packed_lots_never_overlap():
    world = _world("downtown")
    taken = np.zeros_like(world.surface, np.int32)
    for b in _buildings(world):
        ii, jj = World._rectangle_cells(_corners(b), 0.0, world.surf_res)
        taken[ii, jj] += 1
    assert taken.max() == 1
    # and none stands on the road or the sidewalk
    assert not np.isin(world.surface[taken > 0], (1, 2)).any()


def test_world_overrides_name_the_problem():
    assert world_overrides("downtown")["packed_lots"] is True
    assert world_overrides({"building_gap_m": [1, 2]}) == {"building_gap_m": (1, 2)}
    with pytest.raises(ValueError, match="unknown world style 'city'"):
        world_overrides("city")
    with pytest.raises(ValueError, match=r"unknown WorldConfig field\(s\) \['towers'\]"):
        world_overrides({"towers": 3})
    with pytest.raises(ValueError, match="building_setback_m must be a range"):
        WorldConfig(building_setback_m=(2.0, 1.0))
    with pytest.raises(ValueError, match="sum to at most 1"):
        WorldConfig(building_share=0.9, wall_share=0.2)


def test_the_style_reaches_the_writers():
    from ogmkit.synth.write_nuscenes import SynthConfig, get_world
    from ogmkit.synth.write_waymo import WaymoSynthConfig

    cfg = SynthConfig(n_scenes=1, seed=3, world="downtown", world_size_m=400.0)
    assert WaymoSynthConfig.from_nuscenes(cfg).world == "downtown"
    down = get_world(SMALL["location"], 3, 400.0, cfg.world)
    assert down.cfg.packed_lots and get_world(SMALL["location"], 3, 400.0).cfg.packed_lots is False
    assert get_world(SMALL["location"], 3, 400.0, {"packed_lots": True, "building_share": 0.9,
                                                   "wall_share": 0.08, "building_setback_m": (0.6, 1.2),
                                                   "building_gap_m": (0.8, 3.0)}) is down


def test_the_cli_refuses_an_unknown_world(tmp_path):
    from typer.testing import CliRunner

    from ogmkit.cli.main import app

    r = CliRunner().invoke(app, ["synth", "nuscenes", "--out", str(tmp_path / "x"), "--world", "city"])
    assert r.exit_code != 0 and "unknown world style 'city'" in r.output
    assert not (tmp_path / "x").exists()
