"""Latents of a whole store, and the reconstruction quality of a VAE-GAN.

:func:`encode_store` runs a trained VAE-GAN's encoder over every frame of an L-OGM store and writes
the posterior parameters to a *latent store* aligned frame by frame with the source, so that
predictors train in the latent space without running the encoder::

    /                        attrs: schema "lopr_models.latents", schema_version, checkpoint,
                                    checkpoint_model, checkpoint_config, source_store,
                                    source_schema_version, grid, latent_shape, dtype, created_by
    /scenes/<scene name>/    attrs: n_frames, rate_hz, source_scene, complete
        mu        (time, channel, h, w)   float16 / float32   posterior mean
        logvar    (time, channel, h, w)   float16 / float32   posterior log-variance
        timestamp (time,)                 int64               copied from the source (microseconds)

Frame ``t`` of ``scenes/<name>/mu`` is the encoding of frame ``t`` of the source scene ``<name>``
(every store frame, at the store's rate). Scenes are written atomically like :mod:`ogmkit.store`
does (under ``scenes/.partial-<name>``, renamed when complete); a scene already complete with the
right frame count is skipped, so an interrupted ``lopr encode`` resumes. With the KL term off
(variants ``recon`` and ``recon_adv``) ``logvar`` is untrained and meaningless.

:func:`reconstruction_is` measures how much the latent space loses: the Image Similarity between
frames and their reconstructions from ``mu``, next to the fixed-frame IS of the same frames (frame
``t`` against frame ``t - k`` at 10 Hz) for reference.
"""
from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from . import registry as R

__all__ = ["LATENT_SCHEMA", "LATENT_SCHEMA_VERSION", "encode_store", "open_latents", "reconstruction_is",
           "load_vaegan"]

LATENT_SCHEMA = "lopr_models.latents"
LATENT_SCHEMA_VERSION = 1
PARTIAL_PREFIX = ".partial-"
_DIMS = ("time", "channel", "h", "w")


def load_vaegan(checkpoint: str | os.PathLike, device: Any = "cpu"):
    """A VAE-GAN from a checkpoint directory or a run directory (its latest checkpoint), in eval mode.
    Returns ``(model, checkpoint_path)``."""
    from .models import vaegan as _v  # noqa: F401  (registers "vaegan")
    from .train import RunDir

    path = RunDir.resolve_checkpoint(checkpoint)
    meta = R.read_checkpoint_config(path)
    if meta.get("model") != "vaegan":
        raise ValueError(f"{path} holds a {meta.get('model')!r} model, not a VAE-GAN")
    return R.load_checkpoint(path, device=device), path


def _source_scenes(path: Path, scenes: Sequence[str] | None) -> list[str]:
    from ogmkit.store import complete_scenes

    have = complete_scenes(path)
    if scenes is None:
        if not have:
            from ogmkit.store import StoreLock

            writer = StoreLock.holder(path)
            raise ValueError(f"{path} has no complete scene to encode"
                             + (f": a build is still writing it ({writer}); encode when it is done"
                                if writer else " (build it with `ogmkit build`)"))
        return have
    missing = [s for s in scenes if s not in have]
    if missing:
        raise KeyError(f"scenes not in {path}: {', '.join(missing)} (scenes: {', '.join(have) or 'none'})")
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


def encode_store(checkpoint: str | os.PathLike, data: str | os.PathLike, out: str | os.PathLike, *,
                 batch_size: int = 64, device: Any = "cpu", dtype: str = "float16",
                 scenes: Sequence[str] | None = None, overwrite: bool = False,
                 progress: Callable[[str], None] | None = None) -> dict:
    """Encode every frame of the store ``data`` to ``out`` (a latent store, see the module docstring).

    Args:
        checkpoint: a VAE-GAN checkpoint directory, or a run directory (latest checkpoint).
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

    from ogmkit.schema import FRAMES_PER_CHUNK
    from ogmkit.store import SceneReader, open_store

    from .train import resolve_device

    if dtype not in ("float16", "float32"):
        raise ValueError(f"dtype must be float16 or float32, got {dtype!r}")
    if batch_size < 1:
        raise ValueError("batch_size must be >= 1")
    dev = resolve_device(device)
    model, ckpt = load_vaegan(checkpoint, dev)
    src_path = Path(data).resolve()
    src = open_store(src_path)
    names = _source_scenes(src_path, scenes)
    out = Path(out)
    meta = R.read_checkpoint_config(ckpt)
    attrs = {
        "schema": LATENT_SCHEMA, "schema_version": LATENT_SCHEMA_VERSION,
        "checkpoint": str(Path(ckpt).resolve()), "checkpoint_model": meta["model"],
        "checkpoint_config": meta["config"], "source_store": str(src_path),
        "source_schema_version": src.attrs.get("schema_version"), "grid": src.attrs.get("grid"),
        "latent_shape": list(model.latent_shape), "dtype": dtype, "created_by": "lopr encode",
        "arrays": {"mu": list(_DIMS), "logvar": list(_DIMS), "timestamp": ["time"]},
    }
    if overwrite and out.exists():
        shutil.rmtree(out)
    if (out / "zarr.json").exists():
        root = zarr.open_group(str(out), mode="r+")
        old = dict(root.attrs)
        for k in ("schema", "checkpoint", "source_store", "dtype", "checkpoint_config"):
            if old.get(k) != attrs[k]:
                raise ValueError(f"{out} already holds latents with {k}={old.get(k)!r} (now {attrs[k]!r}); "
                                 "use --overwrite or another --out")
    else:
        root = zarr.open_group(str(out), mode="w")
        root.attrs.update(attrs)
        root.require_group("scenes")
    scenes_dir = out / "scenes"
    scenes_dir.mkdir(parents=True, exist_ok=True)
    for child in scenes_dir.iterdir():      # leftovers of an interrupted run
        if child.name.startswith(PARTIAL_PREFIX):
            shutil.rmtree(child)

    t0 = time.perf_counter()
    done, skipped = {}, []
    c, h, w = model.latent_shape
    for name in names:
        reader = SceneReader(src, name)
        n = reader.n_frames
        final = scenes_dir / name
        if (final / "zarr.json").exists():
            g = zarr.open_group(str(final), mode="r")
            if g.attrs.get("complete") and g.attrs.get("n_frames") == n:
                skipped.append(name)
                done[name] = n
                continue
            shutil.rmtree(final)
        partial = scenes_dir / f"{PARTIAL_PREFIX}{name}"
        g = zarr.open_group(str(partial), mode="w")
        chunk = min(FRAMES_PER_CHUNK, max(n, 1))
        arrays = {}
        for key in ("mu", "logvar"):
            arrays[key] = g.create_array(key, shape=(n, c, h, w), chunks=(chunk, c, h, w), dtype=dtype,
                                         dimension_names=_DIMS, fill_value=0)
        ts = g.create_array("timestamp", shape=(n,), chunks=(chunk,), dtype="int64",
                            dimension_names=("time",), fill_value=0)
        if n:
            ts[:] = np.asarray(reader.group["timestamp"][:], np.int64)
        src_chunk = int(reader.group["ogm"].chunks[0])
        for a in range(0, n, src_chunk):                      # chunk-aligned reads of the source
            b = min(a + src_chunk, n)
            mu, lv = _encode_frames(model, reader.ogm(slice(a, b)), batch_size, dev)
            arrays["mu"][a:b] = mu.astype(dtype)
            arrays["logvar"][a:b] = lv.astype(dtype)
        g.attrs.update({"n_frames": n, "rate_hz": reader.attrs.get("rate_hz"), "source_scene": name,
                        "complete": True})
        os.replace(partial, final)
        done[name] = n
        if progress is not None:
            progress(f"{name}: {n} frames")
    return {"out": str(out), "scenes": done, "skipped": skipped, "frames": int(sum(done.values())),
            "seconds": time.perf_counter() - t0}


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


def _sem(v: np.ndarray) -> float:
    return float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else float("nan")


def reconstruction_is(model, store, scenes: Sequence[str] | None = None, max_frames: int | None = None, *,
                      rate_hz: float = 10.0, k: int = 1, batch_size: int = 32, device: Any = None) -> dict:
    """Image Similarity of frames against their VAE-GAN reconstructions (decoded from ``mu``), and
    the fixed-frame IS of the same frames for reference.

    Frames are taken at ``rate_hz`` (every ``round(scene rate / rate_hz)``-th store frame, 2 on
    20 Hz nuScenes stores), starting at the ``k``-th such frame, so that each frame ``t`` has the
    frame ``t - k`` (at ``rate_hz``) that the fixed-frame baseline would predict for it.
    ``max_frames`` keeps that many, evenly spaced over all candidates (deterministic).

    Args:
        model: a VAE-GAN, or a checkpoint / run directory.
        store: a store path or an opened store root.
        scenes: scene names (default: all complete scenes).
        device: where to run the model (default: the model's device; a checkpoint loads on the CPU).

    Returns:
        ``{"is_recon", "is_recon_sem", "is_fixed_frame", "is_fixed_frame_sem", "mse_recon",
        "n_frames", "scenes", "rate_hz", "k"}`` (means and standard errors over frames; IS: lower is
        better).
    """
    from ogmkit.store import SceneReader, complete_scenes, open_store

    from .metrics import image_similarity

    if isinstance(model, (str, os.PathLike)):
        from .train import resolve_device
        model, _ = load_vaegan(model, resolve_device(device or "cpu"))
    elif device is not None:
        model = model.to(device)
    dev = model.device
    was_training = model.training
    model.eval()
    if isinstance(store, (str, os.PathLike)):
        root = open_store(store)
        names = list(scenes) if scenes is not None else complete_scenes(store)
    else:
        root = store
        names = list(scenes) if scenes is not None else sorted(root["scenes"].group_keys())
    candidates = []
    for name in names:
        r = SceneReader(root, name)
        stride = max(1, int(round(float(r.attrs.get("rate_hz", rate_hz)) / rate_hz)))
        for t in range(k * stride, r.n_frames, stride):
            candidates.append((name, t, t - k * stride))
    if not candidates:
        raise ValueError("no frame has a predecessor at the requested rate (scenes too short)")
    if max_frames is not None and max_frames < len(candidates):
        pick = np.unique(np.linspace(0, len(candidates) - 1, int(max_frames)).round().astype(int))
        candidates = [candidates[i] for i in pick]
    is_rec, is_fix, mse = [], [], []
    try:
        by_scene: dict[str, list] = {}
        for c in candidates:
            by_scene.setdefault(c[0], []).append(c)
        for name, items in by_scene.items():
            r = SceneReader(root, name)
            frames = r.ogm()                       # the whole scene (a few MB), read once
            tgt = frames[[t for _, t, _ in items]]
            prev = frames[[p for _, _, p in items]]
            recs = []
            with torch.inference_mode():
                for i in range(0, len(tgt), batch_size):
                    x = torch.from_numpy(tgt[i:i + batch_size]).to(dev)[:, None]
                    recs.append(model.decode(model.encode(x)[0])[:, 0].float().cpu().numpy())
            rec = np.concatenate(recs)
            is_rec.append(image_similarity(rec, tgt))
            is_fix.append(image_similarity(prev, tgt))
            mse.append(((rec - tgt) ** 2).mean(axis=(1, 2)))
    finally:
        model.train(was_training)
    is_rec, is_fix, mse = np.concatenate(is_rec), np.concatenate(is_fix), np.concatenate(mse)
    return {"is_recon": float(is_rec.mean()), "is_recon_sem": _sem(is_rec),
            "is_fixed_frame": float(is_fix.mean()), "is_fixed_frame_sem": _sem(is_fix),
            "mse_recon": float(mse.mean()), "n_frames": int(len(is_rec)), "scenes": sorted(by_scene),
            "rate_hz": rate_hz, "k": k}
