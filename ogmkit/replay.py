"""Replay a recorded scene sweep by sweep through the online loop: fusion, then forecasting.

:func:`replay_scene` reads a nuScenes or Waymo scene in sensor order, pushes each sweep through
:class:`~ogmkit.stream.OccupancyStream` and, with a model, each fused grid through
:class:`lopr_models.online.Forecaster` (torch is imported only then), times both, and renders the live
grid beside the latest forecast to a video and / or a Rerun recording (:mod:`ogmkit.rerun_log`).
"""
from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .build import BuildConfig, open_source
from .sources.base import SourceError, SourceSpec
from .stream import OccupancyStream

__all__ = ["latency_summary", "ReplayReport", "replay_scene"]

FORECAST_PANELS_S = (0.5, 1.0, 1.5)     #: the forecast frames the video shows, seconds ahead


def latency_summary(seconds) -> dict:
    """``{"n", "p50_ms", "p99_ms", "max_ms", "mean_ms"}`` of per-call wall times (seconds)."""
    a = np.asarray(list(seconds), np.float64) * 1e3
    if a.size == 0:
        return {"n": 0, "p50_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan"), "mean_ms": float("nan")}
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()), "mean_ms": float(a.mean())}


@dataclass
class ReplayReport:
    scene: str
    sweeps: int
    forecasts: int
    fusion: dict                        #: latency_summary of OccupancyStream.push
    forecast: dict                      #: latency_summary of the Forecaster.push calls that forecast
    resets: list = field(default_factory=list)
    model: str = ""
    video: str | None = None
    rerun: str | None = None
    notes: list = field(default_factory=list)

    def lines(self) -> list[str]:
        def fmt(d):
            return (f"p50 {d['p50_ms']:.2f} ms, p99 {d['p99_ms']:.2f} ms, max {d['max_ms']:.2f} ms "
                    f"over {d['n']}") if d["n"] else "none"
        out = [f"{self.scene}: {self.sweeps} sweeps, {self.forecasts} forecasts"
               + (f" ({self.model})" if self.model else ""),
               f"  fusion    {fmt(self.fusion)} sweeps",
               f"  forecast  {fmt(self.forecast)} forecasts"]
        out += [f"  reset at t={r.timestamp:.3f} s: {r.reason}" for r in self.resets]
        out += [f"  note: {m}" for m in self.notes]
        out += [f"  wrote {p}" for p in (self.video, self.rerun) if p]
        return out


class _VideoSink:
    """Frames to ``.mp4`` as they come (constant memory); ``.gif`` / ``.png`` at the end."""

    def __init__(self, out: Path, fps: float):
        self.out, self.fps = Path(out), fps
        self.frames: list = []
        self.writer = None
        if self.out.suffix.lower() not in (".mp4", ".gif", ".png"):
            raise ValueError(f"{out}: unsupported video format {self.out.suffix!r}; use .mp4, .gif or .png")
        self.out.parent.mkdir(parents=True, exist_ok=True)
        if self.out.suffix.lower() == ".mp4":
            from .viz import Mp4Writer
            self.writer = Mp4Writer(self.out, fps)

    def add(self, img: np.ndarray) -> None:
        if self.writer is not None:
            self.writer.add(img)
        else:
            self.frames.append(img)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        elif self.frames:
            from .viz import save_animation
            save_animation(self.frames[:1] if self.out.suffix.lower() == ".png" else self.frames, self.out, self.fps)


def _panel_frame(painter, live: np.ndarray, forecast: np.ndarray | None, period_s: float, t_rel: float,
                 made_rel: float | None, fusion_ms: float, forecast_ms: float | None) -> np.ndarray:
    from .viz import draw_text
    left = draw_text(painter.ogm(live), [f"live  t = {t_rel:6.2f} s", f"fusion {fusion_ms:5.2f} ms"], size=12)
    panels = [left]
    for s in FORECAST_PANELS_S:
        k = int(round(s / period_s))
        if forecast is not None and 1 <= k <= len(forecast):
            img = painter.ogm(forecast[k - 1])
            lines = [f"forecast +{s:.1f} s", f"made at {made_rel:.2f} s" + (f", {forecast_ms:.1f} ms" if forecast_ms else "")]
        else:
            img = np.full_like(left, 255)
            lines = [f"forecast +{s:.1f} s", "(no forecast yet)"]
        panels.append(draw_text(img, lines, size=12))
    sep = np.full((left.shape[0], 4, 3), 255, np.uint8)
    row = [panels[0]]
    for p in panels[1:]:
        row += [sep, p]
    return np.hstack(row)


class _TimeCursor:
    """``due(t_us)``: the items with ``timestamp_us`` up to ``t_us`` not returned yet, over one or more
    time-sorted streams (each camera channel's records; the keyframes' box sets)."""

    def __init__(self, streams):
        self.streams = [list(st) for st in streams]
        self.pos = [0] * len(self.streams)

    def due(self, t_us: int) -> list:
        out = []
        for k, st in enumerate(self.streams):
            while self.pos[k] < len(st) and st[self.pos[k]].timestamp_us <= t_us:
                out.append(st[self.pos[k]])
                self.pos[k] += 1
        return out


def _camera_streams(src, scene: str) -> list:
    try:
        return list(src.camera_records(scene).values())
    except SourceError:
        return []


class _SceneRecorder:
    """What a replay writes to a Rerun recording, sweep by sweep (:mod:`ogmkit.rerun_log`)."""

    def __init__(self, path, src, scene: str, info, cfg: BuildConfig, cameras: bool, maps: bool, forecasts: bool):
        from .rerun_log import RerunLog
        self.log = RerunLog(path, name=scene, camera_channels=info.camera_channels if cameras else (),
                            forecasts=forecasts)
        self.src, self.scene, self.grid_spec = src, scene, cfg.grid
        self.cameras = _TimeCursor(_camera_streams(src, scene) if cameras and info.camera_channels else [])
        read_boxes = getattr(src, "annotation_boxes", None)        # sources without annotations: none
        self.boxes = _TimeCursor([read_boxes(scene)] if read_boxes is not None else [])
        self.want_map = maps and info.has_map
        self.notes: list[str] = []

    def sweep(self, fr, stream: OccupancyStream, grid: np.ndarray) -> None:
        log, t = self.log, fr.timestamp_us * 1e-6
        log.at(t)
        log.ego(fr.world_from_ego)
        log.sweep(fr.points, stream.last_sweep.ground, stream.last_sweep.prefilter.keep)
        log.grid(grid)
        if self.want_map:
            try:
                layers = self.src.map_raster(self.scene, fr.world_from_ego, self.grid_spec)
                if layers is not None:
                    log.map(layers)
            except SourceError as e:              # noted once, then the map is left out
                self.notes.append(f"{e}: map not logged")
                self.want_map = False
        for rec in self.cameras.due(fr.timestamp_us):
            log.at(rec.timestamp_us * 1e-6)
            log.camera(rec.channel, encoded=rec.data, path=rec.path or None)
        for box_set in self.boxes.due(fr.timestamp_us):
            log.at(box_set.timestamp_us * 1e-6)
            log.boxes(box_set)

    def close(self) -> None:
        self.log.close()


#: the entry-point group through which a model package offers forecasters to ``ogmkit replay``
FORECASTER_GROUP = "ogmkit.forecasters"


def _forecaster(model: str, threads: int | None, **kwargs):
    """A forecaster for ``model`` and its label, from the installed plugin (``lopr_models`` registers
    ``lopr_models.online:open_forecaster`` in the ``ogmkit.forecasters`` entry-point group). ogmkit
    itself never imports a model package or torch: the data side stays installable without them."""
    from importlib.metadata import entry_points
    plugins = sorted(entry_points(group=FORECASTER_GROUP), key=lambda e: e.name)
    if not plugins:
        raise ValueError(f"--model {model}: no forecaster is installed (entry points {FORECASTER_GROUP!r}); "
                         "install the model zoo: pip install 'ogmkit[models]'")
    return plugins[0].load()(model, threads=threads, **kwargs)


def replay_scene(spec: SourceSpec, scene: str, out: str | Path | None = None, model: str | None = None, *,
                 cfg: BuildConfig | None = None, samples: int = 1, observed: int = 5, rate_hz: float = 10.0,
                 horizon: int = 15, rerun: str | Path | None = None, max_sweeps: int | None = None,
                 cameras: bool = True, maps: bool = True, zoom: int = 2, seed: int = 0, threads: int | None = 1,
                 progress: Callable[[int, int], None] | None = None) -> ReplayReport:
    """Play ``scene`` through fusion (and forecasting with ``model``: a registered name, checkpoint or
    run directory) and report the per-sweep latencies; ``out``: a video, ``rerun``: a ``.rrd``.
    ``threads``: torch's thread count for the forecaster (1: the loop on one core, as a vehicle would
    pin it and as ``benchmarks/stream.py`` measures; ``None`` leaves torch's setting)."""
    from .viz import GridPainter
    cfg = cfg or BuildConfig()
    src = open_source(spec)
    info = src.scene_info(scene)
    n = info.n_frames if max_sweeps is None else min(info.n_frames, int(max_sweeps))
    resets: list = []
    stream = OccupancyStream.from_build_config(cfg, on_reset=resets.append)
    fc, label = (None, "") if model is None else _forecaster(model, threads, observed=observed, rate_hz=rate_hz,
                                                             samples=samples, horizon=horizon, seed=seed,
                                                             grid=cfg.grid)
    painter = GridPainter(cfg.grid, zoom)
    video = _VideoSink(Path(out), info.rate_hz or rate_hz) if out else None
    rec = _SceneRecorder(rerun, src, scene, info, cfg, cameras, maps, fc is not None) if rerun is not None else None
    fusion_s, forecast_s = [], []
    latest, made_at, t0_s, last_fc_ms = None, None, None, None
    frames = itertools.islice(src.frames(scene), n)
    first = next(frames, None)
    if first is not None:
        stream.warm_up(first.sensor_origin[:2])
    try:
        for i, fr in enumerate(itertools.chain([first] if first is not None else [], frames)):
            t = fr.timestamp_us * 1e-6
            t0_s = t if t0_s is None else t0_s
            a = time.perf_counter()
            grid = stream.push(fr.points, fr.world_from_ego, t, sensor_xy=fr.sensor_origin[:2])
            fusion_s.append(time.perf_counter() - a)
            if fc is not None:
                if resets and resets[-1].timestamp == t:
                    fc.reset()                       # the grid restarted: so does the window
                a = time.perf_counter()
                res = fc.push(grid, t, ego_pose=fr.world_from_ego)
                if res is not None:
                    forecast_s.append(time.perf_counter() - a)
                    latest, made_at, last_fc_ms = res[0], t, forecast_s[-1] * 1e3
            if rec is not None:
                rec.sweep(fr, stream, grid)
                if made_at == t:
                    rec.log.forecast(t, fc.period_s, latest)
            if video is not None:
                video.add(_panel_frame(painter, grid, latest, 1.0 / rate_hz, t - t0_s,
                                       None if made_at is None else made_at - t0_s, fusion_s[-1] * 1e3, last_fc_ms))
            if progress is not None:
                progress(i + 1, n)
    finally:
        for sink in (video, rec):
            if sink is not None:
                sink.close()
    return ReplayReport(scene, len(fusion_s), len(forecast_s), latency_summary(fusion_s), latency_summary(forecast_s),
                        resets, label, str(out) if out else None, str(rerun) if rerun else None,
                        rec.notes if rec is not None else [])
