"""Evaluation harness: registered models (or checkpoints) on a store's split, in the layout of Table 2
of the LOPR paper (Lange et al.).

For every horizon (5 -> 15 and 5 -> 30 frames at 10 Hz by default) and every window of the split
(:class:`lopr_models.data.OGMSequenceDataset`, no augmentation), each model predicts ``K`` samples
(``samples``, default 10; deterministic models, ``model.is_stochastic == False``, give 1). Per
sequence:

* IS (Image Similarity, lower is better) of every sample and frame; the best sample is the one
  with the lowest mean IS over the horizon (:func:`lopr_models.metrics.best_of_k`), and the
  sequence's IS is that sample's mean over the horizon;
* MSE and SSIM of the chosen sample, averaged over the horizon; F1 of occupied cells (p >= 0.85)
  of the chosen sample, with the counts pooled over the horizon (sequences without any occupied
  cell in prediction and truth are left out of the F1 mean).

Each figure is reported as mean +- standard error over the sequences (:func:`metrics.summarize`).

Speed and memory: one prediction of ``speed_horizon`` (15) frames, one sample, batch 1, on a real
observed window, after ``warmup`` runs. Hz = 1 / median wall time of ``speed_runs`` runs
(``time.perf_counter``; CUDA synchronised), after a warm-up of at least 2 runs and 1 s. Memory, in MiB (2^20 bytes):

* CUDA: ``torch.cuda.max_memory_allocated`` during one prediction after
  ``reset_peak_memory_stats`` (weights, input, activations and output: everything allocated by
  torch's caching allocator);
* CPU: the bytes of the model's parameters and buffers and of the input, plus the peak growth of
  the process's resident set size during one prediction: the kernel's high-water mark ``VmHWM``,
  reset through ``/proc/self/clear_refs`` just before the call, minus ``VmRSS`` then, with glibc
  told to serve blocks of 64 KiB and more by fresh ``mmap`` for the call so that tensors are new
  pages, not reused heap (Linux only; NaN elsewhere). Linux updates RSS counters lazily, so the
  figure is good to about 0.25 MB per thread; smaller allocations served from the heap are missed.

Models that take conditioning declare it with an attribute ``conditioning_keys`` (a subset of
``camera``, ``map``, ``trajectory``, ``pose``, ``location``); the harness then loads those
modalities and passes them in ``conditioning`` (batched as the dataset returns them; ``map`` holds
all observed and future frames).
"""
from __future__ import annotations

import csv
import json
import math
import os
import re
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from . import metrics as M
from .data import NoWindowsError, OGMSequenceDataset

__all__ = ["HorizonMetrics", "ModelResult", "load_model", "measure_speed", "evaluate", "paired_difference",
           "write_results",
           "format_table", "CONDITIONING_KEYS", "measure_memory"]

CONDITIONING_KEYS = ("camera", "map", "trajectory", "pose", "location")


@dataclass
class HorizonMetrics:
    horizon: int
    observed: int
    n_sequences: int = 0
    samples: int = 0
    is_mean: float = math.nan
    is_sem: float = math.nan
    mse_mean: float = math.nan
    mse_sem: float = math.nan
    ssim_mean: float = math.nan
    ssim_sem: float = math.nan
    f1_mean: float = math.nan
    f1_sem: float = math.nan
    n_f1: int = 0
    is_curve_mean: list = field(default_factory=list)   #: per future frame, over sequences
    is_curve_sem: list = field(default_factory=list)
    #: best-of-K IS of each window (mean over its future frames), in window order: the same windows
    #: for every model of one ``evaluate`` call, so two models can be compared window by window
    #: (:func:`paired_difference`).
    is_per_sequence: list = field(default_factory=list)
    note: str = ""                                       #: why the horizon has no result

    @property
    def label(self) -> str:
        return f"{self.observed}→{self.horizon}"

    @property
    def key(self) -> str:
        return f"{self.observed}_{self.horizon}"


@dataclass
class ModelResult:
    name: str
    source: str                      #: "registry" or the checkpoint directory
    stochastic: bool
    samples: int                     #: K used
    horizons: dict = field(default_factory=dict)  #: horizon -> HorizonMetrics
    hz: float = math.nan
    seconds_per_prediction: float = math.nan
    memory_mb: float = math.nan
    memory_kind: str = ""
    device: str = "cpu"
    gifs: list = field(default_factory=list)
    is_recon: float = math.nan       #: reconstruction IS of the model's latent space (VAE-GAN), if it has one
    is_recon_sem: float = math.nan


# --------------------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------------------

def load_model(spec: str, device: str = "cpu"):
    """``(label, source, model)`` from a registry name (default config) or a checkpoint directory."""
    from .registry import CONFIG_FILE, UnknownModelError, create_model, list_models, load_checkpoint, \
        read_checkpoint_config

    p = Path(spec)
    if p.is_dir() and (p / CONFIG_FILE).is_file():
        meta = read_checkpoint_config(p)
        return f"{meta['model']}:{p.name}", str(p), load_checkpoint(p, device=device)
    try:
        model = create_model(spec, device=device)
    except UnknownModelError:
        raise UnknownModelError(f"unknown model {spec!r}: neither a registered model "
                                f"({', '.join(list_models()) or 'none'}) nor a checkpoint directory "
                                f"(with {CONFIG_FILE})") from None
    return spec, "registry", model.eval()


# --------------------------------------------------------------------------------------------------
# Speed and memory
# --------------------------------------------------------------------------------------------------

def _status_bytes(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _libc():
    import ctypes
    import ctypes.util
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def _cpu_peak_growth(fn: Callable[[], Any]) -> int | None:
    """Peak growth of the resident set size (bytes) while ``fn`` runs, from the kernel's high-water
    mark (``/proc/self/clear_refs`` = 5 resets VmHWM, Linux >= 4.0). During the call glibc is told to
    serve blocks >= 64 KiB by fresh ``mmap`` (``mallopt(M_MMAP_THRESHOLD)``) after ``malloc_trim``, so
    that tensors show as new resident pages rather than reused heap; afterwards the threshold goes
    back to glibc's 128 KiB default. Linux counts RSS per thread lazily (up to 64 pages, 256 KiB, of
    error per thread). None where this is not available."""
    libc = _libc()
    try:
        if libc is not None:
            libc.mallopt(-3, 1 << 16)          # M_MMAP_THRESHOLD
            libc.malloc_trim(0)
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        base = _status_bytes("VmRSS:")
        out = fn()
        peak = _status_bytes("VmHWM:")
        del out
    except OSError:
        return None
    finally:
        if libc is not None:
            libc.mallopt(-3, 128 * 1024)
    if base is None or peak is None:
        return None
    return max(0, peak - base)


def _prepare(model, observed: torch.Tensor):
    device = torch.device(model.device) if hasattr(model, "device") else observed.device
    x = observed.to(device)
    cuda = device.type == "cuda"
    g = torch.Generator(device=device).manual_seed(0)
    return device, x, cuda, g


def measure_speed(model, observed: torch.Tensor, horizon: int = 15, runs: int = 10, warmup: int = 2,
                  warmup_s: float = 1.0) -> dict:
    """Hz of one ``horizon``-frame, one-sample prediction of ``observed`` (1, T_O, H, W) on the model's
    device: 1 / median of ``runs`` timed runs after a warm-up of at least ``warmup`` runs *and*
    ``warmup_s`` seconds (on a loaded CPU torch's thread pool needs a moment to settle: the first
    dozen calls of a sub-millisecond model can take 50 ms each). Returns dict(hz, seconds, runs,
    warmup_runs)."""
    device, x, cuda, g = _prepare(model, observed)
    with torch.inference_mode():
        n_warm, t0 = 0, time.perf_counter()
        while n_warm < max(0, warmup) or (time.perf_counter() - t0 < warmup_s and n_warm < 100_000):
            model.predict(x, horizon, 1, generator=g)
            if cuda:
                torch.cuda.synchronize(device)
            n_warm += 1
        times = []
        for _ in range(max(1, runs)):
            t0 = time.perf_counter()
            model.predict(x, horizon, 1, generator=g)
            if cuda:
                torch.cuda.synchronize(device)
            times.append(time.perf_counter() - t0)
    sec = statistics.median(times)
    return dict(hz=1.0 / sec if sec > 0 else math.inf, seconds=sec, runs=len(times), warmup_runs=n_warm)


def measure_memory(model, observed: torch.Tensor, horizon: int = 15, warmup: int = 1) -> dict:
    """Peak memory (MiB) of one ``horizon``-frame, one-sample prediction at batch 1, after warm-up;
    see the module docstring. Returns dict(memory_mb, memory_kind)."""
    device, x, cuda, g = _prepare(model, observed)
    with torch.inference_mode():
        for _ in range(max(0, warmup)):
            model.predict(x, horizon, 1, generator=g)
        if cuda:
            torch.cuda.synchronize(device)
            torch.cuda.reset_peak_memory_stats(device)
            out = model.predict(x, horizon, 1, generator=g)
            torch.cuda.synchronize(device)
            mem = torch.cuda.max_memory_allocated(device)
            del out
            return dict(memory_mb=mem / 2**20,
                        memory_kind="torch.cuda.max_memory_allocated (weights, input, activations, output)")
        static = sum(t.numel() * t.element_size() for t in list(model.parameters()) + list(model.buffers()))
        static += x.numel() * x.element_size()
        growth = _cpu_peak_growth(lambda: model.predict(x, horizon, 1, generator=g))
        if growth is None:
            return dict(memory_mb=math.nan, memory_kind="not measurable here (needs Linux /proc/self/clear_refs)")
        return dict(memory_mb=(static + growth) / 2**20,
                    memory_kind="parameters + buffers + input + peak growth of the resident set size during "
                                "one prediction (kernel high-water mark, CPU)")


# --------------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------------

class _Acc:
    def __init__(self):
        self.is_seq, self.is_frames, self.mse, self.ssim, self.f1 = [], [], [], [], []


def _summary(values: list) -> tuple[float, float]:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan
    return M.summarize(v)


def paired_difference(a: HorizonMetrics, b: HorizonMetrics) -> dict:
    """IS of ``a`` minus IS of ``b`` window by window (both from one :func:`evaluate` call, so the
    same windows in the same order): ``mean``, ``sem`` (standard error of the mean difference),
    ``wins`` (windows where ``a`` is lower, i.e. better) and ``n``. Negative ``mean``: ``a`` is better."""
    x, y = np.asarray(a.is_per_sequence, np.float64), np.asarray(b.is_per_sequence, np.float64)
    if x.shape != y.shape or x.size == 0:
        raise ValueError(f"need per-window IS of the same windows, got {x.size} and {y.size} values")
    d = x - y
    mean, sem = M.summarize(d)
    return {"mean": float(mean), "sem": float(sem), "wins": int((d < 0).sum()), "n": int(d.size)}


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", s)


def _batches(ds, indices: np.ndarray, batch_size: int, workers: int):
    from torch.utils.data import DataLoader, Subset
    return DataLoader(Subset(ds, indices.tolist()), batch_size=batch_size, shuffle=False, num_workers=workers)


def evaluate(store: str | os.PathLike, split: str | None, models: Sequence[Any], horizons: Sequence[int] = (15, 30),
             observed: int = 5, samples: int = 10, rate_hz: float | None = 10.0, window_step: int | None = None,
             max_sequences: int | None = None, batch_size: int = 4, device: str = "cpu",
             split_kind: str = "auto", seed: int = 0, gifs: int = 0, out: str | os.PathLike | None = None,
             speed_runs: int = 10, speed_horizon: int = 15, workers: int = 0,
             progress: Callable[[str], None] | None = None, recon_frames: int | None = 200) -> list[ModelResult]:
    """Evaluate ``models`` (registry names, checkpoint directories, or ``(label, model)`` pairs) on
    ``split`` of ``store``. Returns one :class:`ModelResult` per model; a horizon for which no window
    fits has ``n_sequences == 0`` and a ``note``. GIFs (``gifs`` per model and horizon) go to
    ``out/gifs`` through :func:`ogmkit.viz.render_forecast`."""
    say = progress or (lambda _msg: None)
    if isinstance(samples, bool) or samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples!r}")
    loaded = []
    for m in models:
        if isinstance(m, str):
            loaded.append(load_model(m, device))
        else:
            label, model = m
            loaded.append((label, "given", model.to(device).eval()))
    if not loaded:
        raise ValueError("no model to evaluate")
    want = set()
    for _, _, model in loaded:
        keys = set(getattr(model, "conditioning_keys", ()) or ())
        bad = keys - set(CONDITIONING_KEYS)
        if bad:
            raise ValueError(f"{type(model).__name__}.conditioning_keys has unknown keys {sorted(bad)}")
        want |= keys
    results = [ModelResult(name=label, source=src, stochastic=bool(getattr(model, "is_stochastic", False)),
                           samples=samples if getattr(model, "is_stochastic", False) else 1, device=str(device))
               for label, src, model in loaded]
    gif_dir = Path(out) / "gifs" if (out is not None and gifs > 0) else None
    speed_input = None
    grid = None
    for h in horizons:
        try:
            ds = OGMSequenceDataset(store, split=split, split_kind=split_kind, observed=observed, future=int(h),
                                    rate_hz=rate_hz, window_step=window_step, cameras="camera" in want,
                                    maps="map" in want, trajectory=bool({"trajectory", "pose"} & want),
                                    location="location" in want, augment=False)
        except NoWindowsError as e:
            say(f"{observed}->{h}: skipped: {e}")
            for r in results:
                r.horizons[int(h)] = HorizonMetrics(int(h), observed, note=str(e))
            continue
        grid = ds.grid
        n = len(ds)
        idx = np.arange(n)
        if max_sequences is not None and max_sequences < n:
            idx = np.unique(np.linspace(0, n - 1, max(1, int(max_sequences))).round().astype(np.int64))
        gif_at = set(np.unique(np.linspace(0, len(idx) - 1, min(gifs, len(idx))).round().astype(int)).tolist()) \
            if gif_dir is not None else set()
        say(f"{observed}->{h}: {len(idx)} of {n} windows from {len(ds.scene_info)} scenes")
        accs = [_Acc() for _ in loaded]
        pos = 0
        gens = [torch.Generator(device=device).manual_seed(seed) for _ in loaded]
        for batch in _batches(ds, idx, batch_size, workers):
            ogm = batch["ogm"]
            obs, target = ogm[:, :observed], ogm[:, observed:].numpy()
            if speed_input is None:
                speed_input = obs[:1].clone()
            B = obs.shape[0]
            for mi, (label, _, model) in enumerate(loaded):
                keys = set(getattr(model, "conditioning_keys", ()) or ())
                cond = {k: (batch[k].to(device) if isinstance(batch[k], torch.Tensor) else batch[k])
                        for k in keys if k in batch}
                K = results[mi].samples
                with torch.inference_mode():
                    pred = model.predict(obs.to(device), int(h), K, conditioning=cond, generator=gens[mi])
                pred = pred.float().cpu().numpy()
                is_v = M.image_similarity(pred, target[:, None], num_threads=max(1, torch.get_num_threads()))
                best, choice = M.best_of_k(is_v)
                chosen = pred[np.arange(B), choice]
                a = accs[mi]
                a.is_seq += best.mean(axis=1).tolist()
                a.is_frames.append(best)
                a.mse += np.asarray(M.mse(chosen, target)).mean(axis=1).tolist()
                a.ssim += np.asarray(M.ssim(chosen, target)).mean(axis=1).tolist()
                tp, fp, fn = (c.sum(axis=1) for c in M.occupied_confusion(chosen, target))
                den = 2 * tp + fp + fn
                a.f1 += np.where(den > 0, 2 * tp / np.maximum(den, 1), np.nan).tolist()
                for b in range(B):
                    if pos + b in gif_at:
                        order = [int(choice[b])] + [k for k in range(K) if k != int(choice[b])][:2]
                        f = gif_dir / f"{_safe(label)}_{observed}-{h}_{_safe(batch['scene'][b])}_" \
                                      f"{int(batch['start'][b]):05d}.gif"
                        f.parent.mkdir(parents=True, exist_ok=True)
                        from ogmkit.viz import render_forecast
                        render_forecast(obs[b].numpy(), target[b], pred[b, order], grid, f,
                                        is_values=is_v[b, order],
                                        title=f"{label} {batch['scene'][b]} @{int(batch['start'][b])} "
                                              f"IS {best[b].mean():.2f}")
                        results[mi].gifs.append(str(f))
            pos += B
        for mi, r in enumerate(results):
            a = accs[mi]
            hm = HorizonMetrics(int(h), observed, n_sequences=len(a.is_seq), samples=r.samples)
            hm.is_mean, hm.is_sem = _summary(a.is_seq)
            hm.is_per_sequence = [float(v) for v in a.is_seq]
            hm.mse_mean, hm.mse_sem = _summary(a.mse)
            hm.ssim_mean, hm.ssim_sem = _summary(a.ssim)
            hm.f1_mean, hm.f1_sem = _summary(a.f1)
            hm.n_f1 = int(np.isfinite(a.f1).sum())
            if a.is_frames:
                cm, cs = M.summarize(np.concatenate(a.is_frames), axis=0)
                hm.is_curve_mean, hm.is_curve_sem = np.atleast_1d(cm).tolist(), np.atleast_1d(cs).tolist()
            r.horizons[int(h)] = hm
            say(f"  {r.name}: IS {observed}->{h} {hm.is_mean:.3f} ± {hm.is_sem:.3f} over {hm.n_sequences}")
    if speed_input is None:
        # No window at any horizon: time on a blank observation of the store's grid.
        from ogmkit.grid import GridSpec
        from ogmkit.store import open_store
        H, W = GridSpec.from_attr(open_store(store).attrs["grid"]).shape
        speed_input = torch.full((1, observed, H, W), 0.5)
    # Reconstruction IS of each model's latent space: the VAE-GAN itself, or the one a LOPR model decodes with.
    recon_scenes = sorted({name for (_, name) in ds.scene_info}) if "ds" in locals() else None
    for (label, _, model), r in zip(loaded, results):
        vae = model if hasattr(model, "encode") and hasattr(model, "decode") else getattr(model, "vaegan", None)
        if isinstance(vae, torch.nn.Module):
            from .encode import reconstruction_is
            rec = reconstruction_is(vae, store, scenes=recon_scenes, max_frames=recon_frames)
            r.is_recon, r.is_recon_sem = float(rec["is_recon"]), float(rec["is_recon_sem"])
            say(f"  {label}: IS_recon {r.is_recon:.3f} ± {r.is_recon_sem:.3f} over {rec['n_frames']} frames")
    # All timings first, then all memory figures (the memory probe changes glibc's mmap threshold).
    for (label, _, model), r in zip(loaded, results):
        s = measure_speed(model, speed_input, horizon=speed_horizon, runs=speed_runs)
        r.hz, r.seconds_per_prediction = s["hz"], s["seconds"]
    for (label, _, model), r in zip(loaded, results):
        s = measure_memory(model, speed_input, horizon=speed_horizon)
        r.memory_mb, r.memory_kind = s["memory_mb"], s["memory_kind"]
        say(f"  {label}: {r.hz:.1f} Hz, {r.memory_mb:.1f} MB")
    return results


# --------------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------------

def _pm(mean: float, sem: float, digits: int = 3) -> str:
    if not math.isfinite(mean):
        return "n/a"
    s = f"{mean:.{digits}f}"
    return s + (f" ± {sem:.{digits}f}" if math.isfinite(sem) else " ± n/a")


def format_table(results: Sequence[ModelResult], horizons: Sequence[int], observed: int = 5) -> tuple[str, list[str]]:
    """The Markdown table (Table 2 layout) and its footnotes."""
    horizons = [int(h) for h in horizons]
    first = horizons[0]
    notes: list[str] = []
    note_mark: dict[int, str] = {}
    for h in horizons:
        hm = results[0].horizons.get(h)
        if hm is not None and hm.n_sequences == 0:
            note_mark[h] = f"({chr(ord('a') + len(note_mark))})"
            notes.append(f"{note_mark[h]} {observed}→{h}: {hm.note or 'no sequence'}")
    head = ["Model", "K"] + [f"IS {observed}→{h}" for h in horizons] + ["IS_recon", "Hz", "Memory (MB)"] + \
        [f"MSE {observed}→{first}", f"SSIM {observed}→{first}", f"F1 {observed}→{first}"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in results:
        cells = [r.name, str(r.samples)]
        for h in horizons:
            hm = r.horizons.get(h)
            cells.append(f"n/a {note_mark[h]}" if h in note_mark else _pm(hm.is_mean, hm.is_sem, 2))
        cells += [_pm(r.is_recon, r.is_recon_sem, 2) if math.isfinite(r.is_recon) else "—",
                  f"{r.hz:.1f}" if math.isfinite(r.hz) else "n/a",
                  f"{r.memory_mb:.1f}" if math.isfinite(r.memory_mb) else "n/a"]
        hm = r.horizons.get(first)
        if first in note_mark:
            cells += [f"n/a {note_mark[first]}"] * 3
        else:
            cells += [_pm(hm.mse_mean, hm.mse_sem, 4), _pm(hm.ssim_mean, hm.ssim_sem, 3),
                      _pm(hm.f1_mean, hm.f1_sem, 3)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines), notes


def write_results(results: Sequence[ModelResult], out: str | os.PathLike, horizons: Sequence[int],
                  meta: dict | None = None) -> dict:
    """Write ``results.md``, ``results.csv`` and ``results.json`` under ``out``; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(meta or {})
    observed = int(meta.get("observed", 5))
    horizons = [int(h) for h in horizons]
    table, notes = format_table(results, horizons, observed)
    r0 = results[0]
    seq = "; ".join(f"{observed}→{h}: {r0.horizons[h].n_sequences}" for h in horizons if h in r0.horizons)
    md = [
        f"# L-OGM forecasting results",
        "",
        f"Store `{meta.get('store', '?')}`, split `{meta.get('split', 'all')}`, {observed} observed frames at "
        f"{meta.get('rate_hz', 10)} Hz, sequences evaluated: {seq}.",
        "",
        table,
        "",
        *notes,
        *([""] if notes else []),
        f"IS: Image Similarity (lower is better) of the best of K samples per sequence (chosen by the "
        f"lowest mean IS over the horizon), averaged over the horizon's frames; mean ± standard error "
        f"over sequences. Deterministic models give K = 1. MSE, SSIM (mean over frames) and F1 of occupied "
        f"cells (p ≥ 0.85, counts pooled over the horizon) are of the chosen sample.",
        f"Hz: 1 / median time of one {meta.get('speed_horizon', 15)}-frame prediction (1 sample, batch 1) "
        f"after warm-up on {meta.get('device', 'cpu')}"
        + (f" ({meta['threads']} torch threads)" if meta.get("threads") else "") + f". Memory: {r0.memory_kind}.",
    ]
    if meta.get("seconds") is not None:
        md.append(f"Evaluation took {meta['seconds']:.1f} s.")
    paths = dict(md=out / "results.md", csv=out / "results.csv", json=out / "results.json")
    paths["md"].write_text("\n".join(md) + "\n")

    cols = ["model", "source", "K", "hz", "seconds_per_prediction", "memory_mb", "is_recon", "is_recon_sem"]
    for h in horizons:
        k = f"{observed}_{h}"
        cols += [f"n_{k}", f"is_{k}_mean", f"is_{k}_sem", f"mse_{k}_mean", f"mse_{k}_sem", f"ssim_{k}_mean",
                 f"ssim_{k}_sem", f"f1_{k}_mean", f"f1_{k}_sem", f"note_{k}"]

    def num(v):
        return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.6g}"

    with open(paths["csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in results:
            row = [r.name, r.source, r.samples, num(r.hz), num(r.seconds_per_prediction), num(r.memory_mb),
                   num(r.is_recon), num(r.is_recon_sem)]
            for h in horizons:
                hm = r.horizons.get(h) or HorizonMetrics(h, observed, note="not evaluated")
                row += [hm.n_sequences, num(hm.is_mean), num(hm.is_sem), num(hm.mse_mean), num(hm.mse_sem),
                        num(hm.ssim_mean), num(hm.ssim_sem), num(hm.f1_mean), num(hm.f1_sem), hm.note]
            w.writerow(row)

    def clean(o):
        if isinstance(o, float) and not math.isfinite(o):
            return None
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, list):
            return [clean(v) for v in o]
        return o

    paths["json"].write_text(json.dumps(clean(dict(meta=meta, results=[asdict(r) for r in results])), indent=2) + "\n")
    return paths
