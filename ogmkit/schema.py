"""The store schema, defined once: arrays, dimensions, dtypes, units, and its validation.

A store is a Zarr (v3) group::

    /                       attrs: schema_version, grid, created_by, source_kind
    /scenes/<scene name>/   attrs: location, source, n_frames, rate_hz, modalities, build_config,
                                   notes, complete
        ogm                 (time, y, x)                uint8   occupancy probability (CF scale 1/254)
        ego_pose            (time, row, col)            float64 world_from_ego, 4 x 4
        timestamp           (time,)                     int64   microseconds
        token               (time,)                     str     source sample_data token / frame id
        is_keyframe         (time,)                     bool
        map                 (time, layer, y, x)         uint8   0/1: drivable_area, stop_line, ped_crossing
        camera              (camera_time, view, rgb, cam_y, cam_x)  uint8  images at the cameras' own rate
        camera_timestamp    (camera_time, view)         int64   microseconds
        camera_index        (time, view)                int32   nearest camera_time of each frame
        camera_intrinsic    (view, row3, col3)          float32 pixels, for the stored 224 x 224 images
        camera_extrinsic    (view, row, col)            float64 ego_from_camera (x right, y down, z forward)

The ``view`` axis follows the scene attribute ``camera_channels`` (nuScenes: CAM_FRONT, CAM_FRONT_LEFT,
CAM_FRONT_RIGHT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT).

Every array is written whole (every chunk, Zstandard with content checksums) and its metadata lists
its chunk files with their sizes and CRC-32 (attribute ``ogmkit_chunks``; :mod:`ogmkit.integrity`),
so that readers can tell a complete scene from a damaged one without reading the data.

Dimension names are stored as Zarr v3 ``dimension_names``, so ``xarray.open_zarr(store,
group="scenes/<name>")`` opens every scene and decodes ``ogm`` to probabilities with its CF
``scale_factor``. Cameras are stored at their own rate with an index (``camera_index``), not copied
per OGM frame: at nuScenes' 12 Hz against 20 Hz LiDAR that saves 40 % of the dominant bytes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: 2: every chunk written, Zstandard content checksums, a per-scene chunk manifest (:mod:`ogmkit.integrity`);
#: 3: camera images may be stored as image files (:mod:`ogmkit.image_codec`), which older ogmkit cannot decode
SCHEMA_VERSION = 3
READABLE_SCHEMA_VERSIONS = (2, 3)   #: a version-2 store is a version-3 store whose cameras are raw pixels
#: how the build stores camera images by default (``BuildConfig.camera_codec``; docs/store.md, "Camera images")
CAMERA_CODECS = ("zstd", "png", "jpeg", "webp", "avif")   #: zstd: raw pixels (lossless), png lossless, the rest lossy
DEFAULT_CAMERA_CODEC = "jpeg"
DEFAULT_CAMERA_QUALITY = 90

OGM_SCALE = 1.0 / 254.0        #: stored uint8 q decodes to p = q / 254 (127 -> 0.5 exactly)
MAP_LAYERS = ("drivable_area", "stop_line", "ped_crossing")
CAMERA_SIZE = 224
FRAMES_PER_CHUNK = 32          #: time chunk: up to 33 contiguous frames touch at most 2 chunks (a 5 + 15 window at stride 2 at most 3)


@dataclass(frozen=True)
class ArraySpec:
    name: str
    dims: tuple
    dtype: str
    units: str
    description: str
    modality: str = "ogm"      #: arrays of a modality exist iff the scene's modalities say so


ARRAYS = {
    a.name: a for a in [
        ArraySpec("ogm", ("time", "y", "x"), "uint8", "1", "occupancy probability, 0.5 = unknown"),
        ArraySpec("ego_pose", ("time", "row", "col"), "float64", "m", "world_from_ego 4 x 4"),
        ArraySpec("timestamp", ("time",), "int64", "microseconds", "frame timestamp"),
        ArraySpec("token", ("time",), "str", "", "source frame token"),
        ArraySpec("is_keyframe", ("time",), "bool", "", "frame is a dataset keyframe"),
        ArraySpec("map", ("time", "layer", "y", "x"), "uint8", "1", "map layers: " + ", ".join(MAP_LAYERS), "map"),
        ArraySpec("camera", ("camera_time", "view", "rgb", "cam_y", "cam_x"), "uint8", "1",
                  "camera images, resized to 224 x 224", "camera"),
        ArraySpec("camera_timestamp", ("camera_time", "view"), "int64", "microseconds", "image timestamps",
                  "camera"),
        ArraySpec("camera_index", ("time", "view"), "int32", "", "camera_time nearest each frame", "camera"),
        ArraySpec("camera_intrinsic", ("view", "row3", "col3"), "float32", "pixels",
                  "intrinsics for the stored image size", "camera"),
        ArraySpec("camera_extrinsic", ("view", "row", "col"), "float64", "m",
                  "ego_from_camera 4 x 4 (x right, y down, z forward)", "camera"),
    ]
}


class SchemaError(ValueError):
    """A store does not follow the schema; the message names the scene, the array and the fault."""


def encode_ogm(p: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.asarray(p, np.float64) * 254.0), 0, 254).astype(np.uint8)


def decode_ogm(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, np.float32) * np.float32(OGM_SCALE)


def array_attrs(spec: ArraySpec) -> dict:
    attrs = dict(units=spec.units, long_name=spec.description)
    if spec.name == "ogm":
        attrs.update(scale_factor=OGM_SCALE, add_offset=0.0, valid_min=0, valid_max=254)
    return attrs


REQUIRED_SCENE_ATTRS = ("location", "source", "n_frames", "rate_hz", "modalities", "build_config", "complete")


def _dtype_ok(data_type, spec: ArraySpec) -> bool:
    name = data_type.get("name") if isinstance(data_type, dict) else data_type
    if spec.dtype == "str":
        return isinstance(name, str) and name.lower() in ("string", "str", "vlen-utf8", "variable_length_utf8")
    try:
        return np.dtype(name) == np.dtype(spec.dtype)
    except TypeError:
        return False


def scene_metadata_faults(name: str, attrs: dict, arrays: dict, grid_shape: tuple) -> list[str]:
    """Faults of one scene found from its metadata alone (cheap: run on every open).

    ``attrs``: the scene group's attributes; ``arrays``: per array name, its Zarr v3 metadata
    (``shape``, ``data_type``, ``dimension_names``, ``chunk_grid``). Checks the required attributes,
    the arrays the modalities promise (and no others), dimensions, dtypes, the grid's cells, and that
    every time axis has ``n_frames`` frames.
    """
    faults = [f"scene {name}: attribute {k!r} missing" for k in REQUIRED_SCENE_ATTRS if k not in attrs]
    if attrs.get("complete") is not True:
        faults.append(f"scene {name}: not marked complete")
    modalities = attrs.get("modalities") if isinstance(attrs.get("modalities"), dict) else {}
    n = attrs.get("n_frames")
    if n is not None and (not isinstance(n, int) or isinstance(n, bool) or n < 0):
        faults.append(f"scene {name}: attribute n_frames is {n!r}, not a frame count")
        n = None
    H, W = grid_shape
    for spec in ARRAYS.values():
        expected = spec.modality == "ogm" or bool(modalities.get(spec.modality, False))
        meta = arrays.get(spec.name)
        if not expected:
            if meta is not None:
                faults.append(f"scene {name}: array {spec.name!r} present but modality {spec.modality!r} is absent")
            continue
        if meta is None:
            faults.append(f"scene {name}: array {spec.name!r} missing")
            continue
        shape = tuple(meta.get("shape") or ())
        dims = tuple(meta.get("dimension_names") or ())
        if dims != spec.dims or len(shape) != len(spec.dims):
            faults.append(f"scene {name}: array {spec.name!r} has dimensions {dims} and shape {shape}, expected "
                          f"{spec.dims}")
            continue
        if not _dtype_ok(meta.get("data_type"), spec):
            faults.append(f"scene {name}: array {spec.name!r} has dtype {meta.get('data_type')}, expected {spec.dtype}")
        if "time" in spec.dims and n is not None and shape[spec.dims.index("time")] != n:
            faults.append(f"scene {name}: array {spec.name!r} has {shape[spec.dims.index('time')]} frames, "
                          f"attribute n_frames says {n}")
        if spec.name == "ogm" and shape[1:] != (H, W):
            faults.append(f"scene {name}: ogm cells {shape[1:]} differ from the store's grid {(H, W)}")
        if spec.name == "map" and shape[1:] != (len(MAP_LAYERS), H, W):
            faults.append(f"scene {name}: map shape {shape[1:]}, expected {(len(MAP_LAYERS), H, W)}")
    return faults


def rigid_error(pose: np.ndarray) -> float | None:
    """None when every (4, 4) pose is a rigid transform, else its rotation's orthogonality error
    (NaN-free input)."""
    R = pose[:, :3, :3]
    err = float(np.abs(np.einsum("tij,tkj->tik", R, R) - np.eye(3)).max(initial=0))
    if err > 1e-4 or np.abs(pose[:, 3] - [0, 0, 0, 1]).max(initial=0) > 1e-9:
        return err
    return None


def scene_value_faults(name: str, group, modalities: dict, deep: bool = False) -> list[str]:
    """Faults found from the values: poses rigid and finite, timestamps increasing, camera indices in
    range (cheap: small arrays), and with ``deep`` every OGM and map value in range (reads them all).
    ``group``: the scene's arrays by name (:class:`ogmkit.integrity.CheckedArray` or Zarr)."""
    faults = []
    pose = np.asarray(group["ego_pose"][:])
    if not np.isfinite(pose).all():
        faults.append(f"scene {name}: ego_pose has non-finite values")
    else:
        err = rigid_error(pose)
        if err is not None:
            faults.append(f"scene {name}: ego_pose is not a rigid transform (orthogonality error {err:.2g})")
    ts = np.asarray(group["timestamp"][:])
    if len(ts) > 1 and not (np.diff(ts) > 0).all():
        faults.append(f"scene {name}: timestamps are not strictly increasing")
    if modalities.get("camera"):
        ci = np.asarray(group["camera_index"][:])
        nct = group["camera"].shape[0]
        if ci.min(initial=0) < 0 or ci.max(initial=0) >= nct:
            faults.append(f"scene {name}: camera_index outside [0, {nct})")
    if deep:
        ogm = group["ogm"]
        step = max(1, int(ogm.chunks[0]))
        for a in range(0, ogm.shape[0], step):
            if np.asarray(ogm[a:a + step]).max(initial=0) > 254:
                faults.append(f"scene {name}: ogm has values above 254 (probability > 1) in frames {a}..")
                break
        if modalities.get("map"):
            mp = group["map"]
            for a in range(0, mp.shape[0], step):
                if np.asarray(mp[a:a + step]).max(initial=0) > 1:
                    faults.append(f"scene {name}: map values outside 0/1 in frames {a}..")
                    break
    return faults
