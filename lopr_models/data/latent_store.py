"""The latent store that ``lopr encode`` writes (schema below) and its reader.

    /                        attrs: schema "lopr_models.latents", schema_version, checkpoint,
                                    checkpoint_model, checkpoint_config, source_store,
                                    source_schema_version, grid, latent_shape, dtype, created_by
    /scenes/<scene name>/    attrs: n_frames, rate_hz, source_scene, complete
        mu        (time, channel, h, w)   float16 / float32   posterior mean
        logvar    (time, channel, h, w)   float16 / float32   posterior log-variance
        timestamp (time,)                 int64               copied from the source (microseconds)

Frame ``t`` of ``scenes/<name>/mu`` is the encoding of frame ``t`` of the source scene ``<name>``.
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["LATENT_SCHEMA", "LATENT_SCHEMA_VERSION", "LATENT_DIMS", "open_latents", "read_latent_root", "latent_scene"]

LATENT_SCHEMA = "lopr_models.latents"
#: 2: every chunk written and checksummed, a manifest per scene (:mod:`ogmkit.integrity`)
LATENT_SCHEMA_VERSION = 2
LATENT_DIMS = ("time", "channel", "h", "w")


def read_latent_root(path: str | os.PathLike) -> dict:
    """The root attributes of a latent store, after checking its schema (one-line errors naming the file)."""
    from ogmkit.store import SchemaError, read_json_file

    p = Path(path)
    if not p.is_dir():
        raise SchemaError(f"{p}: not a latent store (" + ("a file)" if p.exists() else "does not exist)"))
    attrs = read_json_file(p / "zarr.json", "the latent store's root metadata").get("attributes") or {}
    if attrs.get("schema") != LATENT_SCHEMA:
        raise SchemaError(f"{p} is not a latent store (schema {attrs.get('schema')!r}); `lopr encode` writes them")
    version = attrs.get("schema_version")
    if version != LATENT_SCHEMA_VERSION:
        raise SchemaError(f"{p}: latent schema version {version!r}, this lopr_models reads {LATENT_SCHEMA_VERSION}"
                          + ("; re-encode it with `lopr encode --overwrite`" if isinstance(version, int)
                             and version < LATENT_SCHEMA_VERSION else ""))
    return attrs


def open_latents(path: str | os.PathLike):
    """Open a latent store read-only after checking its schema; ``root["scenes/<name>/mu"]``."""
    import zarr

    read_latent_root(path)
    return zarr.open_group(str(Path(path)), mode="r")


def latent_scene(root, path: str | os.PathLike, name: str):
    """The arrays of one latent scene as :class:`ogmkit.integrity.CheckedArray` after checking its
    files against its manifest."""
    from ogmkit.integrity import manifest_faults
    from ogmkit.store import CheckedGroup, SchemaError

    scene_dir = Path(path) / "scenes" / name
    faults = manifest_faults(scene_dir)
    if faults:
        raise SchemaError(faults[0] + (f" (and {len(faults) - 1} more)" if len(faults) > 1 else "")
                          + "; re-encode the scene with `lopr encode`")
    return CheckedGroup(root[f"scenes/{name}"], scene_dir, Path(path), name,
                        f"re-encode it with `lopr encode --scene {name}`")
