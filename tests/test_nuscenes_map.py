"""The synthetic map expansion loads in the official nuScenes devkit and answers its queries."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
from shapely import affinity
from shapely.geometry import LineString, Point, Polygon, box

pytest.importorskip("nuscenes.map_expansion.map_api")
from nuscenes.map_expansion import arcline_path_utils  # noqa: E402
from nuscenes.map_expansion.map_api import NuScenesMap  # noqa: E402
from nuscenes.utils.map_mask import MapMask  # noqa: E402
from PIL import Image  # noqa: E402

from ogmkit.synth.nuscenes_map import (  # noqa: E402
    LaneSpec,
    MapGeometry,
    fit_arcline_paths,
    lane_token,
    rasterize_polygons,
    write_map_expansion,
    write_map_mask_png,
)

LW = 3.5          # lane width
HALF = LW         # half road width (one lane per direction -> 7 m roads)


def _rot(pts, k, c):
    """Rotate (N, 2) points by k * 90 degrees counter-clockwise about c."""
    a = k * np.pi / 2
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return (np.asarray(pts, float) - c) @ R.T + c


def _rotg(g, k, c):
    return affinity.rotate(g, 90 * k, origin=tuple(c))


def _add_intersection(acc, cx, cy, arm_len, with_extras=True):
    """A 4-way intersection of two 7 m roads centred on (cx, cy), arms ``arm_len`` long beyond the box.

    Built for the west arm (traffic heading east on the south half) and rotated by 90 degree steps.
    Appends to the lists in ``acc``; returns a dict of lane indices for the tests."""
    c = np.array([cx, cy], float)
    lanes: list[LaneSpec] = acc["lanes"]
    x_box = cx - HALF                    # west edge of the intersection box
    x_far = x_box - arm_len
    inc, out = [], []
    for k in range(4):
        # incoming lane of arm k: heads towards the box on the right-hand side
        cl = _rot([[x_far, cy - LW / 2], [x_box, cy - LW / 2]], k, c)
        lanes.append(LaneSpec(cl, _rotg(box(x_far, cy - LW, x_box, cy), k, c)))
        inc.append(len(lanes) - 1)
        cl = _rot([[x_box, cy + LW / 2], [x_far, cy + LW / 2]], k, c)
        lanes.append(LaneSpec(cl, _rotg(box(x_far, cy, x_box, cy + LW), k, c)))
        out.append(len(lanes) - 1)
    th = np.linspace(0, np.pi / 2, 17)
    r_left, r_right = LW + LW / 2, LW / 2
    conn = {}
    for k in range(4):
        base = {
            # straight on to arm k+2, left to arm k+3, right to arm k+1 (right-hand traffic)
            "straight": ((k + 2) % 4, np.array([[x_box, cy - LW / 2], [cx + HALF, cy - LW / 2]])),
            "left": ((k + 3) % 4, np.c_[x_box + r_left * np.sin(th), cy + HALF - r_left * np.cos(th)]),
            "right": ((k + 1) % 4, np.c_[x_box + r_right * np.sin(th), cy - HALF + r_right * np.cos(th)]),
        }
        for kind, (target, cl0) in base.items():
            cl = _rot(cl0, k, c)
            poly = LineString(cl).buffer(LW / 2, cap_style="flat")
            lanes.append(LaneSpec(cl, poly, is_connector=True, incoming=[inc[k]], outgoing=[out[target]]))
            j = len(lanes) - 1
            lanes[inc[k]].outgoing.append(j)
            lanes[out[target]].incoming.append(j)
            conn[(k, kind)] = j
    roads = box(x_far, cy - HALF, cx + HALF + arm_len, cy + HALF).union(
        box(cx - HALF, cy - HALF - arm_len, cx + HALF, cy + HALF + arm_len))
    acc["drivable"].append(roads)
    acc["intersections"].append(box(cx - HALF, cy - HALF, cx + HALF, cy + HALF))
    n_pc0 = len(acc["ped_crossings"])
    for k in range(4):
        acc["road_segments"].append(_rotg(box(x_far, cy - HALF, x_box, cy + HALF), k, c))
        acc["road_dividers"].append(_rot([[x_far, cy], [x_box, cy]], k, c))
        if not with_extras:
            continue
        acc["ped_crossings"].append(_rotg(box(x_box - 5.0, cy - HALF, x_box - 1.0, cy + HALF), k, c))
        # the stop line of arm 3 guards nothing (a STOP_SIGN line)
        guards = [n_pc0 + k] if k != 3 else []
        acc["stop_lines"].append((_rotg(box(x_box - 7.0, cy - HALF, x_box - 6.0, cy), k, c), guards))
        for y0 in (cy - HALF - 2.0, cy + HALF):
            acc["walkways"].append(_rotg(box(x_far, y0, x_box, y0 + 2.0), k, c))
    return {"incoming": inc, "outgoing": out, "connectors": conn}


def _empty_acc():
    return {k: [] for k in ("lanes", "drivable", "intersections", "road_segments", "road_dividers",
                            "ped_crossings", "stop_lines", "walkways")}


def _geometry(acc, canvas, **extra) -> MapGeometry:
    return MapGeometry(canvas_edge=canvas, drivable_area=acc["drivable"], road_segments=acc["road_segments"],
                       intersections=acc["intersections"], lanes=acc["lanes"], ped_crossings=acc["ped_crossings"],
                       walkways=acc["walkways"], stop_lines=acc["stop_lines"], road_dividers=acc["road_dividers"],
                       **extra)


def small_city():
    acc = _empty_acc()
    info = _add_intersection(acc, 100.0, 100.0, arm_len=90.0 - HALF)
    # a separate car park: drivable ring with a hole (the hole is an island) and a carpark area inside it
    ring = box(15.0, 15.0, 75.0, 75.0).difference(box(35.0, 35.0, 55.0, 55.0))
    acc["drivable"].append(ring)
    geom = _geometry(acc, (200.0, 200.0), carpark_areas=[box(15.0, 15.0, 75.0, 30.0)],
                     lane_dividers=[np.array([[15.0, 22.5], [75.0, 22.5]])])
    return geom, info


@pytest.fixture(scope="module")
def small_map(tmp_path_factory):
    root = tmp_path_factory.mktemp("nusc_map")
    geom, info = small_city()
    path = write_map_expansion(root, "boston-seaport", geom, seed=7)
    nusc_map = NuScenesMap(dataroot=str(root), map_name="boston-seaport")
    return root, path, geom, info, nusc_map


def _max_dev(points_xy, centerline):
    """Symmetric max distance between discretised points and the centre line."""
    line = LineString(centerline)
    d1 = max(line.distance(Point(p)) for p in points_xy)
    disc = LineString(points_xy)
    d2 = max(disc.distance(Point(p)) for p in LineString(centerline).segmentize(0.25).coords)
    return max(d1, d2)


def test_file_layout_and_load(small_map):
    root, path, geom, _, nusc_map = small_map
    assert path == root / "maps" / "expansion" / "boston-seaport.json"
    obj = json.loads(path.read_text())
    for layer in ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
                  "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
                  "arcline_path_3", "connectivity", "lane_connector", "canvas_edge", "version"):
        assert layer in obj, layer
    assert obj["version"] == "1.3" and obj["canvas_edge"] == [200.0, 200.0]
    n_conn = sum(s.is_connector for s in geom.lanes)
    assert len(nusc_map.lane) == len(geom.lanes) - n_conn == 8
    assert len(nusc_map.lane_connector) == n_conn == 12
    assert len(nusc_map.ped_crossing) == 4 and len(nusc_map.stop_line) == 4 and len(nusc_map.walkway) == 8
    assert sum(r["is_intersection"] for r in nusc_map.road_segment) == 1
    assert all(r["drivable_area_token"] for r in nusc_map.road_segment)
    assert len(nusc_map.drivable_area) == 2
    assert any(h for p in nusc_map.polygon for h in p["holes"])
    assert all(nusc_map.extract_polygon(p["token"]).is_valid for p in nusc_map.polygon)
    # stop line cues (resolved by the devkit at load time)
    types = sorted(r["stop_line_type"] for r in nusc_map.stop_line)
    assert types == ["PED_CROSSING"] * 3 + ["STOP_SIGN"]
    for r in nusc_map.stop_line:
        assert len(r["cue"]) == (1 if r["stop_line_type"] == "PED_CROSSING" else 0)
    # lane divider shortcuts resolve to nodes
    for r in nusc_map.lane:
        assert len(r["left_lane_divider_segment_nodes"]) >= 2 and len(r["right_lane_divider_segment_nodes"]) >= 2
    # the road-divider side of every lane is typed as such
    assert all(r["left_lane_divider_segments"][0]["segment_type"] == "DOUBLE_SOLID_YELLOW" for r in nusc_map.lane)
    # deterministic tokens
    assert nusc_map.lane[0]["token"] == lane_token(0, seed=7)


def test_same_seed_same_file(tmp_path):
    geom, _ = small_city()
    a = write_map_expansion(tmp_path / "a", "singapore-onenorth", geom, seed=3).read_text()
    b = write_map_expansion(tmp_path / "b", "singapore-onenorth", geom, seed=3).read_text()
    c = write_map_expansion(tmp_path / "c", "singapore-onenorth", geom, seed=4).read_text()
    assert a == b and a != c


def _devkit_fraction(nusc_map, cx, cy, size_m, canvas_px):
    mask = nusc_map.get_map_mask(patch_box=(cx, cy, size_m, size_m), patch_angle=0,
                                 layer_names=["drivable_area"], canvas_size=(canvas_px, canvas_px))
    return mask[0].mean()


def _shapely_fraction(geom, cx, cy, size_m):
    from shapely.ops import unary_union
    patch = box(cx - size_m / 2, cy - size_m / 2, cx + size_m / 2, cy + size_m / 2)
    return unary_union(geom.drivable_area).intersection(patch).area / patch.area


def test_map_mask(small_map):
    _, _, geom, _, nusc_map = small_map
    layers = ["drivable_area", "ped_crossing", "stop_line", "walkway", "lane"]
    mask = nusc_map.get_map_mask(patch_box=(100.0, 100.0, 100, 100), patch_angle=0, layer_names=layers,
                                 canvas_size=(200, 200))
    assert mask.shape == (5, 200, 200)
    assert all(mask[i].any() for i in range(5))
    # the patch is 100 m x 100 m on 200 px (row 0 = min y): the box centre is drivable, a corner is not
    assert mask[0, 100, 100] == 1 and mask[0, 5, 5] == 0
    # The devkit's cv2.fillPoly also fills the boundary pixels (about half a pixel of dilation per edge):
    # on 7 m roads at 0.5 m/px that alone is +7 %, so compare where roads are not the whole story ...
    for cx, cy in ((50.0, 50.0), (60.0, 60.0)):
        expect = _shapely_fraction(geom, cx, cy, 100.0)
        assert abs(_devkit_fraction(nusc_map, cx, cy, 100.0, 200) - expect) / expect < 0.05
    # ... and at the intersection on a 0.1 m canvas.
    expect = _shapely_fraction(geom, 100.0, 100.0, 100.0)
    assert abs(_devkit_fraction(nusc_map, 100.0, 100.0, 100.0, 1000) - expect) / expect < 0.05


def test_layers_on_point_and_records_in_patch(small_map):
    _, _, geom, _, nusc_map = small_map
    cx, cy = geom.ped_crossings[0].centroid.coords[0]
    on = nusc_map.layers_on_point(cx, cy)
    assert on["drivable_area"] != "" and on["ped_crossing"] != ""
    assert on["road_segment"] != ""
    pc = nusc_map.get("ped_crossing", on["ped_crossing"])
    assert pc["road_segment_token"] == on["road_segment"]
    # inside the car park's hole: not drivable
    assert nusc_map.layers_on_point(45.0, 45.0)["drivable_area"] == ""
    assert nusc_map.layers_on_point(20.0, 45.0)["drivable_area"] != ""
    assert nusc_map.layers_on_point(45.0, 20.0)["carpark_area"] != ""
    recs = nusc_map.get_records_in_patch((90.0, 90.0, 110.0, 110.0),
                                         ["lane", "lane_connector", "ped_crossing", "stop_line", "road_segment",
                                          "road_divider"], mode="intersect")
    assert len(recs["lane_connector"]) == 12
    assert len(recs["ped_crossing"]) == 4
    assert len(recs["lane"]) == 8
    assert len(recs["road_segment"]) == 5
    within = nusc_map.get_records_in_patch((0.0, 0.0, 200.0, 200.0), ["walkway"], mode="within")
    assert len(within["walkway"]) == 8


def test_centerlines_follow_arclines(small_map):
    _, _, geom, info, nusc_map = small_map
    toks = [r["token"] for r in nusc_map.lane + nusc_map.lane_connector]
    disc = nusc_map.discretize_lanes(toks, resolution_meters=0.5)
    by_tok = {lane_token(i, seed=7): s for i, s in enumerate(geom.lanes)}
    for tok in toks:
        pts = np.asarray(disc[tok])[:, :2]
        assert _max_dev(pts, by_tok[tok].centerline) < 0.3, tok
    # curved connectors really are arcs
    left = lane_token(info["connectors"][(0, "left")], seed=7)
    paths = nusc_map.get_arcline_path(left)
    assert any(p["shape"] in ("LSL", "RSR") for p in paths)
    assert abs(arcline_path_utils.length_of_lane(paths) - 5.25 * np.pi / 2) < 0.05
    assert arcline_path_utils.get_curvature_at_distance_along_lane(2.0, paths) == pytest.approx(1 / 5.25, rel=0.02)
    # closest lane on the west incoming lane and on a left-turn connector
    i_in = info["incoming"][0]
    assert nusc_map.get_closest_lane(50.0, 98.3, radius=3) == lane_token(i_in, seed=7)
    p_mid = geom.lanes[info["connectors"][(0, "left")]].centerline[8]
    assert nusc_map.get_closest_lane(*p_mid, radius=2) == left
    pts = np.asarray(arcline_path_utils.discretize_lane(nusc_map.arcline_path_3[left], resolution_meters=0.5))
    assert _max_dev(pts[:, :2], geom.lanes[info["connectors"][(0, "left")]].centerline) < 0.3


def test_connectivity(small_map):
    _, _, geom, _, nusc_map = small_map
    for i, spec in enumerate(geom.lanes):
        tok = lane_token(i, seed=7)
        assert nusc_map.get_outgoing_lane_ids(tok) == [lane_token(j, seed=7) for j in spec.outgoing]
        assert nusc_map.get_incoming_lane_ids(tok) == [lane_token(j, seed=7) for j in spec.incoming]
    # every incoming lane has its three manoeuvres
    assert sorted(len(s.outgoing) for s in geom.lanes if not s.is_connector) == [0] * 4 + [3] * 4


def test_get_next_roads_runs(small_map):
    _, _, _, _, nusc_map = small_map
    # needs the lanes' to_edge_line_token lines and the polygons' exterior nodes
    nxt = nusc_map.get_next_roads(50.0, 98.3)
    assert set(nxt) == {"road_segment", "road_block", "lane"}


def test_invalid_map_name(tmp_path):
    geom, _ = small_city()
    with pytest.raises(ValueError, match="boston-seaport"):
        write_map_expansion(tmp_path, "springfield", geom)


def test_outside_canvas_rejected(tmp_path):
    geom, _ = small_city()
    geom.walkways.append(box(190.0, 190.0, 210.0, 195.0))
    with pytest.raises(ValueError, match="outside the canvas"):
        write_map_expansion(tmp_path, "boston-seaport", geom)


def test_bad_lane_reference(tmp_path):
    geom, _ = small_city()
    geom.lanes[0].outgoing.append(999)
    with pytest.raises(ValueError, match="999"):
        write_map_expansion(tmp_path, "boston-seaport", geom)


def test_png_prior(tmp_path):
    geom, _ = small_city()
    path = write_map_mask_png(tmp_path, "53992ee3023e5494b90c316c183be829", geom)
    assert path == tmp_path / "maps" / "53992ee3023e5494b90c316c183be829.png"
    img = np.array(Image.open(path))
    assert img.shape == (2000, 2000) and img.dtype == np.uint8
    assert set(np.unique(img)) <= {0, 255}
    from shapely.ops import unary_union
    expect = unary_union(geom.drivable_area).area / (200.0 * 200.0)
    assert abs((img == 255).mean() - expect) / expect < 0.01
    # orientation: read back through the devkit's MapMask
    mm = MapMask(str(path), resolution=0.1)
    xs = np.array([100.0, 20.0, 45.0, 150.0, 100.0, 5.0])
    ys = np.array([100.0, 45.0, 45.0, 98.0, 160.0, 195.0])
    assert mm.is_on_mask(xs, ys).tolist() == [True, True, False, True, True, False]


def test_rasterize_orientation_is_not_mirrored():
    # an L-shape: only the upper-left quadrant of a 10 m canvas is drivable
    g = Polygon([(0, 5), (5, 5), (5, 10), (0, 10)])
    img = rasterize_polygons([g], (10.0, 10.0), 0.5)
    assert img.shape == (20, 20)
    assert img[:10, :10].all() and not img[10:, :].any() and not img[:, 11:].any()


def test_fit_arcline_handles_kinks_and_curves():
    rng = np.random.default_rng(0)
    th = np.linspace(0, 2 * np.pi, 200)
    for cl in (np.array([[10.0, 10.0], [20.0, 10.0], [20.0, 20.0], [12.0, 25.0]]),
               np.c_[100 + 30 * np.cos(th), 100 + 20 * np.sin(th)],
               np.c_[np.linspace(10, 110, 101), 50 + 0.02 * rng.normal(size=101)]):
        paths = fit_arcline_paths(cl)
        pts = np.asarray(arcline_path_utils.discretize_lane(paths, 0.5))[:, :2]
        assert _max_dev(pts, cl) < 0.3
        assert np.allclose(paths[0]["start_pose"][:2], cl[0]) and np.allclose(paths[-1]["end_pose"][:2], cl[-1])


def test_city_scale_timing(tmp_path):
    acc = _empty_acc()
    spacing = 160.0
    arm = spacing / 2 - HALF
    for ix in range(5):
        for iy in range(5):
            _add_intersection(acc, 80.0 + spacing * ix, 80.0 + spacing * iy, arm, with_extras=True)
    geom = _geometry(acc, (800.0, 800.0))
    n_lanes = len(geom.lanes)
    assert n_lanes >= 300
    t0 = time.perf_counter()
    write_map_expansion(tmp_path, "singapore-queenstown", geom)
    dt_json = time.perf_counter() - t0
    t0 = time.perf_counter()
    write_map_mask_png(tmp_path, "city", geom)
    dt_png = time.perf_counter() - t0
    print(f"\n{n_lanes} lanes: json {dt_json:.2f} s, png {dt_png:.2f} s")
    assert dt_json < 10.0 and dt_png < 10.0
    nusc_map = NuScenesMap(dataroot=str(tmp_path), map_name="singapore-queenstown")
    assert len(nusc_map.lane) + len(nusc_map.lane_connector) == n_lanes
