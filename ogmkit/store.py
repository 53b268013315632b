"""Open, write and read L-OGM stores (Zarr v3 directories; the schema is in :mod:`ogmkit.schema`).

Reliability rules:

* one writer per store: :class:`StoreLock` holds an exclusive ``flock`` on ``<store>/.ogmkit.lock``
  for the whole build, so a second concurrent build is refused (the OS releases the lock when a
  process dies, so a killed build never leaves a stale lock);
* a scene is written under ``scenes/.partial-<name>`` and renamed to ``scenes/<name>`` once all its
  arrays are written and it is marked ``complete``; a directory rename is atomic, so a scene either
  exists complete or not at all, and a killed build leaves only ``.partial-*`` directories that the
  next build removes and redoes;
* every chunk is written and listed, with its size and CRC-32, in the scene's manifest before the
  rename; readers refuse a scene whose files do not match it (:mod:`ogmkit.integrity`);
* consolidated metadata is rewritten after every scene.

Reading: :func:`open_store` checks the root, :func:`list_scenes` the scene directories, and
:func:`check_scene` one scene from metadata only (schema, grid, lengths, dtypes, manifest), so
every reader (:class:`SceneReader`, ``lopr_models.data.StoreIndex``) refuses a damaged store before
work starts, with one line naming the file and the problem.
"""
from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .grid import GridSpec
from .locks import DirLock, DirLocked
from .integrity import CheckedArray, StoreReadError, checksum_faults, manifest_faults, read_json_file, write_manifest, \
    zstd_with_checksum
from .schema import ARRAYS, CAMERA_SIZE, DEFAULT_CAMERA_CODEC, DEFAULT_CAMERA_QUALITY, FRAMES_PER_CHUNK, \
    READABLE_SCHEMA_VERSIONS, SCHEMA_VERSION, SchemaError, array_attrs, encode_ogm, scene_metadata_faults, \
    scene_value_faults

PARTIAL_PREFIX = ".partial-"


def _zarr():
    import zarr

    from . import image_codec  # noqa: F401 - registers the camera images' codec with Zarr
    return zarr


def load_codecs() -> None:
    """Import Zarr and register the store's codecs (the camera images') now, instead of at the first
    store access: a build loads them once before forking its workers, which then inherit them."""
    _zarr()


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
    others = [c.name for c in path.iterdir() if c.name != ".ogmkit.lock"] if path.is_dir() else []
    if others and not (path / "zarr.json").exists():
        raise SchemaError(f"{path} is a non-empty folder that is not a store ({', '.join(sorted(others)[:3])}...); "
                          "choose another --out")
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


def write_scene_arrays(path: str | Path, name: str, arrays: dict, attrs: dict,
                       camera_codec: str = DEFAULT_CAMERA_CODEC, camera_quality: int = DEFAULT_CAMERA_QUALITY) -> None:
    """Write one scene atomically: all arrays under a partial name (every chunk, checksummed), its
    manifest, then mark it complete and rename. ``arrays`` must already follow the schema (the
    public, checking writer is :func:`ogmkit.scene_writer.write_scene`). The camera images are
    stored with ``camera_codec`` at ``camera_quality`` (:func:`ogmkit.image_codec.camera_codecs`)."""
    from .image_codec import camera_codecs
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
        codecs = camera_codecs(camera_codec, camera_quality) if key == "camera" else \
            dict(compressors=zstd_with_checksum())
        a = g.create_array(key, shape=value.shape, chunks=tuple(max(1, c) for c in chunks), dtype=dtype,
                           dimension_names=spec.dims, fill_value=None if spec.dtype == "str" else 0,
                           config={"write_empty_chunks": True}, **codecs)
        if value.size:
            a[...] = value
        a.attrs.update(array_attrs(spec))
    g.attrs.update(dict(attrs, n_frames=n, complete=False))
    write_manifest(partial)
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
    """Open a store read-only after checking its root: an ogmkit store of this schema version with
    a well-formed ``grid``. Scenes are checked when a reader selects them (:func:`check_scene`)."""
    zarr = _zarr()
    path = Path(path)
    if not path.exists():
        raise SchemaError(f"{path} does not exist")
    if not path.is_dir():
        raise SchemaError(f"{path} is a file, not a store (a Zarr directory)")
    meta = read_json_file(path / "zarr.json", "the store's root metadata; not a Zarr store?")
    attrs = meta.get("attributes") or {}
    if meta.get("node_type") != "group" or attrs.get("created_by") not in ("ogmkit", None):
        raise SchemaError(f"{path / 'zarr.json'}: not an ogmkit store")
    if attrs.get("schema_version") not in READABLE_SCHEMA_VERSIONS:
        older = isinstance(attrs.get("schema_version"), int) and attrs["schema_version"] < SCHEMA_VERSION
        raise SchemaError(f"{path}: schema_version {attrs.get('schema_version')!r}, this ogmkit reads "
                          f"{' and '.join(map(str, READABLE_SCHEMA_VERSIONS))}"
                          + ("; rebuild it (older stores have no chunk manifests)" if older else ""))
    if "grid" not in attrs:
        raise SchemaError(f"{path / 'zarr.json'}: root attribute 'grid' missing")
    try:
        GridSpec.from_attr(attrs["grid"])
    except Exception as e:  # noqa: BLE001
        raise SchemaError(f"{path / 'zarr.json'}: root attribute 'grid' is malformed ({e})") from None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        root = zarr.open_group(str(path), mode="r", use_consolidated=False)
    return root


def store_path_of(root) -> Path:
    """The directory of an opened store."""
    return Path(str(getattr(root.store, "root", root.store)))


def list_scenes(path: str | Path) -> list[str]:
    """The complete scenes of a store, refusing scene directories that are damaged (no readable
    ``zarr.json``, not marked complete); builds in progress (``.partial-*``) are ignored."""
    d = Path(path) / "scenes"
    if not d.is_dir():
        raise SchemaError(f"{d} is missing (the store has no scenes group)")
    out = []
    for child in sorted(d.iterdir()):
        if not child.is_dir() or child.name.startswith("."):
            continue
        attrs = read_json_file(child / "zarr.json", f"scene {child.name}").get("attributes") or {}
        if attrs.get("complete") is not True:
            raise SchemaError(f"{child}: scene not marked complete (damaged, or written by another tool)")
        out.append(child.name)
    return out


def read_scene_metadata(path: str | Path, name: str) -> tuple[dict, dict]:
    """``(attrs, arrays)`` of a scene from its JSON files: the group attributes, and per array
    present its Zarr metadata. Raises :class:`SchemaError` naming a file that is not readable."""
    scene_dir = Path(path) / "scenes" / name
    if not scene_dir.is_dir():
        have = list_scenes(path) if (Path(path) / "scenes").is_dir() else []
        raise KeyError(f"scene {name!r} is not in {path} (scenes: {', '.join(have) or 'none'})")
    attrs = read_json_file(scene_dir / "zarr.json", f"scene {name}").get("attributes") or {}
    arrays = {}
    for child in sorted(scene_dir.iterdir()):
        if child.is_dir() and not child.name.startswith("."):
            meta = read_json_file(child / "zarr.json", f"array {child.name} of scene {name}")
            if meta.get("node_type") == "array":
                arrays[child.name] = meta
    return attrs, arrays


def _scene_faults(path: str | Path, name: str, grid_shape: tuple) -> tuple[list[str], tuple[dict, dict] | None]:
    try:
        attrs, arrays = read_scene_metadata(path, name)
    except SchemaError as e:
        return [str(e)], None
    faults = [f"{Path(path)}: {f}" for f in scene_metadata_faults(name, attrs, arrays, grid_shape)]
    return faults + manifest_faults(Path(path) / "scenes" / name, arrays), (attrs, arrays)


def scene_faults(path: str | Path, name: str, grid_shape: tuple) -> list[str]:
    """Every fault of a scene visible without reading chunks: metadata and the manifest."""
    return _scene_faults(path, name, grid_shape)[0]


def check_scene(path: str | Path, name: str, grid_shape: tuple) -> tuple[dict, dict]:
    """``(attrs, arrays)`` of a scene (:func:`read_scene_metadata`) after checking it from metadata
    only (:func:`scene_faults`); :class:`SchemaError` with the first fault (and how many more)."""
    faults, meta = _scene_faults(path, name, grid_shape)
    if faults:
        more = f" (and {len(faults) - 1} more faults; `ogmkit validate {path}` lists them)" if len(faults) > 1 else ""
        raise SchemaError(faults[0] + more)
    return meta


def rebuild_hint(path: str | Path, name: str, source_kind: str | None) -> str:
    """What to do about a damaged scene."""
    if source_kind in ("nuscenes", "waymo", "synthetic"):
        kind = "nuscenes" if source_kind == "synthetic" else source_kind
        return f"rebuild it: `ogmkit build {kind} --out {path} --scene {name}` redoes a damaged scene"
    return f"write scene {name} again (ogmkit.store.write_scene or `ogmkit import`)"


def validate_store(path: str | Path, deep: bool = False) -> list[str]:
    """All faults of a store (empty list: valid). Metadata, completeness (every file the manifests
    list, with its size) and the small arrays' values; ``deep`` also verifies every file's checksum
    and decodes every chunk, checking OGM and map value ranges."""
    path = Path(path)
    try:
        root = open_store(path)
    except SchemaError as e:
        return [str(e)]
    grid = GridSpec.from_attr(root.attrs["grid"])
    scenes_dir = path / "scenes"
    if not scenes_dir.is_dir():
        return [f"{scenes_dir} is missing (the store has no scenes group)"]
    faults = [f"scene {c.name[len(PARTIAL_PREFIX):]}: incomplete (left by an interrupted build; rerun the build)"
              for c in sorted(scenes_dir.iterdir()) if c.name.startswith(PARTIAL_PREFIX)]
    names = [c.name for c in sorted(scenes_dir.iterdir()) if c.is_dir() and not c.name.startswith(".")]
    if not names:
        faults.append(f"{path}: no scenes")
    for name in names:
        found = scene_faults(path, name, grid.shape)
        if deep:
            found += checksum_faults(scenes_dir / name)
        if not found:
            try:
                reader = SceneReader(root, name, checked=True)
                found = [f"{path}: {f}" for f in scene_value_faults(name, reader.group, reader.modalities, deep=deep)]
                if deep:
                    found += _decode_all(reader)
            except SchemaError as e:
                found = [str(e)]
        faults += found
    return faults


def _decode_all(reader: "SceneReader") -> list[str]:
    """Decode every chunk of every array of a scene (one fault per array that fails)."""
    faults = []
    for key in reader.group.array_keys():
        a = reader.group[key]
        per_chunk = int(np.prod(a.chunks)) * np.dtype(a.dtype).itemsize if a.dtype != object else 1 << 16
        step = max(1, int(a.chunks[0]) * max(1, (64 << 20) // max(per_chunk, 1))) if a.shape else 1
        try:
            for i in range(0, max(a.shape[0], 1) if a.shape else 1, step):
                a[i:i + step] if a.shape else a[()]
        except StoreReadError as e:
            faults.append(str(e))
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


class CheckedGroup:
    """The arrays of one scene as :class:`~ogmkit.integrity.CheckedArray` (``group["ogm"]``)."""

    def __init__(self, group, scene_dir: Path, store: Path, name: str, remedy: str):
        self._group, self._dir, self._store, self._name, self.remedy = group, scene_dir, store, name, remedy
        self.attrs = dict(group.attrs)
        self._arrays: dict[str, CheckedArray] = {}

    def array_keys(self):
        return sorted(self._group.array_keys())

    def __contains__(self, key: str) -> bool:
        return key in set(self._group.array_keys())

    def __getitem__(self, key: str) -> CheckedArray:
        if key not in self._arrays:
            try:
                arr = self._group[key]
            except KeyError:
                raise SchemaError(f"{self._dir}: scene {self._name} has no array {key!r}") from None
            self._arrays[key] = CheckedArray(arr, self._dir / key, f"store {self._store}, scene {self._name}, "
                                                                  f"array {key}", self.remedy)
        return self._arrays[key]


def checked_group(root, name: str, source_kind: Any = None) -> CheckedGroup:
    """The arrays of scene ``name`` of an opened store, read through :class:`CheckedArray`."""
    path = store_path_of(root)
    group = root[f"scenes/{name}"]
    kind = group.attrs.get("source") or source_kind or root.attrs.get("source_kind")
    return CheckedGroup(group, path / "scenes" / name, path, name, rebuild_hint(path, name, kind))


class SceneReader:
    """Read one scene of a store: decoded OGMs, poses, modalities and planned trajectories.

    Opening checks the scene from metadata (:func:`check_scene`); every read goes through
    :class:`~ogmkit.integrity.CheckedArray` (an absent or corrupt chunk is an error, never zeros).
    """

    def __init__(self, root, name: str, checked: bool = False):
        self.name = name
        path = store_path_of(root)
        self.grid = GridSpec.from_attr(root.attrs["grid"])
        if not checked:
            check_scene(path, name, self.grid.shape)
        elif not (path / "scenes" / name).is_dir():
            raise KeyError(f"scene {name!r} is not in {path}")
        self.group = checked_group(root, name)
        self.attrs = self.group.attrs
        self.modalities = dict(self.attrs.get("modalities") or {})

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
        if not self.modalities.get("camera"):
            raise KeyError(f"scene {self.name} has no cameras")
        idx = self.group["camera_index"][t]
        cams = self.group["camera"]
        return np.stack([cams[int(k), c] for c, k in enumerate(idx)])

    def camera_offsets_s(self, t: int) -> np.ndarray:
        """(camera,) float64 seconds from frame ``t`` to each of :meth:`camera_images`' images
        (negative: the image is older). Near zero with 12 Hz cameras; up to about 0.25 s when
        the store holds keyframe images only (2 Hz; the scene's notes say so)."""
        if not self.modalities.get("camera"):
            raise KeyError(f"scene {self.name} has no cameras")
        idx = np.asarray(self.group["camera_index"][t])
        cam_ts = np.asarray(self.group["camera_timestamp"][:])
        own = cam_ts[idx, np.arange(idx.shape[0])]
        return (own - int(self.group["timestamp"][t])) / 1e6


__all__ = ["StoreLock", "StoreLocked", "create_or_open", "complete_scenes", "clean_partials", "write_scene",
           "write_scene_arrays", "consolidate", "open_store", "list_scenes", "read_scene_metadata", "scene_faults",
           "check_scene", "checked_group", "validate_store", "store_info", "SceneReader", "StoreReadError",
           "SchemaError", "CAMERA_SIZE", "encode_ogm", "load_codecs"]


def write_scene(*args, **kwargs):
    """Write your own scene (see :func:`ogmkit.scene_writer.write_scene`)."""
    from .scene_writer import write_scene as _write
    return _write(*args, **kwargs)
