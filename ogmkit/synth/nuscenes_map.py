"""Write a procedurally generated city as a nuScenes map expansion (JSON v1.3) plus its raster prior.

The output loads unchanged with the official devkit::

    from nuscenes.map_expansion.map_api import NuScenesMap
    nusc_map = NuScenesMap(dataroot=DIR, map_name='boston-seaport')

Geometry comes in as shapely objects (and numpy polylines) in the global map frame, in metres, with
the origin at the lower-left corner of the canvas (x east, y north), the frame of nuScenes' ``ego_pose``.

Layout of the file (what ``NuScenesMap`` reads)
------------------------------------------------
* geometric layers ``node`` (token, x, y), ``line`` (token, node_tokens) and ``polygon`` (token,
  exterior_node_tokens, holes=[{node_tokens}]). Nodes are shared between records whose vertices coincide
  (to 0.1 mm), as in the official maps, which is what ``NuScenesMap.get_next_roads`` relies on.
* ``drivable_area``: one record per input polygon, with a *list* ``polygon_tokens``.
* ``road_segment`` (polygon_token, is_intersection, drivable_area_token), from ``road_segments`` (False)
  and ``intersections`` (True).
* ``road_block``: empty (MapGeometry has no road blocks); ``traffic_light``: empty.
* ``lane`` (polygon_token, lane_type, from/to_edge_line_token, left/right_lane_divider_segments) and
  ``lane_connector`` (polygon_token) from ``lanes`` (``is_connector`` selects the layer).
* ``arcline_path_3``: {lane or connector token: [arcline path dicts]}, fitted to the centre lines;
  ``connectivity``: {token: {'incoming': [...], 'outgoing': [...]}} exactly as given by the LaneSpecs.
* ``ped_crossing`` (road_segment_token), ``walkway``, ``stop_line`` (stop_line_type, ped_crossing_tokens,
  traffic_light_tokens, road_block_token), ``carpark_area`` (orientation, road_block_token),
  ``road_divider`` (line_token, road_segment_token), ``lane_divider`` (line_token, lane_divider_segments),
  ``canvas_edge`` [w, h] and ``version`` "1.3".

Devkit behaviour worth knowing (nuscenes-devkit 1.2.0)
------------------------------------------------------
* ``NuScenesMap`` asserts the map name is one of the four nuScenes locations and compares ``version`` as a
  string (< '1.3' is refused); ``get_map_mask(patch_box=None)`` uses the *real* map's size, not canvas_edge.
* At load it copies ``exterior_node_tokens``/``holes`` of every polygon layer record except drivable_area
  (which needs ``polygon_tokens``), resolves ``line_token`` of every line layer, ``node_token`` of every
  ``left/right_lane_divider_segments`` entry, and the stop-line cue (``ped_crossing_tokens`` for
  PED_CROSSING/TURN_STOP, ``traffic_light_tokens`` for TRAFFIC_LIGHT): all of these must resolve.
* ``lane_connector`` records are only looked up by ``polygon_token`` (patch queries, ``get_closest_lane``).
* Masks skip invalid polygons silently (``polygon.is_valid``), and cv2.fillPoly also fills boundary pixels,
  so ``get_map_mask`` areas are biased up by about half a pixel per edge (7 % on a 7 m road at 0.5 m/px).
* ``discretize`` treats curvature below 1e-6 as straight, so nearly straight arcs are written as straight
  lines here; ``MapMask`` assumes the PNG is at 0.1 m/px.

Tokens are UUID-formatted digests of (seed, layer, running index), so they are stable for a given
geometry and seed; :func:`lane_token` gives the token of ``geom.lanes[i]`` without reading the file.
"""
from __future__ import annotations

import hashlib
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon

__all__ = [
    "NUSCENES_MAP_NAMES",
    "LaneSpec",
    "MapGeometry",
    "fit_arcline_paths",
    "lane_token",
    "rasterize_polygons",
    "write_map_expansion",
    "write_map_mask_png",
]

#: The map names the devkit accepts (``nuscenes.map_expansion.map_api.locations``).
NUSCENES_MAP_NAMES = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
MAP_VERSION = "1.3"

_NODE_KEY_SCALE = 1e4        # nodes whose coordinates agree to 0.1 mm are one node
_COORD_DECIMALS = 4
_STRAIGHT_RADIUS = 999.999   # radius written for straight arcline paths (the official maps use the same)
_FIT_TOL_M = 0.05            # max distance between the fitted arclines and the centre line
_SIMPLIFY_TOL_M = 0.01       # Douglas-Peucker tolerance applied to centre lines before fitting
_DIVIDER_NEAR_M = 0.75       # a lane boundary this close to a divider line takes that divider's type


@dataclass
class LaneSpec:
    centerline: np.ndarray          # (N, 2) float, metres, in driving direction, N >= 2
    polygon: shapely.Polygon        # lane area
    is_connector: bool = False      # True for lanes inside intersections (lane_connector layer)
    incoming: list[int] = field(default_factory=list)   # indices (into the lanes list) of lanes that lead into this one
    outgoing: list[int] = field(default_factory=list)   # indices of lanes this one leads into
    width_m: float = 3.5


@dataclass
class MapGeometry:
    canvas_edge: tuple[float, float]           # (width_m, height_m) of the map
    drivable_area: list[shapely.Polygon]       # may have holes
    road_segments: list[shapely.Polygon]       # road pieces between / at intersections
    intersections: list[shapely.Polygon]       # road_segment records flagged is_intersection=True
    lanes: list[LaneSpec]
    ped_crossings: list[shapely.Polygon]
    walkways: list[shapely.Polygon]
    stop_lines: list[tuple[shapely.Polygon, list[int]]]   # polygon and indices of ped_crossings that it guards (may be empty)
    carpark_areas: list[shapely.Polygon] = field(default_factory=list)
    road_dividers: list[np.ndarray] = field(default_factory=list)   # (N,2) polylines
    lane_dividers: list[np.ndarray] = field(default_factory=list)   # (N,2) polylines


# --------------------------------------------------------------------------------------------------
# tokens
# --------------------------------------------------------------------------------------------------

def _token(seed: int, layer: str, index: int) -> str:
    h = hashlib.md5(f"ogmkit-map|{seed}|{layer}|{index}".encode()).hexdigest()
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:32]}"


def lane_token(index: int, seed: int = 0) -> str:
    """Token of ``geom.lanes[index]`` (in the ``lane`` or ``lane_connector`` layer) written with ``seed``."""
    return _token(seed, "lane", int(index))


def _check_map_name(map_name: str) -> None:
    if map_name not in NUSCENES_MAP_NAMES:
        raise ValueError(f"map_name must be one of {', '.join(repr(n) for n in NUSCENES_MAP_NAMES)}; "
                         f"got {map_name!r}")


# --------------------------------------------------------------------------------------------------
# small geometry helpers
# --------------------------------------------------------------------------------------------------

def _wrap(a):
    """Angle(s) to [-pi, pi) (the devkit's ``principal_value``)."""
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


def _clean_polyline(pts) -> np.ndarray:
    pts = np.asarray(pts, dtype=float)
    if pts.ndim != 2 or pts.shape[1] < 2 or len(pts) < 2:
        raise ValueError(f"a polyline must be an (N, 2) array with N >= 2, got shape {pts.shape}")
    pts = pts[:, :2]
    if not np.all(np.isfinite(pts)):
        raise ValueError("polyline has non-finite coordinates")
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6
    pts = pts[keep]
    if len(pts) < 2:
        raise ValueError("polyline has fewer than two distinct points")
    return pts


def _rdp_indices(pts: np.ndarray, tol: float) -> np.ndarray:
    """Indices of the vertices Douglas-Peucker keeps (always the first and the last).

    Runs GEOS' simplifier (which keeps a subset of the input vertices) and maps its vertices back to
    input indices by a monotone scan."""
    if len(pts) <= 2:
        return np.arange(len(pts))
    simple = shapely.get_coordinates(shapely.simplify(LineString(pts), tol, preserve_topology=False))
    out = [0]
    k = 1
    n = len(pts)
    pl = pts.tolist()
    for x, y in simple[1:-1].tolist():
        while k < n - 1 and (pl[k][0] != x or pl[k][1] != y):
            k += 1
        if k >= n - 1:
            break
        out.append(k)
        k += 1
    out.append(n - 1)
    return np.asarray(out, dtype=np.int64)


def _circle_tangent(p0, p1, p2) -> float | None:
    """Heading at p0 of the circle through p0, p1, p2 travelled p0 -> p1 -> p2 (None if collinear)."""
    v1, v2 = p1 - p0, p2 - p0
    cross = v1[0] * v2[1] - v1[1] * v2[0]
    if abs(cross) < 1e-9 * (float(v1 @ v1) + float(v2 @ v2)):
        return None
    # circumcentre relative to p0
    d = 2.0 * cross
    s1, s2 = float(v1 @ v1), float(v2 @ v2)
    c = np.array([(v2[1] * s1 - v1[1] * s2) / d, (v1[0] * s2 - v2[0] * s1) / d])
    t = np.array([c[1], -c[0]])          # perpendicular to the radius p0 - centre = -c
    if t @ v1 < 0:
        t = -t
    return math.atan2(t[1], t[0])


# --------------------------------------------------------------------------------------------------
# arcline path fitting
# --------------------------------------------------------------------------------------------------

def _arc_primitive(p: np.ndarray, h: float, q: np.ndarray):
    """Circular arc (or straight) from point p with heading h through q.

    Returns (kappa, length, end_heading, heading_used); straight pieces use the chord heading."""
    c = q - p
    d = float(math.hypot(c[0], c[1]))
    chord_h = math.atan2(c[1], c[0])
    alpha = float(_wrap(chord_h - h))
    kappa = 2.0 * math.sin(alpha) / d
    if abs(kappa) < 1e-5 or abs(alpha) < 1e-9:
        return 0.0, d, chord_h, chord_h
    length = abs(2.0 * alpha / kappa)
    return kappa, length, float(_wrap(h + 2.0 * alpha)), h


def _primitive_fits(p, h, q, orig_segment: np.ndarray, tol: float):
    """The primitive from (p, h) through q if it stays within ``tol`` of ``orig_segment`` (else None).

    O(K) test: every vertex is projected onto the arc (clamped to its ends); the projections must advance
    along the arc, and between two consecutive vertices the distance between arc and polyline is bounded
    by the larger of their two distances plus the sagitta of the arc piece between their projections.
    The bound holds both ways (arc to polyline and polyline to arc)."""
    kappa, length, h_end, h_used = _arc_primitive(p, h, q)
    if kappa != 0.0 and abs(kappa * length) > math.pi * (1.0 - 1e-6):   # at most a half turn per arc
        return None
    v = orig_segment
    if len(v) <= 2 and kappa == 0.0:
        return kappa, length, h_end, h_used
    if kappa == 0.0:
        u = np.array([math.cos(h_used), math.sin(h_used)])
        rel = v - p
        sv = rel @ u
        perp = np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])
        sc = np.clip(sv, 0.0, length)
        d = np.where(sv == sc, perp, np.hypot(sv - sc, perp))
        sag = 0.0
    else:
        R = 1.0 / abs(kappa)
        sgn = 1.0 if kappa > 0 else -1.0
        c = p + np.array([-math.sin(h_used), math.cos(h_used)]) / kappa     # centre of the circle
        a0 = math.atan2(p[1] - c[1], p[0] - c[0])
        rel = v - c
        phi = sgn * _wrap(np.arctan2(rel[:, 1], rel[:, 0]) - a0)
        sv = R * phi
        sc = np.clip(sv, 0.0, length)
        inside = sv == sc
        ang = a0 + sgn * sc / R
        qx, qy = c[0] + R * np.cos(ang), c[1] + R * np.sin(ang)
        d = np.where(inside, np.abs(np.hypot(rel[:, 0], rel[:, 1]) - R), np.hypot(v[:, 0] - qx, v[:, 1] - qy))
        sag = abs(kappa) * np.diff(sc) ** 2 / 8.0
    ds = np.diff(sc)
    if ds.min() < -tol:
        return None
    if (np.maximum(d[:-1], d[1:]) + sag).max() > tol:
        return None
    return kappa, length, h_end, h_used


def _path_dict(p, h, q, h_end, kappa, length) -> dict:
    start = [float(p[0]), float(p[1]), float(_wrap(h))]
    end = [float(q[0]), float(q[1]), float(_wrap(h_end))]
    if kappa == 0.0:
        return {"start_pose": start, "end_pose": end, "shape": "LSR", "radius": _STRAIGHT_RADIUS,
                "segment_length": [0.0, float(length), 0.0]}
    return {"start_pose": start, "end_pose": end, "shape": "LSL" if kappa > 0 else "RSR",
            "radius": float(1.0 / abs(kappa)), "segment_length": [float(length), 0.0, 0.0]}


def fit_arcline_paths(centerline, tol: float = _FIT_TOL_M) -> list[dict]:
    """Fit a centre line with a list of arcline path dicts (``nuscenes.map_expansion.arcline_path_utils``).

    Each dict is one primitive: a straight line (shape 'LSR', segment_length [0, L, 0], radius 999.999)
    or one circular arc of less than a half turn (shape 'LSL' for left / 'RSR' for right turns,
    segment_length [L, 0, 0]). Arcs are grown greedily (galloping search over the Douglas-Peucker vertices
    of the line) with tangent continuity where the line is smooth; at kinks a new primitive starts with
    the local circle tangent or the direction of the next segment, whichever reaches further. Every primitive starts and ends on a vertex
    of the centre line and stays within ``tol`` metres of it (both ways), so
    ``discretize_lane(paths, r)`` reproduces the line to ``tol``.
    """
    orig = _clean_polyline(centerline)
    idx = _rdp_indices(orig, _SIMPLIFY_TOL_M)
    pts = orig[idx]
    n = len(pts)

    def fits(i, h, j):
        return _primitive_fits(pts[i], h, pts[j], orig[idx[i]:idx[j] + 1], tol)

    def reach(i, h):
        """Furthest j (with its fit) such that the primitive from (pts[i], h) to pts[j] fits: galloping
        then bisection (the predicate is close to monotone in j)."""
        fit = fits(i, h, i + 1)
        if fit is None:
            return None
        good, good_fit, step = i + 1, fit, 1
        bad = None
        while good < n - 1:
            j = min(n - 1, i + 2 * step)
            f = fits(i, h, j)
            if f is None:
                bad = j
                break
            good, good_fit, step = j, f, 2 * step
        while bad is not None and bad - good > 1:
            j = (good + bad) // 2
            f = fits(i, h, j)
            if f is None:
                bad = j
            else:
                good, good_fit = j, f
        return good, good_fit

    paths: list[dict] = []
    i = 0
    h_cont: float | None = None
    while i < n - 1:
        seg = pts[i + 1] - pts[i]
        h_chord = math.atan2(seg[1], seg[0])
        h_tan = _circle_tangent(pts[i], pts[i + 1], pts[i + 2]) if i + 2 < n else None
        if h_tan is None:
            h_tan = h_chord
        # Smooth continuation: keep the incoming heading alone; otherwise (start, kink) try the local
        # circle tangent and the chord direction and keep whichever reaches further.
        if h_cont is not None and abs(float(_wrap(h_cont - h_tan))) < math.radians(3.0):
            cands = [h_cont, h_chord]
        else:
            cands = [h_tan, h_chord] if h_cont is None else [h_cont, h_tan, h_chord]
        best = None
        for h in cands:
            r = reach(i, h)
            if r is not None and (best is None or r[0] > best[0]):
                best = r
            if best is not None and best[0] > i + 1:
                break      # a later candidate is only a fallback for when nothing gets past one vertex
        if best is None:   # cannot happen (the chord heading always fits one segment); keep it safe
            best = (i + 1, _arc_primitive(pts[i], h_chord, pts[i + 1]))
        j, (kappa, length, h_end, h_used) = best
        paths.append(_path_dict(pts[i], h_used, pts[j], h_end, kappa, length))
        h_cont = h_end
        i = j
    return paths


# --------------------------------------------------------------------------------------------------
# offsets for lane boundaries
# --------------------------------------------------------------------------------------------------

def _offset_polyline(pts: np.ndarray, dist: float) -> np.ndarray:
    """Mitred offset of a polyline, ``dist`` > 0 to the left of the direction of travel."""
    d = np.diff(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    nrm = np.stack([-d[:, 1], d[:, 0]], axis=1)
    vn = np.empty_like(pts)
    vn[0], vn[-1] = nrm[0], nrm[-1]
    if len(pts) > 2:
        m = nrm[:-1] + nrm[1:]
        ml = np.linalg.norm(m, axis=1, keepdims=True)
        m = np.where(ml > 1e-9, m / np.maximum(ml, 1e-12), nrm[1:])
        cos_half = np.einsum("ij,ij->i", m, nrm[1:])
        vn[1:-1] = m / np.clip(cos_half, 0.35, None)[:, None]   # limit the mitre at sharp corners
    return pts + dist * vn


# --------------------------------------------------------------------------------------------------
# the writer
# --------------------------------------------------------------------------------------------------

class _Builder:
    def __init__(self, seed: int, canvas_edge):
        self.seed = seed
        self.w, self.h = float(canvas_edge[0]), float(canvas_edge[1])
        self.node_index: dict[tuple[int, int], str] = {}
        self.nodes: list[dict] = []
        self.lines: list[dict] = []
        self.polygons: list[dict] = []
        self.counters: dict[str, int] = {}

    def token(self, layer: str) -> str:
        k = self.counters.get(layer, 0)
        self.counters[layer] = k + 1
        return _token(self.seed, layer, k)

    def _check_bounds(self, xy: np.ndarray, what: str) -> None:
        eps = 1e-6
        if (xy[:, 0].min() < -eps or xy[:, 1].min() < -eps or xy[:, 0].max() > self.w + eps
                or xy[:, 1].max() > self.h + eps):
            raise ValueError(f"{what} lies (partly) outside the canvas [0, {self.w}] x [0, {self.h}]: bounds "
                             f"{xy.min(axis=0).tolist()} - {xy.max(axis=0).tolist()}")

    def node_tokens(self, xy: np.ndarray, what: str) -> list[str]:
        """Node tokens for a sequence of points (shared when coordinates coincide); drops repeats."""
        xy = np.asarray(xy, dtype=float)[:, :2]
        self._check_bounds(xy, what)
        keys = np.round(xy * _NODE_KEY_SCALE).astype(np.int64)
        out: list[str] = []
        index = self.node_index
        for (kx, ky), (x, y) in zip(keys.tolist(), xy.tolist()):
            tok = index.get((kx, ky))
            if tok is None:
                tok = self.token("node")
                index[(kx, ky)] = tok
                self.nodes.append({"token": tok, "x": round(x, _COORD_DECIMALS), "y": round(y, _COORD_DECIMALS)})
            if not out or out[-1] != tok:
                out.append(tok)
        return out

    def add_polygon(self, poly: Polygon, what: str) -> str:
        ext = self.node_tokens(np.asarray(poly.exterior.coords)[:-1], what)
        if len(ext) > 1 and ext[0] == ext[-1]:
            ext.pop()
        holes = []
        for ring in poly.interiors:
            hn = self.node_tokens(np.asarray(ring.coords)[:-1], what)
            if len(hn) > 1 and hn[0] == hn[-1]:
                hn.pop()
            if len(hn) >= 3:
                holes.append({"node_tokens": hn})
        if len(ext) < 3:
            raise ValueError(f"{what}: polygon has fewer than 3 distinct vertices")
        tok = self.token("polygon")
        self.polygons.append({"token": tok, "exterior_node_tokens": ext, "holes": holes})
        return tok

    def add_line(self, xy: np.ndarray, what: str) -> tuple[str, list[str]]:
        nodes = self.node_tokens(xy, what)
        tok = self.token("line")
        self.lines.append({"token": tok, "node_tokens": nodes})
        return tok, nodes


def _polygon_parts(geom, what: str) -> list[Polygon]:
    """The polygonal parts of a (Multi)Polygon, repaired with make_valid when invalid."""
    if geom is None or geom.is_empty:
        raise ValueError(f"{what} is empty")
    if not geom.is_valid:
        geom = shapely.make_valid(geom)
    out, todo = [], [geom]
    while todo:
        g = todo.pop()
        if isinstance(g, Polygon):
            if not g.is_empty:
                out.append(g)
        elif hasattr(g, "geoms"):
            todo.extend(reversed(list(g.geoms)))
    if not out:
        raise ValueError(f"{what} has no polygonal area ({geom.geom_type})")
    return out


def _best_match(tree: shapely.STRtree | None, geoms: list, geom, tokens: list[str]) -> str:
    """Token of the tree geometry that overlaps ``geom`` most ('' when none)."""
    if tree is None:
        return ""
    cand = tree.query(geom, predicate="intersects")
    if len(cand) == 0:
        return ""
    if len(cand) == 1:
        return tokens[int(cand[0])]
    if geom.geom_type in ("LineString", "MultiLineString"):
        score = [geoms[int(c)].intersection(geom).length for c in cand]
    else:
        score = [geoms[int(c)].intersection(geom).area for c in cand]
    return tokens[int(cand[int(np.argmax(score))])]


def _orientation(poly: Polygon) -> float:
    """Yaw (rad, [-pi, pi)) of the long side of the minimum rotated rectangle."""
    rect = np.asarray(shapely.minimum_rotated_rectangle(poly).exterior.coords)
    if len(rect) < 4:
        return 0.0
    e1, e2 = rect[1] - rect[0], rect[2] - rect[1]
    e = e1 if np.hypot(*e1) >= np.hypot(*e2) else e2
    return float(_wrap(math.atan2(e[1], e[0])))


def _boundary_type(line: LineString, road_tree, lane_tree) -> str:
    if road_tree is not None and len(road_tree.query(line.interpolate(0.5, normalized=True),
                                                     predicate="dwithin", distance=_DIVIDER_NEAR_M)):
        return "DOUBLE_SOLID_YELLOW"
    if lane_tree is not None and len(lane_tree.query(line.interpolate(0.5, normalized=True),
                                                     predicate="dwithin", distance=_DIVIDER_NEAR_M)):
        return "DOUBLE_DASHED_WHITE"
    return "NIL"


def _build_json(geom: MapGeometry, seed: int) -> dict:
    w, h = geom.canvas_edge
    if not (w > 0 and h > 0):
        raise ValueError(f"canvas_edge must be positive, got {geom.canvas_edge}")
    b = _Builder(seed, geom.canvas_edge)
    n_lanes = len(geom.lanes)

    # drivable area: one record per input polygon (a MultiPolygon gives one record with several polygons)
    drivable, da_geoms, da_tokens = [], [], []
    for k, g in enumerate(geom.drivable_area):
        parts = _polygon_parts(g, f"drivable_area[{k}]")
        tok = b.token("drivable_area")
        drivable.append({"token": tok, "polygon_tokens": [b.add_polygon(p, f"drivable_area[{k}]") for p in parts]})
        da_geoms.append(MultiPolygon(parts) if len(parts) > 1 else parts[0])
        da_tokens.append(tok)
    da_tree = shapely.STRtree(da_geoms) if da_geoms else None

    # road segments
    road_segment, rs_geoms, rs_tokens = [], [], []
    for is_inter, src, name in ((False, geom.road_segments, "road_segments"),
                                (True, geom.intersections, "intersections")):
        for k, g in enumerate(src):
            for p in _polygon_parts(g, f"{name}[{k}]"):
                tok = b.token("road_segment")
                road_segment.append({"token": tok, "polygon_token": b.add_polygon(p, f"{name}[{k}]"),
                                     "is_intersection": is_inter,
                                     "drivable_area_token": _best_match(da_tree, da_geoms, p, da_tokens)})
                rs_geoms.append(p)
                rs_tokens.append(tok)
    rs_tree = shapely.STRtree(rs_geoms) if rs_geoms else None

    # dividers (lines)
    road_divider, lane_divider = [], []
    road_lines = [LineString(_clean_polyline(pl)) for pl in geom.road_dividers]
    lane_lines = [LineString(_clean_polyline(pl)) for pl in geom.lane_dividers]
    for k, ln in enumerate(road_lines):
        ltok, _ = b.add_line(np.asarray(ln.coords), f"road_dividers[{k}]")
        road_divider.append({"token": b.token("road_divider"), "line_token": ltok,
                             "road_segment_token": _best_match(rs_tree, rs_geoms, ln, rs_tokens)})
    for k, ln in enumerate(lane_lines):
        ltok, nodes = b.add_line(np.asarray(ln.coords), f"lane_dividers[{k}]")
        lane_divider.append({"token": b.token("lane_divider"), "line_token": ltok,
                             "lane_divider_segments": [{"node_token": t, "segment_type": "DOUBLE_DASHED_WHITE"}
                                                       for t in nodes]})
    road_tree = shapely.STRtree(road_lines) if road_lines else None
    lane_tree = shapely.STRtree(lane_lines) if lane_lines else None

    # lanes and lane connectors
    lane, lane_connector, arcline, connectivity = [], [], {}, {}
    for k, spec in enumerate(geom.lanes):
        what = f"lanes[{k}]"
        tok = lane_token(k, seed)
        cl = _clean_polyline(spec.centerline)
        b._check_bounds(cl, f"{what}.centerline")
        for rel, ids in (("incoming", spec.incoming), ("outgoing", spec.outgoing)):
            for j in ids:
                if not (0 <= int(j) < n_lanes):
                    raise ValueError(f"{what}.{rel} refers to lane {j}, but there are {n_lanes} lanes")
        parts = _polygon_parts(spec.polygon, f"{what}.polygon")
        poly = max(parts, key=lambda p: p.area)
        if len(parts) > 1:
            warnings.warn(f"{what}.polygon has {len(parts)} parts; only the largest is written", stacklevel=3)
        ptok = b.add_polygon(poly, f"{what}.polygon")
        arcline[tok] = fit_arcline_paths(cl)
        connectivity[tok] = {"incoming": [lane_token(j, seed) for j in spec.incoming],
                             "outgoing": [lane_token(j, seed) for j in spec.outgoing]}
        if spec.is_connector:
            lane_connector.append({"token": tok, "polygon_token": ptok})
            continue
        # Boundaries: the centre line offset by half the width, vertices snapped to the lane polygon's
        # vertices when they are within 5 cm (so edge lines and dividers share the polygon's nodes).
        simple = cl[_rdp_indices(cl, _SIMPLIFY_TOL_M)]
        ext = np.asarray(poly.exterior.coords)[:-1]
        sides = {}
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            bd = _offset_polyline(simple, sgn * 0.5 * float(spec.width_m))
            dd = np.linalg.norm(bd[:, None, :] - ext[None, :, :], axis=2)
            jn = dd.argmin(axis=1)
            close = dd[np.arange(len(bd)), jn] < 0.05
            bd[close] = ext[jn[close]]
            bd[:, 0] = np.clip(bd[:, 0], 0.0, w)
            bd[:, 1] = np.clip(bd[:, 1], 0.0, h)
            sides[side] = bd
        seg_fields = {}
        for side, bd in sides.items():
            nodes = b.node_tokens(bd, f"{what} {side} boundary")
            stype = _boundary_type(LineString(bd), road_tree, lane_tree) if len(bd) >= 2 else "NIL"
            seg_fields[f"{side}_lane_divider_segments"] = [{"node_token": t, "segment_type": stype} for t in nodes]
        from_line, _ = b.add_line(np.stack([sides["left"][0], sides["right"][0]]), f"{what} from edge")
        to_line, _ = b.add_line(np.stack([sides["left"][-1], sides["right"][-1]]), f"{what} to edge")
        lane.append({"token": tok, "polygon_token": ptok, "lane_type": "CAR",
                     "from_edge_line_token": from_line, "to_edge_line_token": to_line, **seg_fields})

    # pedestrian crossings, walkways, stop lines, car parks
    ped_crossing, pc_tokens_of = [], []
    for k, g in enumerate(geom.ped_crossings):
        toks = []
        for p in _polygon_parts(g, f"ped_crossings[{k}]"):
            tok = b.token("ped_crossing")
            ped_crossing.append({"token": tok, "polygon_token": b.add_polygon(p, f"ped_crossings[{k}]"),
                                 "road_segment_token": _best_match(rs_tree, rs_geoms, p, rs_tokens)})
            toks.append(tok)
        pc_tokens_of.append(toks)

    walkway = []
    for k, g in enumerate(geom.walkways):
        for p in _polygon_parts(g, f"walkways[{k}]"):
            walkway.append({"token": b.token("walkway"), "polygon_token": b.add_polygon(p, f"walkways[{k}]")})

    stop_line = []
    for k, item in enumerate(geom.stop_lines):
        g, guards = item
        pcs = []
        for j in guards:
            if not (0 <= int(j) < len(pc_tokens_of)):
                raise ValueError(f"stop_lines[{k}] guards ped crossing {j}, but there are {len(pc_tokens_of)}")
            pcs.extend(pc_tokens_of[int(j)])
        for p in _polygon_parts(g, f"stop_lines[{k}]"):
            stop_line.append({"token": b.token("stop_line"), "polygon_token": b.add_polygon(p, f"stop_lines[{k}]"),
                              "stop_line_type": "PED_CROSSING" if pcs else "STOP_SIGN",
                              "ped_crossing_tokens": list(pcs), "traffic_light_tokens": [],
                              "road_block_token": ""})

    carpark_area = []
    for k, g in enumerate(geom.carpark_areas):
        for p in _polygon_parts(g, f"carpark_areas[{k}]"):
            carpark_area.append({"token": b.token("carpark_area"),
                                 "polygon_token": b.add_polygon(p, f"carpark_areas[{k}]"),
                                 "orientation": _orientation(p), "road_block_token": ""})

    return {
        "version": MAP_VERSION,
        "canvas_edge": [float(w), float(h)],
        "polygon": b.polygons,
        "line": b.lines,
        "node": b.nodes,
        "drivable_area": drivable,
        "road_segment": road_segment,
        "road_block": [],
        "lane": lane,
        "ped_crossing": ped_crossing,
        "walkway": walkway,
        "stop_line": stop_line,
        "carpark_area": carpark_area,
        "road_divider": road_divider,
        "lane_divider": lane_divider,
        "traffic_light": [],
        "arcline_path_3": arcline,
        "connectivity": connectivity,
        "lane_connector": lane_connector,
    }


def write_map_expansion(dataroot: str | Path, map_name: str, geom: MapGeometry, seed: int = 0) -> Path:
    """Write <dataroot>/maps/expansion/<map_name>.json; return the path. map_name must be one of the four
    nuScenes map names ('singapore-onenorth', 'singapore-hollandvillage', 'singapore-queenstown',
    'boston-seaport'), else ValueError naming the allowed values. Tokens deterministic from seed."""
    _check_map_name(map_name)
    obj = _build_json(geom, int(seed))
    out = Path(dataroot) / "maps" / "expansion" / f"{map_name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "w") as fh:
        json.dump(obj, fh, separators=(",", ":"))
    tmp.replace(out)
    return out


# --------------------------------------------------------------------------------------------------
# raster prior (the map table's PNG)
# --------------------------------------------------------------------------------------------------

def rasterize_polygons(polygons, canvas_edge, resolution_m: float = 0.1) -> np.ndarray:
    """Binary uint8 raster (255 inside the union of ``polygons``) in nuScenes' MapMask convention.

    The image is ``round(h / res)`` rows by ``round(w / res)`` columns; pixel (row r, column c) holds the
    point x = c * res, y = (rows - r) * res, the inverse of ``MapMask.to_pixel_coords`` (which rounds
    x / res and rows - y / res). Holes are honoured (even-odd scanline fill of the union's rings).
    """
    res = float(resolution_m)
    if res <= 0:
        raise ValueError("resolution_m must be positive")
    W = int(round(canvas_edge[0] / res))
    H = int(round(canvas_edge[1] / res))
    img = np.zeros((H, W), dtype=np.uint8)
    polys = [p for g in polygons for p in _polygon_parts(g, "drivable_area")]
    if not polys or W == 0 or H == 0:
        return img
    union = shapely.union_all(polys)
    rings = shapely.get_rings(shapely.get_parts(union))
    a_list, b_list = [], []
    for ring in rings:
        c = shapely.get_coordinates(ring)
        if len(c) < 3:
            continue
        a_list.append(c[:-1])
        b_list.append(c[1:])
    if not a_list:
        return img
    a = np.concatenate(a_list)
    bb = np.concatenate(b_list)
    u0, v0 = a[:, 0] / res, H - a[:, 1] / res        # column / row coordinates of the edge ends
    u1, v1 = bb[:, 0] / res, H - bb[:, 1] / res
    vmin, vmax = np.minimum(v0, v1), np.maximum(v0, v1)
    r0 = np.clip(np.ceil(vmin), 0, H).astype(np.int64)    # rows r with vmin <= r < vmax (half-open)
    r1 = np.clip(np.ceil(vmax), 0, H).astype(np.int64)
    cnt = np.maximum(r1 - r0, 0)
    keep = cnt > 0
    u0, v0, u1, v1, r0, cnt = u0[keep], v0[keep], u1[keep], v1[keep], r0[keep], cnt[keep]
    total = int(cnt.sum())
    if total == 0:
        return img
    e = np.repeat(np.arange(len(cnt)), cnt)
    start = np.repeat(np.cumsum(cnt) - cnt, cnt)
    rows = r0[e] + (np.arange(total) - start)
    ucross = u0[e] + (rows - v0[e]) * (u1[e] - u0[e]) / (v1[e] - v0[e])
    order = np.lexsort((ucross, rows))
    rows, ucross = rows[order], ucross[order]
    if len(rows) % 2:   # cannot happen for closed rings; be defensive
        raise RuntimeError("odd number of scanline crossings")
    rl, ul, ur = rows[0::2], ucross[0::2], ucross[1::2]
    c0 = np.clip(np.ceil(ul), 0, W).astype(np.int64)      # columns c with ul <= c < ur
    c1 = np.clip(np.ceil(ur), 0, W).astype(np.int64)
    ok = c1 > c0
    rl, c0, c1 = rl[ok], c0[ok], c1[ok]
    diff = np.zeros((H, W + 1), dtype=np.int8)
    np.add.at(diff, (rl, c0), 1)
    np.add.at(diff, (rl, c1), -1)
    np.cumsum(diff, axis=1, dtype=np.int8, out=diff)
    img[diff[:, :W] > 0] = 255
    return img


def write_map_mask_png(dataroot, filename: str, geom: MapGeometry, resolution_m: float = 0.1) -> Path:
    """The nuScenes 'semantic_prior' map image (maps/<filename>.png) for the map table: a binary
    drivable-area raster (255 drivable, 0 elsewhere) at `resolution_m`, image row 0 = maximum y
    (the devkit's MapMask convention), written with Pillow.

    ``filename`` may be given with or without the 'maps/' prefix and '.png' suffix. Note that the devkit's
    ``MapMask`` assumes the PNG is at 0.1 m per pixel (its native resolution) whatever it is asked for.
    """
    from PIL import Image

    name = str(filename)
    if name.startswith("maps/"):
        name = name[len("maps/"):]
    if name.endswith(".png"):
        name = name[:-4]
    if not name or "/" in name or "\\" in name:
        raise ValueError(f"bad map image name {filename!r}")
    img = rasterize_polygons(geom.drivable_area, geom.canvas_edge, resolution_m)
    out = Path(dataroot) / "maps" / f"{name}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(out, format="PNG", compress_level=1)
    return out
