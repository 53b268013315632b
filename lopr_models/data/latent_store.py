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

__all__ = ["LATENT_SCHEMA", "LATENT_SCHEMA_VERSION", "LATENT_DIMS", "open_latents"]

LATENT_SCHEMA = "lopr_models.latents"
LATENT_SCHEMA_VERSION = 1
LATENT_DIMS = ("time", "channel", "h", "w")


def open_latents(path: str | os.PathLike):
    """Open a latent store read-only after checking its schema; ``root["scenes/<name>/mu"]``."""
    import zarr

    p = Path(path)
    if not (p / "zarr.json").exists():
        raise FileNotFoundError(f"{p}: not a Zarr store")
    root = zarr.open_group(str(p), mode="r")
    if root.attrs.get("schema") != LATENT_SCHEMA:
        raise ValueError(f"{p} is not a latent store (schema {root.attrs.get('schema')!r})")
    if int(root.attrs.get("schema_version", 0)) > LATENT_SCHEMA_VERSION:
        raise ValueError(f"{p}: latent schema version {root.attrs.get('schema_version')} is newer than this "
                         f"lopr_models reads ({LATENT_SCHEMA_VERSION})")
    return root


