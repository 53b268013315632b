"""Online forecasting: push L-OGMs as they are fused, get K sampled futures at a fixed rate.

:class:`Forecaster` keeps the rolling window of the last ``observed`` frames a predictor needs and
calls it once the window is full::

    from lopr_models import load_model
    from lopr_models.online import Forecaster
    from ogmkit.stream import OccupancyStream

    stream = OccupancyStream()
    fc = Forecaster(load_model("runs/lopr"), observed=5, rate_hz=10, samples=10, horizon=15)
    for points, world_from_ego, t in sweeps:            # 20 Hz LiDAR
        grid = stream.push(points, world_from_ego, t)
        out = fc.push(grid, t, ego_pose=world_from_ego)  # None, or (K, H, 128, 128) float32
        if out is not None:
            plan_with(out)

* **Rate.** A frame enters the window when at least ``1 / rate_hz`` (less ``rate_tolerance`` of a
  period, for clock jitter) has passed since the last frame that did; faster frames were fused by the
  stream but are not forecast from, as the models were trained on ``rate_hz`` sequences.
* **Latent models** (LOPR and its variants: ``encode_observed`` / ``predict_latents`` /
  ``decode_latents``) encode only the new frame on each push and keep the window's latents; others
  keep the frames and call :meth:`~lopr_models.models.base.Predictor.predict`.
* **Conditioning.** ``ego_pose`` (world from ego, 4 x 4) per frame gives the models that read
  ``pose`` the window's poses in the last frame's ego frame; ``planned_poses`` (``(F, 4, 4)``, world)
  adds the plan after them (``ego_warp_plan``, trajectory-conditioned LOPR). Per-frame ``map``
  rasters ``(3, H, W)`` are stacked over the window; any other key of ``conditioning`` (``camera``,
  ``trajectory``, ``location``, batch-first as ``predict`` takes them) passes through from the latest
  push.
* **Equal to offline.** Frames are quantised as the store quantises them (``round(254 p) / 254``,
  ``quantize=True``), and with the same seed the first forecast equals ``predictor.predict`` on the
  same window (tests/test_online.py). Each later forecast draws from the same generator.

State is the window (``observed`` frames or latents): nothing grows with time. A timestamp that does
not increase is refused with ``ValueError`` and the window is unchanged.
"""
from __future__ import annotations

import math
import time
from collections import deque
from typing import Any, Mapping

import numpy as np
import torch
from torch import Tensor

from .models.base import Predictor, require_predictor, use_grid

__all__ = ["Forecaster", "is_latent_model", "open_forecaster"]

#: conditioning inputs that exist per frame and are stacked over the window
FRAME_KEYS = ("map",)


def is_latent_model(model: Any) -> bool:
    """True for predictors that forecast in a latent space (encode once per frame)."""
    return all(callable(getattr(model, a, None)) for a in ("encode_observed", "predict_latents", "decode_latents"))


class Forecaster:
    """Rolling-window forecaster around any registered predictor (see the module docstring).

    Args:
        predictor: a :class:`~lopr_models.models.base.Predictor` (put on its device beforehand).
        observed: frames in the window (T_O).
        rate_hz: the forecasting rate, the rate the model was trained at.
        samples: K sampled futures per forecast.
        horizon: H predicted frames per forecast.
        seed: seeds the generator every forecast draws from (on the predictor's device).
        quantize: round frames to the store's 1/254 steps before they enter the window.
        rate_tolerance: fraction of a period a frame may arrive early and still be taken.
        steps: the future frames to return, 1-based (``None``: all ``horizon``). Latent models decode
            only these (a planner that checks +0.5, +1.0, +1.5 s needs 3 of 15 decoded frames: the
            decoder is most of a tiny LOPR forecast's time); the forecast is then ``(K, len(steps), h, w)``.
        channels_last: store the predictor's convolution weights channels-last (in place; the same
            values), the layout oneDNN runs the VAE-GAN's narrow convolutions fastest in on CPU (a
            timing while building this, not a recipe figure); results agree with the default layout
            to about 1e-6.
        grid: the stream's :class:`ogmkit.grid.GridSpec`; the models that move grids with the ego (the
            ego warps, ``::ego=``, ``::fill=``, an ego-frame LOPR) use its cell size and ego offset
            (``None``: the build's default grid).
    """

    def __init__(self, predictor: Predictor, observed: int = 5, rate_hz: float = 10.0, samples: int = 1,
                 horizon: int = 15, seed: int = 0, quantize: bool = True, rate_tolerance: float = 0.25,
                 channels_last: bool = True, steps=None, grid=None):
        self.predictor = require_predictor(predictor).eval()
        if grid is not None:                     # the stream's GridSpec: where the ego warps get cell sizes
            use_grid(self.predictor, grid)
        self.steps = None if steps is None else [int(k) for k in steps]
        if self.steps is not None and (not self.steps or not all(1 <= k <= horizon for k in self.steps)):
            raise ValueError(f"steps must be future frames in 1..{horizon}, got {steps!r}")
        if channels_last:
            self.predictor.to(memory_format=torch.channels_last)
        if observed < 1 or samples < 1 or horizon < 1:
            raise ValueError(f"observed, samples and horizon must be >= 1, got {observed}, {samples}, {horizon}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.observed, self.samples, self.horizon = int(observed), int(samples), int(horizon)
        self.period_s = 1.0 / float(rate_hz)
        self.rate_tolerance = float(rate_tolerance)
        self.quantize = bool(quantize)
        self.latent = is_latent_model(predictor)
        self.generator = torch.Generator(device=predictor.device).manual_seed(int(seed))
        self._window: deque = deque(maxlen=self.observed)       # frames (H, W) or latents (C, S, S)
        self._poses: deque = deque(maxlen=self.observed)        # world from ego (4, 4) float64, or None
        self._frame_cond: deque = deque(maxlen=self.observed)   # dict of FRAME_KEYS per frame
        self._last_t: float | None = None        # last frame pushed
        self._taken_t: float | None = None       # last frame taken into the window
        self.n_pushed = 0
        self.n_taken = 0
        self.n_forecasts = 0
        self.last_latency_s = float("nan")        #: wall time of the last forecast (encode + predict + decode)

    # ---------------------------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """True once the window holds ``observed`` frames."""
        return len(self._window) == self.observed

    def reset(self) -> None:
        """Empty the window (e.g. after the stream reset its grid)."""
        self._window.clear()
        self._poses.clear()
        self._frame_cond.clear()
        self._taken_t = None

    def _takes(self, t: float) -> bool:
        return self._taken_t is None or t - self._taken_t >= self.period_s * (1.0 - self.rate_tolerance)

    def _frame_tensor(self, ogm) -> Tensor:
        x = torch.as_tensor(np.asarray(ogm, dtype=np.float32), device=self.predictor.device)
        if x.ndim != 2:
            raise ValueError(f"an L-OGM frame must be (H, W), got shape {tuple(x.shape)}")
        if self.quantize:
            x = torch.round(x.clamp(0, 1) * 254.0) / 254.0
        return x

    def push(self, ogm, timestamp: float, conditioning: Mapping | None = None, ego_pose=None) -> np.ndarray | None:
        """Add one fused frame; return ``(K, H, h, w)`` float32 probabilities (``H``: ``horizon``, or
        ``len(steps)``) when a forecast is made (the frame entered a full window), ``None`` otherwise."""
        t = float(timestamp)
        if not math.isfinite(t) or (self._last_t is not None and t <= self._last_t):
            raise ValueError(f"timestamp {t!r} s does not follow the last frame's {self._last_t!r} s; frame refused")
        x = self._frame_tensor(ogm)
        pose = None if ego_pose is None else np.asarray(ego_pose, dtype=np.float64).reshape(4, 4)
        self._last_t = t
        self.n_pushed += 1
        if not self._takes(t):
            return None
        t0 = time.perf_counter()
        with torch.inference_mode():
            item = self.predictor.encode_observed(x[None, None])[0, 0] if self.latent else x
        self._window.append(item)
        self._poses.append(pose)
        cond = dict(conditioning or {})
        self._frame_cond.append({k: cond[k] for k in FRAME_KEYS if k in cond})
        self._taken_t = t
        self.n_taken += 1
        if not self.ready:
            return None
        out = self._forecast(cond)
        self.last_latency_s = time.perf_counter() - t0
        self.n_forecasts += 1
        return out

    # ---------------------------------------------------------------------------------------------
    def window_conditioning(self, latest: Mapping | None = None) -> dict:
        """The ``conditioning`` dict ``predict`` gets for the current window (batch of 1)."""
        dev = self.predictor.device
        cond = {k: v for k, v in (latest or {}).items() if k not in FRAME_KEYS and k != "planned_poses"}
        if all(p is not None for p in self._poses) and self._poses:
            world = np.stack(list(self._poses))
            plan = (latest or {}).get("planned_poses")
            if plan is not None:
                world = np.concatenate([world, np.asarray(plan, np.float64).reshape(-1, 4, 4)])
            rel = np.linalg.inv(world[len(self._poses) - 1]) @ world     # in the last observed frame
            cond["pose"] = torch.as_tensor(rel[None], device=dev)
        for k in FRAME_KEYS:
            if all(k in c for c in self._frame_cond):
                cond[k] = torch.stack([torch.as_tensor(c[k]) for c in self._frame_cond])[None].to(dev)
        return cond

    def _forecast(self, latest: Mapping) -> np.ndarray:
        cond = self.window_conditioning(latest)
        window = torch.stack(list(self._window))[None]             # (1, T_O, ...)
        p = self.predictor
        with torch.inference_mode():
            if self.latent:
                k_run = self.samples if p.is_stochastic else 1
                z = p.predict_latents(window, self.horizon, k_run, cond, self.generator)
                if self.steps is not None:
                    z = z[:, :, [k - 1 for k in self.steps]]
                out = p.decode_latents(z).clamp(0, 1)
                out = out.expand(1, self.samples, *out.shape[2:])
            else:
                out = p.predict(window, self.horizon, self.samples, cond, self.generator)
                if self.steps is not None:
                    out = out[:, :, [k - 1 for k in self.steps]]
        return out[0].float().cpu().numpy()


def open_forecaster(model: str, threads: int | None = 1, **kwargs: Any) -> tuple[Forecaster, str]:
    """``ogmkit replay``'s plugin (entry point ``ogmkit.forecasters``): a :class:`Forecaster` around
    ``model`` (a registered name, checkpoint or run directory, :func:`~lopr_models.load_model`) and
    the model's label. ``threads``: torch's thread count (1: the loop on one core; ``None``: unchanged)."""
    from .checkpoint import load_model
    if threads:
        torch.set_num_threads(int(threads))
    m = load_model(model)
    return Forecaster(m, **kwargs), getattr(m, "model_label", str(model))
