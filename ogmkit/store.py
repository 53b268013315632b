"""Open, write and read L-OGM stores (Zarr v3 directories; the schema is in :mod:`ogmkit.schema`).

Reliability rules:

* one writer per store: :class:`StoreLock` holds an exclusive ``flock`` on ``<store>/.ogmkit.lock``
  for the whole build, so a second concurrent build is refused (the OS releases the lock when a
  process dies, so a killed build never leaves a stale lock);
* a scene is written under ``scenes/.partial-<name>`` and renamed to ``scenes/<name>`` once all its
  arrays are written and it is marked ``complete``; a directory rename is atomic, so a scene either
  exists complete or not at all, and a killed build leaves only ``.partial-*`` directories that the
  next build removes and redoes;
* consolidated metadata is rewritten after every scene.
"""
from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np

from .grid import GridSpec
from .locks import DirLock, DirLocked
from .schema import ARRAYS, CAMERA_SIZE, FRAMES_PER_CHUNK, SCHEMA_VERSION, SchemaError, array_attrs, \
    encode_ogm, validate_scene

PARTIAL_PREFIX = ".partial-"


def _zarr():
    import zarr
    return zarr


class StoreLocked(DirLocked):
    pass


class StoreLock(DirLock):
    """Exclusive writer lock on a store directory (``<store>/.ogmkit.lock``; context manager)."""

    lock_name = ".ogmkit.lock"
    what = "build"
    error = StoreLocked


def create_or_open(path: str | Path, grid: GridSpec, source_kind: str, overwrite: bool = False):
    """Open a store for writing, creating it if needed. An existing store must have the same grid."""
    zarr = _zarr()
    path = Path(path)
    if overwrite and path.exists():
        for child in path.iterdir():
            if child.name != ".ogmkit.lock":
                shutil.rmtree(child) if child.is_dir() else child.unlink()
    if (path / "zarr.json").exists():
        root = zarr.open_group(str(path), mode="r+")
        attrs = dict(root.attrs)
        if attrs.get("schema_version") != SCHEMA_VERSION:
            raise SchemaError(f"{path}: schema_version {attrs.get('schema_version')} != {SCHEMA_VERSION}; "
                              "rebuild with --overwrite")
        if GridSpec.from_attr(attrs["grid"]).to_attr() != grid.to_attr():
            raise SchemaError(f"{path}: was built with grid {attrs['grid']}, this build asks for "
                              f"{grid.to_attr()}; use another --out or --overwrite")
    else:
        root = zarr.open_group(str(path), mode="a")
        root.attrs.update(schema_version=SCHEMA_VERSION, grid=grid.to_attr(), created_by="ogmkit",
                          source_kind=source_kind)
        root.require_group("scenes")
    return root


def complete_scenes(path: str | Path) -> list[str]:
    """Names of the complete scenes of a store."""
    zarr = _zarr()
    d = Path(path) / "scenes"
    if not d.exists():
        return []
    out = []
    for child in sorted(d.iterdir()):
        if child.is_dir() and not child.name.startswith(".") and (child / "zarr.json").exists():
            meta = json.loads((child / "zarr.json").read_text())
            if meta.get("attributes", {}).get("complete"):
                out.append(child.name)
    return out


def clean_partials(path: str | Path) -> list[str]:
    d = Path(path) / "scenes"
    removed = []
    if d.exists():
        for child in d.iterdir():
            if child.name.startswith(PARTIAL_PREFIX):
                shutil.rmtree(child)
                removed.append(child.name[len(PARTIAL_PREFIX):])
    return removed


def write_scene(path: str | Path, name: str, arrays: dict, attrs: dict) -> None:
    """Write one scene atomically: all arrays under a partial name, then mark complete and rename."""
    zarr = _zarr()
    path = Path(path)
    partial = path / "scenes" / f"{PARTIAL_PREFIX}{name}"
    final = path / "scenes" / name
    if partial.exists():
        shutil.rmtree(partial)
    g = zarr.open_group(str(partial), mode="w")
    n = int(arrays["ogm"].shape[0])
    for key, value in arrays.items():
        spec = ARRAYS[key]
        value = np.asarray(value) if spec.dtype != "str" else np.asarray(value, dtype=str)
        chunks = list(value.shape)
        if spec.dims and spec.dims[0] == "time":
            chunks[0] = min(FRAMES_PER_CHUNK, max(1, value.shape[0]))
        if key == "camera":
            chunks = [1] + list(value.shape[1:])
        dtype = str if spec.dtype == "str" else spec.dtype
        a = g.create_array(key, shape=value.shape, chunks=tuple(max(1, c) for c in chunks), dtype=dtype,
                           dimension_names=spec.dims, fill_value=None if spec.dtype == "str" else 0)
        if value.size:
            a[...] = value
        a.attrs.update(array_attrs(spec))
    g.attrs.update(dict(attrs, n_frames=n, complete=False))
    g.attrs["complete"] = True
    if final.exists():
        shutil.rmtree(final)
    os.replace(partial, final)


def consolidate(path: str | Path) -> None:
    zarr = _zarr()
    with warnings.catch_warnings():
        # Consolidated metadata is not yet part of the Zarr v3 specification; zarr-python supports it.
        warnings.simplefilter("ignore")
        zarr.consolidate_metadata(str(path))


def open_store(path: str | Path):
    """Open a store read-only after checking it is an ogmkit store of this schema version."""
    zarr = _zarr()
    path = Path(path)
    if not (path / "zarr.json").exists():
        raise SchemaError(f"{path}: not a Zarr store (no zarr.json)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        root = zarr.open_group(str(path), mode="r", use_consolidated=False)
    attrs = dict(root.attrs)
    if attrs.get("schema_version") != SCHEMA_VERSION:
        raise SchemaError(f"{path}: schema_version {attrs.get('schema_version')!r}, this ogmkit reads "
                          f"{SCHEMA_VERSION}")
    if "grid" not in attrs:
        raise SchemaError(f"{path}: root attribute 'grid' missing")
    return root


def validate_store(path: str | Path) -> list[str]:
    """All faults of a store (empty list: valid)."""
    path = Path(path)
    try:
        root = open_store(path)
    except SchemaError as e:
        return [str(e)]
    faults = []
    try:
        grid = GridSpec.from_attr(root.attrs["grid"])
    except Exception as e:  # noqa: BLE001
        return [f"{path}: root attribute 'grid' is malformed: {e}"]
    scenes_dir = path / "scenes"
    partials = [c.name for c in scenes_dir.iterdir() if c.name.startswith(PARTIAL_PREFIX)] if scenes_dir.exists() else []
    for p in partials:
        faults.append(f"scene {p[len(PARTIAL_PREFIX):]}: incomplete (left by an interrupted build; rerun the build)")
    names = [c.name for c in sorted(scenes_dir.iterdir()) if c.is_dir() and not c.name.startswith(".")] \
        if scenes_dir.exists() else []
    if not names:
        faults.append(f"{path}: no scenes")
    for name in names:
        faults += validate_scene(name, root[f"scenes/{name}"], grid.shape)
    return faults


def store_info(path: str | Path) -> dict:
    """Scenes, frames, modalities and bytes of a store."""
    root = open_store(path)
    path = Path(path)
    scenes = []
    for name in complete_scenes(path):
        g = root[f"scenes/{name}"]
        a = dict(g.attrs)
        size = sum(f.stat().st_size for f in (path / "scenes" / name).rglob("*") if f.is_file())
        scenes.append(dict(name=name, location=a.get("location"), source=a.get("source"),
                           frames=a.get("n_frames"), rate_hz=a.get("rate_hz"),
                           modalities=[k for k, v in a.get("modalities", {}).items() if v], bytes=size,
                           notes=a.get("notes", [])))
    total = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return dict(path=str(path), schema_version=root.attrs["schema_version"], grid=root.attrs["grid"],
                scenes=scenes, frames=sum(s["frames"] or 0 for s in scenes), bytes=total)


class SceneReader:
    """Read one scene of a store: decoded OGMs, poses, modalities and planned trajectories."""

    def __init__(self, root, name: str):
        self.name = name
        try:
            self.group = root[f"scenes/{name}"]
        except KeyError:
            have = sorted(root["scenes"].group_keys()) if "scenes" in root else []
            raise KeyError(f"scene {name!r} is not in the store (scenes: {', '.join(have) or 'none'})") from None
        self.attrs = dict(self.group.attrs)
        self.grid = GridSpec.from_attr(root.attrs["grid"])

    @property
    def n_frames(self) -> int:
        return int(self.attrs["n_frames"])

    def ogm(self, sl=slice(None)) -> np.ndarray:
        from .schema import decode_ogm
        return decode_ogm(self.group["ogm"][sl])

    def ego_pose(self, sl=slice(None)) -> np.ndarray:
        return self.group["ego_pose"][sl]

    def planned_trajectory(self, t: int, horizon: int, stride: int = 1) -> np.ndarray:
        """Future ego positions (x, y, z) in the ego frame of frame ``t``: shape (horizon, 3).

        Frames ``t + stride, t + 2 stride, ...``; past the end of the scene the last pose repeats.
        """
        from .trajectory import future_positions
        return future_positions(self.group["ego_pose"][:], t, horizon, stride)

    def camera_images(self, t: int) -> np.ndarray:
        """The six images nearest in time to frame ``t``: (camera, 3, 224, 224) uint8."""
        if not self.attrs.get("modalities", {}).get("camera"):
            raise KeyError(f"scene {self.name} has no cameras")
        idx = self.group["camera_index"][t]
        cams = self.group["camera"]
        return np.stack([cams[int(k), c] for c, k in enumerate(idx)])


__all__ = ["StoreLock", "StoreLocked", "create_or_open", "complete_scenes", "clean_partials", "write_scene",
           "consolidate", "open_store", "validate_store", "store_info", "SceneReader", "CAMERA_SIZE",
           "encode_ogm"]
