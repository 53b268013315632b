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
  cell in prediction and truth are left out of the F1 mean);
* temporal consistency: the mean IS between consecutive frames of the chosen sample (``tc``), beside
  the same figure of the true future frames (``tc_true``). A forecast that flickers scores above the
  truth, one that freezes below it.

Each figure is reported as mean +- standard error over the sequences (:func:`metrics.summarize`).

With ``out`` given, an interrupted evaluation resumes after its last finished batch, with the same
figures (:mod:`lopr_models.evaluation.progress`).

Speed and memory (:mod:`lopr_models.evaluation.profiling`): one prediction of ``speed_horizon`` (15) frames,
one sample, batch 1, on a real observed window.

Models are :class:`~lopr_models.models.base.Predictor` s named in any of the three ways
(:func:`lopr_models.checkpoint.load_model`); a checkpoint's EMA weights are used when it has them.
Models that take conditioning declare it with an attribute ``conditioning_keys`` (a subset of
``camera``, ``map``, ``trajectory``, ``pose``, ``location``); the harness then loads those
modalities and passes them in ``conditioning`` (batched as the dataset returns them; ``map`` holds
all observed and future frames).
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from .. import metrics as M
from ..checkpoint import describe_model, load_model
from ..data.windows import NoWindowsError, OGMSequenceDataset
from ..models.base import require_predictor, use_grid
from .profiling import measure_memory, measure_speed
from .progress import EvalProgress, model_digest

__all__ = ["HorizonMetrics", "ModelResult", "evaluate", "paired_difference", "CONDITIONING_KEYS"]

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
    tc_mean: float = math.nan        #: mean IS between consecutive frames of the chosen sample
    tc_sem: float = math.nan
    tc_true_mean: float = math.nan   #: the same for the true future frames
    tc_true_sem: float = math.nan
    is_curve_mean: list = field(default_factory=list)   #: per future frame, over sequences
    is_curve_sem: list = field(default_factory=list)
    #: best-of-K IS of each window (mean over its future frames), in window order: the same windows
    #: for every model of one ``evaluate`` call, so two models can be compared window by window
    #: (:func:`paired_difference`).
    is_per_sequence: list = field(default_factory=list)
    #: the scene of each of those windows: windows of one scene are correlated, and
    #: :func:`paired_difference` also gives the standard error that treats scenes as the units
    scene_per_sequence: list = field(default_factory=list)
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
    speed_horizon: int = 15          #: frames of the timed prediction
    memory_mb: float = math.nan
    memory_kind: str = ""
    device: str = "cpu"
    gifs: list = field(default_factory=list)
    is_recon: float = math.nan       #: reconstruction IS of the model's latent space (VAE-GAN), if it has one
    is_recon_sem: float = math.nan
    params_m: float = math.nan       #: parameters of the whole predictor (a LOPR model's VAE-GAN included), millions
    weights: str = "raw"             #: "ema" when a checkpoint's EMA weights were used, "init" for a registered name


class _Acc:
    """One model's per-window figures at one horizon (pickled into the progress file after each batch)."""

    def __init__(self):
        self.is_seq, self.is_frames, self.mse, self.ssim, self.f1 = [], [], [], [], []
        self.tc, self.tc_true = [], []

    def add(self, pred: np.ndarray, target: np.ndarray, tc_true: np.ndarray, threads: int):
        """Score a batch: ``pred`` ``(B, K, T, H, W)`` against ``target`` ``(B, T, H, W)``. Returns the
        IS of every sample and frame ``(B, K, T)``, the best-of-K IS ``(B, T)`` and the chosen sample ``(B,)``."""
        is_v = M.image_similarity(pred, target[:, None], num_threads=threads)
        best, choice = M.best_of_k(is_v)
        chosen = pred[np.arange(pred.shape[0]), choice]
        self.is_seq += best.mean(axis=1).tolist()
        self.is_frames.append(best)
        self.mse += np.asarray(M.mse(chosen, target)).mean(axis=1).tolist()
        self.ssim += np.asarray(M.ssim(chosen, target)).mean(axis=1).tolist()
        tp, fp, fn = (c.sum(axis=1) for c in M.occupied_confusion(chosen, target))
        den = 2 * tp + fp + fn
        self.f1 += np.where(den > 0, 2 * tp / np.maximum(den, 1), np.nan).tolist()
        self.tc += _consecutive_is(chosen, threads).tolist()
        self.tc_true += tc_true.tolist()
        return is_v, best, choice

    def metrics(self, horizon: int, observed: int, samples: int) -> HorizonMetrics:
        hm = HorizonMetrics(int(horizon), observed, n_sequences=len(self.is_seq), samples=samples)
        hm.is_mean, hm.is_sem = _summary(self.is_seq)
        hm.is_per_sequence = [float(v) for v in self.is_seq]
        hm.mse_mean, hm.mse_sem = _summary(self.mse)
        hm.ssim_mean, hm.ssim_sem = _summary(self.ssim)
        hm.f1_mean, hm.f1_sem = _summary(self.f1)
        hm.n_f1 = int(np.isfinite(self.f1).sum())
        hm.tc_mean, hm.tc_sem = _summary(self.tc)
        hm.tc_true_mean, hm.tc_true_sem = _summary(self.tc_true)
        if self.is_frames:
            cm, cs = M.summarize(np.concatenate(self.is_frames), axis=0)
            hm.is_curve_mean, hm.is_curve_sem = np.atleast_1d(cm).tolist(), np.atleast_1d(cs).tolist()
        return hm


def _summary(values: list) -> tuple[float, float]:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan
    return M.summarize(v)


def paired_difference(a: HorizonMetrics, b: HorizonMetrics) -> dict:
    """IS of ``a`` minus IS of ``b`` window by window (both from one :func:`evaluate` call, so the
    same windows in the same order): ``mean``, ``sem`` (standard error of the mean difference, the
    windows taken as independent), ``wins`` (windows where ``a`` is lower, i.e. better) and ``n``.
    Negative ``mean``: ``a`` is better. When the windows' scenes are known, also ``sem_scene``
    (:func:`clustered_sem`, scenes as the units) and ``n_scenes``."""
    x, y = np.asarray(a.is_per_sequence, np.float64), np.asarray(b.is_per_sequence, np.float64)
    if x.shape != y.shape or x.size == 0:
        raise ValueError(f"need per-window IS of the same windows, got {x.size} and {y.size} values")
    d = x - y
    mean, sem = M.summarize(d)
    out = {"mean": float(mean), "sem": float(sem), "wins": int((d < 0).sum()), "n": int(d.size)}
    scenes = a.scene_per_sequence
    if len(scenes) == d.size and list(scenes) == list(b.scene_per_sequence):
        out["sem_scene"], out["n_scenes"] = clustered_sem(d, scenes), len(set(scenes))
    return out


def clustered_sem(values: np.ndarray, clusters: Sequence) -> float:
    """The standard error of ``values.mean()`` with ``clusters`` (one label per value) as the
    independent units: ``sqrt(G / (G - 1) * sum_g S_g^2) / n``, ``S_g`` the sum of cluster ``g``'s
    deviations from the mean (the cluster-robust, CR1 estimator). With one value per cluster it is
    the plain standard error; NaN with fewer than two clusters."""
    v = np.asarray(values, np.float64)
    labels = np.unique(np.asarray([str(c) for c in clusters]), return_inverse=True)[1]
    g = int(labels.max()) + 1 if v.size else 0
    if g < 2:
        return math.nan
    sums = np.bincount(labels, weights=v - v.mean(), minlength=g)
    return float(math.sqrt(g / (g - 1) * float((sums ** 2).sum())) / v.size)


def window_scenes(ds, indices) -> list[str]:
    """The scene of each window ``indices`` of ``ds`` (with its store's index when ``ds`` reads several stores)."""
    several = len(ds.stores) > 1
    return [f"{w.store}/{w.scene}" if several else w.scene for w in (ds.windows[int(i)] for i in indices)]


def _consecutive_is(frames: np.ndarray, threads: int) -> np.ndarray:
    """Mean IS between consecutive frames of ``(B, T, H, W)`` -> ``(B,)`` (NaN when ``T < 2``)."""
    if frames.shape[1] < 2:
        return np.full(frames.shape[0], np.nan)
    return np.asarray(M.image_similarity(frames[:, 1:], frames[:, :-1], num_threads=threads)).mean(axis=1)


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", s)


def _batches(ds, indices: np.ndarray, batch_size: int, workers: int):
    from torch.utils.data import DataLoader, Subset
    return DataLoader(Subset(ds, indices.tolist()), batch_size=batch_size, shuffle=False, num_workers=workers)


def _load_models(models: Sequence[Any], device: str, weights: str) -> list[tuple[str, str, Any]]:
    """``(label, source, predictor)`` of each model: a name, a ``(label, name)`` or a ``(label, model)`` pair."""
    loaded = []
    for m in models:
        if isinstance(m, (str, os.PathLike)):
            label, src = describe_model(m)
            loaded.append((label, src, require_predictor(load_model(m, device, weights=weights), str(m))))
        elif isinstance(m[1], (str, os.PathLike)):        # (label, model name)
            label, spec = m
            loaded.append((label, describe_model(spec)[1],
                           require_predictor(load_model(spec, device, weights=weights), str(spec))))
        else:
            label, model = m
            loaded.append((label, "given", require_predictor(model, label).to(device).eval()))
    if not loaded:
        raise ValueError("no model to evaluate")
    for _, _, model in loaded:
        bad = set(model.conditioning_keys) - set(CONDITIONING_KEYS)
        if bad:
            raise ValueError(f"{type(model).__name__}.conditioning_keys has unknown keys {sorted(bad)}")
    return loaded


def _evenly_spaced(n: int, count: int | None) -> np.ndarray:
    """``count`` of the indices ``0 .. n - 1``, evenly spaced, ends included (all for None or ``count >= n``)."""
    if count is None or count >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max(1, int(count))).round().astype(np.int64))


@dataclass
class _SpeedWindow:
    """The observed window the speed and memory figures time (the one of the longest horizon)."""

    observed: Any = None             #: (1, T_O, H, W) tensor
    horizon: int = 0
    conditioning: dict = field(default_factory=dict)

    def offer(self, batch: dict, obs: torch.Tensor, horizon: int) -> None:
        if self.observed is None or horizon > self.horizon:   # the longest window: every model can forecast from it
            self.observed, self.horizon = obs[:1].clone(), horizon
            self.conditioning = {k: v[:1] for k, v in batch.items()
                                 if k in CONDITIONING_KEYS and isinstance(v, torch.Tensor)}


def _render_gif(gif_dir: Path, label: str, batch: dict, b: int, obs, target, pred, choice, is_v, best, grid,
                observed: int, horizon: int) -> str:
    """The GIF of window ``b`` of a batch: the chosen sample first, then two others."""
    from ogmkit.viz import render_forecast

    K = pred.shape[1]
    order = [int(choice[b])] + [k for k in range(K) if k != int(choice[b])][:2]
    f = gif_dir / f"{_safe(label)}_{observed}-{horizon}_{_safe(batch['scene'][b])}_{int(batch['start'][b]):05d}.gif"
    f.parent.mkdir(parents=True, exist_ok=True)
    render_forecast(obs[b].numpy(), target[b], pred[b, order], grid, f, is_values=is_v[b, order],
                    title=f"{label} {batch['scene'][b]} @{int(batch['start'][b])} IS {best[b].mean():.2f}")
    return str(f)


@dataclass
class _EvalRun:
    """What every horizon of one evaluation shares: the settings, the progress file, the timed window."""

    observed: int
    batch_size: int
    workers: int
    device: Any
    seed: int
    tracker: Any            #: EvalProgress, or None without ``out``
    speed: _SpeedWindow
    gif_dir: Path | None
    gifs: int
    say: Any


def _score_horizon(run: _EvalRun, ds, idx: np.ndarray, loaded, results, h: int) -> list[_Acc]:
    """Every model's forecasts of the windows ``idx`` of ``ds``, scored; resumes from and saves to ``run.tracker``."""
    tracker, speed = run.tracker, run.speed
    gif_at = set(_evenly_spaced(len(idx), min(run.gifs, len(idx))).tolist()) if run.gif_dir is not None else set()
    accs, pos = [_Acc() for _ in loaded], 0
    gens = [torch.Generator(device=run.device).manual_seed(run.seed) for _ in loaded]
    saved = tracker.load(h) if tracker is not None else None
    if saved is not None and saved["windows"] == len(idx):       # an interrupted run of this evaluation
        accs, pos = saved["accs"], saved["pos"]
        for g, state in zip(gens, saved["generators"]):
            g.set_state(state)
        for r, made in zip(results, saved["gifs"]):
            r.gifs = list(made)
        if saved["speed"] is not None:
            speed.observed, speed.horizon, speed.conditioning = saved["speed"]
        run.say(f"{run.observed}->{h}: resuming after {pos} of {len(idx)} windows ({tracker.dir})")
    for batch in _batches(ds, idx[pos:], run.batch_size, run.workers):
        ogm = batch["ogm"]
        obs, target = ogm[:, :run.observed], ogm[:, run.observed:].numpy()
        speed.offer(batch, obs, h)
        threads = max(1, torch.get_num_threads())
        tc_true = _consecutive_is(target, threads)
        for mi, (label, _, model) in enumerate(loaded):
            cond = {k: (batch[k].to(run.device) if isinstance(batch[k], torch.Tensor) else batch[k])
                    for k in model.conditioning_keys if k in batch}
            with torch.inference_mode():
                pred = model.predict(obs.to(run.device), int(h), results[mi].samples, conditioning=cond,
                                     generator=gens[mi])
            pred = pred.float().cpu().numpy()
            is_v, best, choice = accs[mi].add(pred, target, tc_true, threads)
            for b in range(obs.shape[0]):
                if pos + b in gif_at:
                    results[mi].gifs.append(_render_gif(run.gif_dir, label, batch, b, obs, target, pred, choice, is_v,
                                                        best, ds.grid, run.observed, h))
        pos += obs.shape[0]
        if tracker is not None:
            tracker.save(h, dict(windows=len(idx), pos=pos, accs=accs, generators=[g.get_state() for g in gens],
                                 gifs=[list(r.gifs) for r in results],
                                 speed=None if speed.observed is None else
                                 (speed.observed, speed.horizon, speed.conditioning)))
    return accs


def _latent_space_is(loaded, results, store, scenes, max_frames, say) -> None:
    """Reconstruction IS of each model's latent space: the VAE-GAN itself, or the one a LOPR model decodes with."""
    for (label, _, model), r in zip(loaded, results):
        own = (hasattr(model, "encode") and hasattr(model, "decode")) or callable(getattr(model, "reconstruct", None))
        vae = model if own else getattr(model, "vaegan", None)
        if isinstance(vae, torch.nn.Module):
            from .reconstruction import reconstruction_is
            rec = reconstruction_is(vae, store, scenes=scenes, max_frames=max_frames)
            r.is_recon, r.is_recon_sem = float(rec["is_recon"]), float(rec["is_recon_sem"])
            say(f"  {label}: IS_recon {r.is_recon:.3f} ± {r.is_recon_sem:.3f} over {rec['n_frames']} frames")


def _time_models(loaded, results, speed: _SpeedWindow, speed_horizon: int, runs: int, say) -> None:
    """Hz and memory of one prediction of each model, on the speed window."""
    # The timed window's conditioning covers the longest evaluated horizon: a model that reads the
    # planned poses cannot forecast further, so evaluations of shorter horizons time that many frames.
    timed_h = min(speed_horizon, speed.horizon) if speed.horizon else speed_horizon
    # All timings first, then all memory figures (the memory probe changes glibc's mmap threshold).
    for (label, _, model), r in zip(loaded, results):
        cond = {k: v for k, v in speed.conditioning.items() if k in model.conditioning_keys}
        s = measure_speed(model, speed.observed, horizon=timed_h, runs=runs, conditioning=cond)
        r.hz, r.seconds_per_prediction, r.speed_horizon = s["hz"], s["seconds"], timed_h
    for (label, _, model), r in zip(loaded, results):
        cond = {k: v for k, v in speed.conditioning.items() if k in model.conditioning_keys}
        s = measure_memory(model, speed.observed, horizon=timed_h, conditioning=cond)
        r.memory_mb, r.memory_kind = s["memory_mb"], s["memory_kind"]
        say(f"  {label}: {r.hz:.1f} Hz, {r.memory_mb:.1f} MB")


def evaluate(store: str | os.PathLike, split: str | None, models: Sequence[Any], horizons: Sequence[int] = (15, 30),
             observed: int = 5, samples: int = 10, rate_hz: float | None = 10.0, window_step: int | None = None,
             max_sequences: int | None = None, batch_size: int = 4, device: str = "cpu",
             split_kind: str = "auto", seed: int = 0, gifs: int = 0, out: str | os.PathLike | None = None,
             speed_runs: int = 10, speed_horizon: int = 15, workers: int = 0,
             progress: Callable[[str], None] | None = None, recon_frames: int | None = 200,
             weights: str = "auto") -> list[ModelResult]:
    """Evaluate ``models`` (model names: registered, checkpoint or run directories; ``(label, name)`` or
    ``(label, model)`` pairs) on ``split`` of ``store``; ``weights`` chooses a checkpoint's weights
    (``auto``: the EMA ones when it has them; ``ema``; ``raw``). Returns one :class:`ModelResult` per model;
    a horizon for which no window fits has ``n_sequences == 0`` and a ``note``. GIFs (``gifs`` per model and
    horizon) go to ``out/gifs`` through :func:`ogmkit.viz.render_forecast`."""
    say = progress or (lambda _msg: None)
    if isinstance(samples, bool) or samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples!r}")
    loaded = _load_models(models, device, weights)
    want = set().union(*(set(model.conditioning_keys) for _, _, model in loaded))
    results = [ModelResult(name=label, source=src, stochastic=model.is_stochastic,
                           samples=samples if model.is_stochastic else 1, device=str(device),
                           weights=getattr(model, "weights_used", "raw" if src != "registry" else "init"))
               for label, src, model in loaded]
    gif_dir = Path(out) / "gifs" if (out is not None and gifs > 0) else None
    tracker = None if out is None else EvalProgress(out, dict(
        store=str(Path(store).resolve()), split=split, split_kind=split_kind, observed=observed,
        horizons=[int(h) for h in horizons], samples=samples, rate_hz=rate_hz, window_step=window_step,
        max_sequences=max_sequences, batch_size=batch_size, seed=seed, device=str(device), gifs=gifs,
        models=[(label, model_digest(model)) for label, _, model in loaded]))
    speed, ds = _SpeedWindow(), None
    run = _EvalRun(observed, batch_size, workers, device, seed, tracker, speed, gif_dir, gifs, say)
    for h in horizons:
        try:
            hds = OGMSequenceDataset(store, split=split, split_kind=split_kind, observed=observed, future=int(h),
                                     rate_hz=rate_hz, window_step=window_step, cameras="camera" in want,
                                     maps="map" in want, trajectory=bool({"trajectory", "pose"} & want),
                                     location="location" in want, augment=False)
        except NoWindowsError as e:
            say(f"{observed}->{h}: skipped: {e}")
            for r in results:
                r.horizons[int(h)] = HorizonMetrics(int(h), observed, note=str(e))
            continue
        if ds is None:
            for _, _, model in loaded:
                use_grid(model, hds.grid)          # the ego warps move cells by the store's cell size
        ds = hds
        idx = _evenly_spaced(len(ds), max_sequences)
        say(f"{observed}->{h}: {len(idx)} of {len(ds)} windows from {len(ds.scene_info)} scenes")
        accs = _score_horizon(run, ds, idx, loaded, results, int(h))
        scenes = window_scenes(ds, idx)
        for a, r in zip(accs, results):
            r.horizons[int(h)] = hm = a.metrics(h, observed, r.samples)
            hm.scene_per_sequence = list(scenes)
            say(f"  {r.name}: IS {observed}->{h} {hm.is_mean:.3f} ± {hm.is_sem:.3f} over {hm.n_sequences}")
    if ds is None:                    # every horizon skipped: no table of n/a with exit 0
        if tracker is not None:
            tracker.finish()
        notes = sorted({m.note for r in results for m in r.horizons.values() if m.note})
        raise NoWindowsError(f"nothing to evaluate: {'; '.join(notes)}")
    _latent_space_is(loaded, results, store, sorted({name for (_, name) in ds.scene_info}), recon_frames, say)
    for (_, _, model), r in zip(loaded, results):
        r.params_m = sum(p.numel() for p in model.parameters()) / 1e6
    _time_models(loaded, results, speed, speed_horizon, speed_runs, say)
    if tracker is not None:
        tracker.finish()
    return results
