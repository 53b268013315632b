"""Latents of a whole store (``lopr encode``).

:func:`encode_store` runs a trained VAE-GAN's encoder over every frame of an L-OGM store and writes
the posterior parameters to a *latent store* aligned frame by frame with the source, so that
predictors train in the latent space without running the encoder (the schema is in
:mod:`lopr_models.data.latent_store`).

Frame ``t`` of ``scenes/<name>/mu`` is the encoding of frame ``t`` of the source scene ``<name>``
(every store frame, at the store's rate). Scenes are written atomically like :mod:`ogmkit.store`
does (under ``scenes/.partial-<name>``, renamed when complete); a scene already complete with the
right frame count is skipped, so an interrupted ``lopr encode`` resumes. With the KL term off
(variants ``recon`` and ``recon_adv``) ``logvar`` is untrained and meaningless.
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from .checkpoint import load_model
from .registry import config_to_dict

from .data.latent_store import LATENT_DIMS as _DIMS, LATENT_SCHEMA, LATENT_SCHEMA_VERSION

__all__ = ["encode_store", "load_vaegan"]

PARTIAL_PREFIX = ".partial-"


def load_vaegan(spec: str | os.PathLike, device: Any = "cpu"):
    """A VAE-GAN in eval mode from any model name (a checkpoint, a run directory: its latest checkpoint,
    EMA weights when it has them; or a registered name, ``vaegan`` / ``vaegan_tiny``: random init). Returns ``(model,
    source)``: the checkpoint path, or ``registry:vaegan``."""
    from .models.vaegan import VAEGAN

    model = load_model(spec, device=device)
    if not isinstance(model, VAEGAN):
        raise ValueError(f"{spec} holds a {model.registry_name!r} model, not a VAE-GAN")
    return model, getattr(model, "checkpoint_path", None) or f"registry:{model.registry_name}"


def _source_scenes(path: Path, scenes: Sequence[str] | None) -> list[str]:
    """The scenes to encode, each checked from metadata (a damaged one stops the encode before
    anything is written)."""
    from ogmkit.grid import GridSpec
    from ogmkit.store import check_scene, list_scenes, open_store

    grid = GridSpec.from_attr(open_store(path).attrs["grid"])
    have = list_scenes(path)
    if scenes is None:
        if not have:
            from ogmkit.store import StoreLock

            writer = StoreLock.holder(path)
            raise ValueError(f"{path} has no complete scene to encode"
                             + (f": a build is still writing it ({writer}); encode when it is done"
                                if writer else " (build it with `ogmkit build`)"))
        scenes = have
    missing = [s for s in scenes if s not in have]
    if missing:
        raise KeyError(f"scenes not in {path}: {', '.join(missing)} (scenes: {', '.join(have) or 'none'})")
    for name in scenes:
        check_scene(path, name, grid.shape)
    return list(scenes)


@torch.inference_mode()
def _encode_frames(model, frames: np.ndarray, batch_size: int, device: torch.device) -> tuple[np.ndarray, np.ndarray]:
    mus, lvs = [], []
    for i in range(0, len(frames), batch_size):
        x = torch.from_numpy(np.ascontiguousarray(frames[i:i + batch_size])).to(device)[:, None]
        mu, lv = model.encode(x)
        mus.append(mu.float().cpu().numpy())
        lvs.append(lv.float().cpu().numpy())
    c, h, w = model.latent_shape
    if not mus:
        return np.zeros((0, c, h, w), np.float32), np.zeros((0, c, h, w), np.float32)
    return np.concatenate(mus), np.concatenate(lvs)


def encode_store(model: str | os.PathLike, data: str | os.PathLike, out: str | os.PathLike, *,
                 batch_size: int = 64, device: Any = "cpu", dtype: str = "float16",
                 scenes: Sequence[str] | None = None, overwrite: bool = False,
                 progress: Callable[[str], None] | None = None) -> dict:
    """Encode every frame of the store ``data`` to ``out`` (a latent store, see the module docstring).

    Args:
        model: the VAE-GAN: a checkpoint, a run directory (its latest checkpoint) or the registered
            name ``vaegan`` (random init).
        data: the source L-OGM store.
        out: the latent store to write (created; an existing one must come from the same
            checkpoint, source and dtype unless ``overwrite``).
        batch_size: frames per encoder call.
        device: where the encoder runs (``"auto"`` allowed).
        dtype: ``float16`` (half the bytes; relative error ~5e-4) or ``float32``.
        scenes: only these scenes (default: all complete scenes).
        overwrite: delete ``out`` first.
        progress: receives one line per scene.

    Returns:
        ``{"out", "scenes": {name: n_frames}, "skipped": [names already complete], "frames",
        "seconds"}``.
    """
    import zarr

    from ogmkit.store import SceneReader, open_store

    from .training.device import resolve_device

    if dtype not in ("float16", "float32"):
        raise ValueError(f"dtype must be float16 or float32, got {dtype!r}")
    if batch_size < 1:
        raise ValueError("batch_size must be >= 1")
    dev = resolve_device(device)
    model, ckpt = load_vaegan(model, dev)
    src_path = Path(data).resolve()
    src = open_store(src_path)
    names = _source_scenes(src_path, scenes)
    out = Path(out)
    attrs = {
        "schema": LATENT_SCHEMA, "schema_version": LATENT_SCHEMA_VERSION,
        "checkpoint": str(Path(ckpt).resolve()) if not ckpt.startswith("registry:") else ckpt,
        "checkpoint_model": model.registry_name, "checkpoint_config": config_to_dict(model.config),
        "checkpoint_weights": getattr(model, "weights_used", "init"), "source_store": str(src_path),
        "source_schema_version": src.attrs.get("schema_version"), "grid": src.attrs.get("grid"),
        "latent_shape": list(model.latent_shape), "dtype": dtype, "created_by": "lopr encode",
        "arrays": {"mu": list(_DIMS), "logvar": list(_DIMS), "timestamp": ["time"]},
    }
    _check_out(out, src_path)
    if overwrite and out.exists():
        shutil.rmtree(out)
    if (out / "zarr.json").exists():
        root = zarr.open_group(str(out), mode="r+")
        old = dict(root.attrs)
        for k in ("schema", "checkpoint", "checkpoint_weights", "source_store", "dtype", "checkpoint_config"):
            if old.get(k) != attrs[k]:
                raise ValueError(f"{out} already holds latents with {k}={old.get(k)!r} (now {attrs[k]!r}); "
                                 "use --overwrite or another --out")
        created = False
    else:
        root = zarr.open_group(str(out), mode="w")
        root.attrs.update(attrs)
        root.require_group("scenes")
        created = True
    scenes_dir = out / "scenes"
    scenes_dir.mkdir(parents=True, exist_ok=True)
    for child in scenes_dir.iterdir():      # leftovers of an interrupted run
        if child.name.startswith(PARTIAL_PREFIX):
            shutil.rmtree(child)

    t0 = time.perf_counter()
    done, skipped = {}, []
    try:
        for name in names:
            reader = SceneReader(src, name, checked=True)
            if _scene_done(scenes_dir / name, reader.n_frames):
                skipped.append(name)
            else:
                _encode_scene(model, reader, scenes_dir, dtype, batch_size, dev)
                if progress is not None:
                    progress(f"{name}: {reader.n_frames} frames")
            done[name] = reader.n_frames
    finally:
        for child in scenes_dir.iterdir():      # never leave a half-written scene behind
            if child.name.startswith(PARTIAL_PREFIX):
                shutil.rmtree(child)
        if created and not done:                # nothing encoded: no latent store either
            shutil.rmtree(out, ignore_errors=True)
    return {"out": str(out), "scenes": done, "skipped": skipped, "frames": int(sum(done.values())),
            "seconds": time.perf_counter() - t0}


def _check_out(out: Path, src_path: Path) -> None:
    """``out`` may be new, empty or a latent store; never the source, a file or other data."""
    if not out.exists():
        return
    if out.resolve() == src_path:
        raise ValueError(f"--out {out} is the source store; write the latents elsewhere")
    if not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a latent store")
    leftovers = [p for p in out.rglob("*") if p.is_file() and PARTIAL_PREFIX not in p.as_posix()]
    if leftovers:                       # more than an interrupted run's half-written scenes
        from .data.latent_store import read_latent_root

        read_latent_root(out)           # raises, naming the file, when it is not a latent store


def _scene_done(final: Path, n: int) -> bool:
    """A latent scene complete with ``n`` frames and intact files (else it is removed, to redo)."""
    import zarr

    from ogmkit.integrity import manifest_faults

    if not (final / "zarr.json").exists():
        return False
    g = zarr.open_group(str(final), mode="r")
    if g.attrs.get("complete") and g.attrs.get("n_frames") == n and not manifest_faults(final):
        return True
    shutil.rmtree(final)
    return False


def _encode_scene(model, reader, scenes_dir: Path, dtype: str, batch_size: int, dev) -> None:
    """Encode one source scene under a partial name (every chunk, checksummed, in a manifest), then
    rename it into place."""
    import zarr

    from ogmkit.integrity import write_manifest, zstd_with_checksum
    from ogmkit.schema import FRAMES_PER_CHUNK

    name, n = reader.name, reader.n_frames
    c, h, w = model.latent_shape
    partial, final = scenes_dir / f"{PARTIAL_PREFIX}{name}", scenes_dir / name
    g = zarr.open_group(str(partial), mode="w")
    chunk = min(FRAMES_PER_CHUNK, max(n, 1))
    opts = dict(compressors=zstd_with_checksum(), config={"write_empty_chunks": True})
    arrays = {key: g.create_array(key, shape=(n, c, h, w), chunks=(chunk, c, h, w), dtype=dtype,
                                  dimension_names=_DIMS, fill_value=0, **opts) for key in ("mu", "logvar")}
    ts = g.create_array("timestamp", shape=(n,), chunks=(chunk,), dtype="int64", dimension_names=("time",),
                        fill_value=0, **opts)
    if n:
        ts[:] = np.asarray(reader.group["timestamp"][:], np.int64)
    src_chunk = int(reader.group["ogm"].chunks[0])
    for a in range(0, n, src_chunk):                      # chunk-aligned reads of the source
        b = min(a + src_chunk, n)
        mu, lv = _encode_frames(model, reader.ogm(slice(a, b)), batch_size, dev)
        arrays["mu"][a:b] = mu.astype(dtype)
        arrays["logvar"][a:b] = lv.astype(dtype)
    g.attrs.update({"n_frames": n, "rate_hz": reader.attrs.get("rate_hz"), "source_scene": name, "complete": False})
    write_manifest(partial)
    g.attrs["complete"] = True
    os.replace(partial, final)
