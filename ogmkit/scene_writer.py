"""Your own data in an ogmkit store: OGMs from another sensor, simulator or pipeline.

    from ogmkit.grid import GridSpec
    from ogmkit.store import write_scene

    write_scene("mine.zarr", "drive-001", ogm, ego_pose, timestamp,
                grid=GridSpec((128, 128), 1 / 3), location="my-city", map=map_layers)

``ogm``: (T, H, W) occupancy probabilities in [0, 1] (float; 0.5 = unknown) or the stored scale
(uint8 0..254, 127 = unknown). ``ego_pose``: (T, 4, 4) world_from_ego rigid transforms in metres.
``timestamp``: (T,) strictly increasing integer microseconds. Optional arrays follow
:data:`ogmkit.schema.ARRAYS` (``token``, ``is_keyframe``, ``map`` (T, 3, H, W) 0/1, and the camera
arrays together with ``camera_channels``). Everything is checked before anything is written; a
fault raises :class:`WriteError` naming the argument, what was given and what is expected. The scene
is then written like a build writes it (atomic, checksummed, with its manifest), so every reader
applies the same checks to it. ``ogmkit import`` is this function on files.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from .grid import GridSpec
from .schema import ARRAYS, DEFAULT_CAMERA_CODEC, DEFAULT_CAMERA_QUALITY, MAP_LAYERS, SchemaError, encode_ogm, rigid_error

__all__ = ["write_scene", "WriteError", "prepare_scene"]

CAMERA_ARRAYS = ("camera", "camera_timestamp", "camera_index", "camera_intrinsic", "camera_extrinsic")


class WriteError(SchemaError):
    """An argument of :func:`write_scene` does not follow the schema."""


def _ogm(ogm: Any, grid: GridSpec) -> np.ndarray:
    a = np.asarray(ogm)
    if a.ndim != 3:
        raise WriteError(f"ogm must be (time, y, x), got shape {a.shape}")
    if a.shape[1:] != tuple(grid.shape):
        raise WriteError(f"ogm cells {a.shape[1:]} differ from the store's grid {tuple(grid.shape)}")
    if a.dtype == np.uint8:
        if a.size and a.max() > 254:
            raise WriteError("ogm is uint8 with values up to 255: give the stored scale 0..254 (127 = unknown) "
                             "or float probabilities in [0, 1]")
        return a
    if a.dtype.kind != "f":
        raise WriteError(f"ogm has dtype {a.dtype}: give float probabilities in [0, 1] or uint8 0..254")
    if not np.isfinite(a).all():
        raise WriteError("ogm has non-finite values")
    if a.size and (a.min() < 0 or a.max() > 1):
        raise WriteError(f"ogm values span [{a.min():.3g}, {a.max():.3g}]: give probabilities in [0, 1] "
                         "(log-odds or percentages must be converted)")
    return encode_ogm(a)


def _pose(pose: Any, n: int) -> np.ndarray:
    a = np.asarray(pose)
    if a.shape != (n, 4, 4):
        raise WriteError(f"ego_pose must be (time, 4, 4) world_from_ego with {n} frames, got shape {a.shape}")
    if a.dtype.kind != "f" or not np.isfinite(a).all():
        raise WriteError(f"ego_pose must hold finite floats, got dtype {a.dtype}")
    a = a.astype(np.float64)
    err = rigid_error(a)
    if err is not None:
        raise WriteError(f"ego_pose is not a rigid transform (rotation orthogonality error {err:.2g}, or the "
                         "last row is not 0 0 0 1)")
    return a


def _timestamp(ts: Any, n: int) -> np.ndarray:
    a = np.asarray(ts)
    if a.shape != (n,):
        raise WriteError(f"timestamp must be (time,) with {n} frames, got shape {a.shape}")
    if a.dtype.kind not in "iu":
        raise WriteError(f"timestamp must be integer microseconds, got dtype {a.dtype} (seconds? multiply by "
                         "1e6 and round)")
    a = a.astype(np.int64)
    d = np.diff(a)
    if len(d) and not (d > 0).all():
        raise WriteError("timestamp must be strictly increasing")
    if len(d) and np.median(d) < 1000:
        raise WriteError(f"timestamp steps of {np.median(d):.0f} look like milliseconds or seconds: give "
                         "microseconds (a 10 Hz sequence steps by 100000)")
    return a


def _optional(name: str, value: Any, n: int, grid: GridSpec) -> np.ndarray:
    spec = ARRAYS[name]
    a = np.asarray(value, dtype=str) if spec.dtype == "str" else np.asarray(value)
    if a.ndim != len(spec.dims):
        raise WriteError(f"{name} must have dimensions {spec.dims}, got shape {a.shape}")
    if "time" in spec.dims and a.shape[0] != n:
        raise WriteError(f"{name} has {a.shape[0]} frames, ogm has {n}")
    if name == "map":
        if a.shape[1:] != (len(MAP_LAYERS), *grid.shape):
            raise WriteError(f"map must be (time, {len(MAP_LAYERS)}, H, W) with layers {', '.join(MAP_LAYERS)} "
                             f"on the grid {tuple(grid.shape)}, got {a.shape}")
        if a.size and (a.min() < 0 or a.max() > 1):
            raise WriteError("map values must be 0 or 1")
    if spec.dtype != "str":
        if spec.dtype == "bool" and a.dtype != bool:
            raise WriteError(f"{name} must be bool, got dtype {a.dtype}")
        if np.dtype(spec.dtype).kind in "iu" and a.dtype.kind not in "iub":
            raise WriteError(f"{name} must be {spec.dtype}, got dtype {a.dtype}")
        a = a.astype(spec.dtype)
    return a


def prepare_scene(name: str, ogm: Any, ego_pose: Any, timestamp: Any, grid: GridSpec, *,
                  location: str | None = None, rate_hz: float | None = None, source: str = "user",
                  camera_channels: tuple[str, ...] = (), notes: tuple[str, ...] = (),
                  **arrays: Any) -> tuple[dict, dict]:
    """``(arrays, attrs)`` ready for :func:`ogmkit.store.write_scene_arrays`, after every check."""
    if not name or name.startswith(".") or "/" in name or os.sep in name:
        raise WriteError(f"scene name {name!r}: give a non-empty name without '/' that does not start with '.'")
    unknown = sorted(set(arrays) - set(ARRAYS))
    if unknown:
        raise WriteError(f"unknown array(s) {unknown}; optional arrays are "
                         f"{sorted(set(ARRAYS) - {'ogm', 'ego_pose', 'timestamp'})}")
    q = _ogm(ogm, grid)
    n = int(q.shape[0])
    out = {"ogm": q, "ego_pose": _pose(ego_pose, n), "timestamp": _timestamp(timestamp, n)}
    out["token"] = _optional("token", arrays.pop("token", [f"{name}-{t}" for t in range(n)]), n, grid)
    out["is_keyframe"] = _optional("is_keyframe", arrays.pop("is_keyframe", np.ones(n, bool)), n, grid)
    cams = [k for k in CAMERA_ARRAYS if k in arrays]
    if cams and len(cams) != len(CAMERA_ARRAYS):
        raise WriteError(f"camera arrays come together: give {', '.join(CAMERA_ARRAYS)} (missing: "
                         f"{', '.join(k for k in CAMERA_ARRAYS if k not in arrays)})")
    if cams and len(camera_channels) != np.asarray(arrays["camera"]).shape[1]:
        raise WriteError("camera_channels must name each camera view")
    for key, value in arrays.items():
        out[key] = _optional(key, value, n, grid)
    if rate_hz is None:
        rate_hz = float(1e6 / np.median(np.diff(out["timestamp"]))) if n > 1 else 0.0
    attrs = dict(location=location, source=source, rate_hz=round(float(rate_hz), 3),
                 modalities={"map": "map" in out, "camera": bool(cams)},
                 build_config={"writer": "ogmkit.store.write_scene"}, notes=list(notes),
                 camera_channels=list(camera_channels), map_layers=list(MAP_LAYERS) if "map" in out else [])
    return out, attrs


def write_scene(store: str | os.PathLike, name: str, ogm: Any, ego_pose: Any, timestamp: Any, *,
                grid: GridSpec | None = None, overwrite: bool = False, camera_codec: str = DEFAULT_CAMERA_CODEC,
                camera_quality: int = DEFAULT_CAMERA_QUALITY, **kwargs: Any) -> Path:
    """Check and write one scene of your own to ``store`` (created when absent; see the module
    docstring). ``grid`` is needed to create a store and must match an existing one's. An existing
    scene of that name is replaced only with ``overwrite``. Camera images are stored with
    ``camera_codec`` (``"zstd"`` or ``"png"`` to keep them bit-exact). Returns the scene's directory."""
    from .store import StoreLock, consolidate, create_or_open, open_store, write_scene_arrays

    store = Path(store)
    if (store / "zarr.json").exists():
        have = GridSpec.from_attr(open_store(store).attrs["grid"])
        if grid is not None and grid.to_attr() != have.to_attr():
            raise WriteError(f"{store} has grid {have.to_attr()}, the scene was given {grid.to_attr()}")
        grid = have
    elif grid is None:
        raise WriteError(f"{store} does not exist yet: give grid=GridSpec(shape, resolution_m) to create it")
    elif store.exists() and not store.is_dir():
        raise WriteError(f"{store} is a file, not a store")
    arrays, attrs = prepare_scene(name, ogm, ego_pose, timestamp, grid, **kwargs)
    with StoreLock(store):
        create_or_open(store, grid, "user")
        if (store / "scenes" / name).exists() and not overwrite:
            raise WriteError(f"{store} already has a scene {name!r}; pass overwrite=True to replace it")
        write_scene_arrays(store, name, arrays, attrs, camera_codec, camera_quality)
        consolidate(store)
    return store / "scenes" / name
