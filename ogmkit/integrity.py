"""Chunk-level integrity of Zarr groups written by ogmkit (L-OGM stores) and lopr_models (latent stores).

Zarr returns an array's fill value for a chunk that is absent, so an interrupted copy or a lost file
would otherwise read as zeros. Three guards make that impossible:

* **every chunk is written** (``write_empty_chunks``): an absent chunk is always damage;
* a **manifest** (the attribute ``ogmkit_chunks`` of every array, written before the scene's atomic
  rename) lists every chunk file of the array with its size and CRC-32. :func:`manifest_faults`
  checks presence and sizes from metadata alone (one ``stat`` per file; the open check of every
  reader), :func:`checksum_faults` reads the bytes (``ogmkit validate --deep``);
* chunks are compressed with Zstandard's content checksum, and every read goes through
  :class:`CheckedArray`, which refuses an absent chunk and turns a decode failure into a
  :class:`StoreReadError` naming the store, the scene, the array, the chunk and the remedy.
"""
from __future__ import annotations

import json
import os
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from .schema import SchemaError

__all__ = ["MANIFEST_KEY", "StoreReadError", "write_manifest", "manifest_faults", "checksum_faults",
           "CheckedArray", "zstd_with_checksum"]

MANIFEST_KEY = "ogmkit_chunks"    #: array attribute: {chunk key: [bytes, CRC-32]} of every chunk written


class StoreReadError(SchemaError):
    """A chunk that is absent or does not decode; the message names the store, scene, array and chunk."""


def zstd_with_checksum():
    """The compressor of every array ogmkit writes: Zstandard with its content checksum, so that a
    corrupt chunk fails to decode instead of decoding to wrong values."""
    from zarr.codecs import ZstdCodec

    return ZstdCodec(level=0, checksum=True)


def _crc32(path: Path) -> int:
    crc = 0
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            crc = zlib.crc32(block, crc)
    return crc


def _array_dirs(group_dir: Path) -> list[Path]:
    return sorted(p for p in group_dir.iterdir() if p.is_dir() and not p.name.startswith(".")
                  and (p / "zarr.json").is_file())


def read_json_file(path: Path, what: str) -> dict:
    """A JSON object file of a store; :class:`SchemaError` naming the file when absent or unreadable."""
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise SchemaError(f"{path} is missing ({what})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SchemaError(f"{path}: not JSON ({what}; {e})") from None
    except OSError as e:
        raise SchemaError(f"{path}: cannot be read ({what}; {e.strerror})") from None
    if not isinstance(d, dict):
        raise SchemaError(f"{path}: not a JSON object ({what})")
    return d


def _read_meta(array_dir: Path) -> dict:
    return read_json_file(array_dir / "zarr.json", "array metadata")


def write_manifest(group_dir: str | os.PathLike) -> dict:
    """Record every chunk file of every array of ``group_dir`` (size and CRC-32) in the array's own
    metadata (attribute :data:`MANIFEST_KEY`). Called on a group no reader sees yet (before the
    atomic rename). Returns ``{array: number of chunks}``."""
    counts = {}
    for d in _array_dirs(Path(group_dir)):
        files = sorted(p for p in (d / "c").rglob("*") if p.is_file()) if (d / "c").is_dir() else []
        if (d / "c").is_file():
            files = [d / "c"]
        chunks = {p.relative_to(d).as_posix(): [p.stat().st_size, _crc32(p)] for p in files}
        meta = _read_meta(d)
        meta.setdefault("attributes", {})[MANIFEST_KEY] = chunks
        tmp = d / ".zarr.json.partial"
        tmp.write_text(json.dumps(meta, indent=2))
        os.replace(tmp, d / "zarr.json")
        counts[d.name] = len(chunks)
    return counts


def _manifests(group_dir: Path, metas: dict | None = None) -> dict[Path, dict]:
    """Per array directory, its chunk manifest (from ``metas``, the arrays' parsed metadata by name,
    when the caller has read them already); :class:`SchemaError` when one is absent."""
    out = {}
    for d in _array_dirs(group_dir):
        meta = metas[d.name] if metas is not None and d.name in metas else _read_meta(d)
        chunks = (meta.get("attributes") or {}).get(MANIFEST_KEY)
        if not isinstance(chunks, dict):
            raise SchemaError(f"{d / 'zarr.json'} has no chunk manifest (attribute {MANIFEST_KEY!r}); the array "
                              "was not written by ogmkit or its metadata was replaced")
        out[d] = chunks
    return out


def manifest_faults(group_dir: str | os.PathLike, metas: dict | None = None) -> list[str]:
    """Chunk files the manifests list that are absent or of another size (metadata only: one stat
    each). ``metas``: the arrays' metadata by name, when already read."""
    try:
        manifests = _manifests(Path(group_dir), metas)
    except SchemaError as e:
        return [str(e)]
    faults = []
    stat = os.stat
    for d, chunks in manifests.items():
        base = f"{d}/"                      # plain strings: pathlib would triple the cost of a stat
        for rel, entry in chunks.items():
            try:
                have = stat(base + rel).st_size
            except FileNotFoundError:
                faults.append(f"{base}{rel} is missing (the array's manifest lists it)")
                continue
            if have != entry[0]:
                faults.append(f"{base}{rel} has {have} bytes, the manifest says {entry[0]} (truncated or overwritten)")
    return faults


def checksum_faults(group_dir: str | os.PathLike) -> list[str]:
    """Chunk files whose CRC-32 differs from the manifest's (reads every byte)."""
    try:
        manifests = _manifests(Path(group_dir))
    except SchemaError as e:
        return [str(e)]
    return [f"{d / rel}: checksum differs from the manifest (the bytes changed after they were written)"
            for d, chunks in manifests.items() for rel, entry in chunks.items()
            if (d / rel).is_file() and _crc32(d / rel) != entry[1]]


def _chunk_ranges(sel: Any, shape: tuple, chunks: tuple) -> list[range] | None:
    """Per dimension, the chunk indices a basic selection touches (None when it is not basic)."""
    if not isinstance(sel, tuple):
        sel = (sel,)
    if any(s is Ellipsis for s in sel):
        i = next(k for k, s in enumerate(sel) if s is Ellipsis)
        sel = sel[:i] + (slice(None),) * (len(shape) - len(sel) + 1) + sel[i + 1:]
    sel = sel + (slice(None),) * (len(shape) - len(sel))
    out = []
    for s, n, c in zip(sel, shape, chunks):
        if isinstance(s, (int, np.integer)):
            k = int(s) + n if s < 0 else int(s)
            out.append(range(k // c, k // c + 1))
        elif isinstance(s, slice):
            idx = range(*s.indices(n))
            if len(idx) == 0:
                return []
            lo, hi = min(idx[0], idx[-1]), max(idx[0], idx[-1])
            out.append(range(lo // c, hi // c + 1))
        else:
            return None
    return out


class CheckedArray:
    """A read-only Zarr array that never returns fill values for absent chunks and names the chunk
    when one does not decode. ``a[...]`` like the Zarr array; other attributes pass through."""

    def __init__(self, array, array_dir: str | os.PathLike, label: str, remedy: str):
        self._array = array
        self._dir = Path(array_dir)
        self.label, self.remedy = label, remedy

    def __getattr__(self, name: str):
        return getattr(self._array, name)

    def __len__(self) -> int:
        return self._array.shape[0]

    def _chunk_keys(self, sel: Any) -> list[str]:
        shape, chunks = tuple(self._array.shape), tuple(self._array.chunks)
        if not shape:
            return ["c"]
        ranges = _chunk_ranges(sel, shape, chunks)
        if ranges is None:
            ranges = [range(-(-n // c)) for n, c in zip(shape, chunks)]
        keys = [""]
        for r in ranges:
            keys = [f"{k}/{i}" for k in keys for i in r]
        return ["c" + k for k in keys] if ranges else []

    def _error(self, key: str, problem: str) -> StoreReadError:
        return StoreReadError(f"{self._dir / key}: {self.label}, chunk {key} {problem}; {self.remedy}")

    def __getitem__(self, sel: Any):
        keys = self._chunk_keys(sel)
        for key in keys:
            if not (self._dir / key).is_file():
                raise self._error(key, "is missing")
        try:
            return self._array[sel]
        except Exception as e:  # noqa: BLE001  (any decode failure becomes one named error)
            bad = self._first_bad_chunk(keys)
            raise self._error(bad or keys[0] if keys else "?", f"does not decode ({type(e).__name__}: "
                                                                f"{str(e).splitlines()[0] if str(e) else ''})") from e

    def _first_bad_chunk(self, keys: list[str]) -> str | None:
        chunks = tuple(self._array.chunks)
        for key in keys:
            idx = [int(i) for i in key.split("/")[1:]]
            region = tuple(slice(i * c, (i + 1) * c) for i, c in zip(idx, chunks))
            try:
                self._array[region]
            except Exception:  # noqa: BLE001
                return key
        return None
