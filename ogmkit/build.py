"""Scene -> arrays pipeline and the executors that run it over a dataset.

:func:`build_scene` is a pure function from (source spec, scene name, build config) to the scene's
arrays and attributes; :func:`run_scene` wraps it, writes the scene atomically and turns every error
into a failed-scene record, so one bad scene never spoils a build. :func:`build_store` runs
``run_scene`` over the scenes through an executor (local processes, or a Dask cluster), skipping
scenes that are already complete, so a killed build resumes where it stopped.
"""
from __future__ import annotations

import gc
import os
import shutil
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from .geometry import se2
from .grid import GridSpec
from .schema import CAMERA_SIZE, DEFAULT_CAMERA_CODEC, DEFAULT_CAMERA_QUALITY, MAP_LAYERS, encode_ogm
from .sources.base import SourceError, SourceSpec


@dataclass(frozen=True)
class BuildConfig:
    """How OGMs are made. Saved in every scene's ``build_config`` attribute."""

    grid_shape: tuple = (128, 128)
    resolution_m: float = 1.0 / 3.0
    fusion: str = "ds"               #: "ds" (Dempster-Shafer) or "logodds"
    ground: str = "radial"           #: "radial" or "ransac"
    free_missing: bool = False       #: directions without a return count as free to the border
    mark_ego: bool = False           #: mark the ego footprint occupied
    cameras: bool = True
    maps: bool = True
    camera_size: int = CAMERA_SIZE
    camera_codec: str = DEFAULT_CAMERA_CODEC   #: jpeg | webp | avif (lossy), png | zstd (lossless)
    camera_quality: int = DEFAULT_CAMERA_QUALITY  #: 1-100, for the lossy codecs

    @property
    def grid(self) -> GridSpec:
        return GridSpec(shape=tuple(self.grid_shape), resolution_m=self.resolution_m)

    def to_json(self) -> dict:
        d = asdict(self)
        d["grid_shape"] = list(self.grid_shape)
        return d


@dataclass
class SceneResult:
    name: str
    arrays: dict
    attrs: dict


@dataclass
class SceneReport:
    name: str
    status: str                  #: built | skipped | failed
    frames: int = 0
    seconds: float = 0.0
    message: str = ""
    notes: list = field(default_factory=list)
    threads: dict = field(default_factory=dict)   #: thread pools the building process ran with (numba, blas)
    peak_rss_mb: float = 0.0     #: peak resident memory of the building process so far (:func:`peak_rss_mb`)


_SOURCES: dict = {}


def open_source(spec: SourceSpec):
    """The source for ``spec``, opened once per process (the nuScenes devkit loads its tables once)."""
    if spec not in _SOURCES:
        _SOURCES.clear()                     # one dataset per process at a time
        _SOURCES[spec] = _new_source(spec)
    return _SOURCES[spec]


def _new_source(spec: SourceSpec):
    if spec.kind == "nuscenes":
        from .sources.nuscenes import NuScenesSource
        return NuScenesSource(spec)
    if spec.kind == "waymo":
        from .sources.waymo import WaymoSource
        return WaymoSource(spec)
    raise ValueError(f"unknown source kind {spec.kind!r}")


def _planar(T: np.ndarray) -> tuple[float, float, float]:
    return float(T[0, 3]), float(T[1, 3]), float(np.arctan2(T[1, 0], T[0, 0]))


def prev_from_curr_se2(prev: tuple, cur: tuple) -> np.ndarray:
    """3x3 planar transform taking current-ego (x, y, 1) into the previous ego frame."""
    x0, y0, a0 = prev
    x1, y1, a1 = cur
    c, s = np.cos(a0), np.sin(a0)
    dx, dy = x1 - x0, y1 - y0
    return se2(c * dx + s * dy, -s * dx + c * dy, a1 - a0)


def decode_image(rec, size: int) -> np.ndarray:
    """Decode one camera image to (3, size, size) uint8, letting JPEG decode at reduced scale."""
    from PIL import Image
    import io
    src = io.BytesIO(rec.data) if rec.data is not None else rec.path
    try:
        with Image.open(src) as im:
            im.draft("RGB", (size, size))      # DCT-domain downscale (1/2, 1/4, 1/8) when possible
            im = im.convert("RGB").resize((size, size), Image.BILINEAR)
            return np.asarray(im).transpose(2, 0, 1).copy()
    except FileNotFoundError:
        raise SourceError(f"missing camera file {rec.path}") from None
    except OSError as e:
        raise SourceError(f"camera file {rec.path or rec.channel}: cannot be decoded ({e})") from None


def _cameras(src, scene: str, timestamps: np.ndarray, size: int) -> tuple[dict | None, list[str]]:
    records = src.camera_records(scene)
    if not records:
        return None, ["no camera data: camera absent"]
    channels = list(records)
    n_ct = max(len(r) for r in records.values())
    imgs = np.zeros((n_ct, len(channels), 3, size, size), np.uint8)
    cts = np.zeros((n_ct, len(channels)), np.int64)
    index = np.zeros((len(timestamps), len(channels)), np.int32)
    K = np.zeros((len(channels), 3, 3), np.float32)
    E = np.zeros((len(channels), 4, 4), np.float64)
    for c, ch in enumerate(channels):
        recs = records[ch]
        if not recs:
            return None, [f"camera {ch} has no images: camera absent"]
        for k, rec in enumerate(recs):
            try:
                imgs[k, c] = decode_image(rec, size)
            except SourceError as e:
                return None, [f"{e}: camera absent"]
            cts[k, c] = rec.timestamp_us
        for k in range(len(recs), n_ct):           # a channel with fewer images repeats its last one
            imgs[k, c] = imgs[len(recs) - 1, c]
            cts[k, c] = recs[-1].timestamp_us
        ts = np.array([r.timestamp_us for r in recs])
        j = np.clip(np.searchsorted(ts, timestamps), 1, len(ts) - 1) if len(ts) > 1 else np.zeros(len(timestamps), int)
        if len(ts) > 1:
            j = np.where(np.abs(ts[j - 1] - timestamps) <= np.abs(ts[j] - timestamps), j - 1, j)
        index[:, c] = j
        r0 = recs[0]
        S = np.diag([size / r0.width, size / r0.height, 1.0])
        K[c] = (S @ r0.intrinsic).astype(np.float32)
        E[c] = r0.ego_from_camera
    arrays = dict(camera=imgs, camera_timestamp=cts, camera_index=index, camera_intrinsic=K, camera_extrinsic=E)
    return dict(arrays=arrays, channels=channels), []


def _source_of(job):
    """The source a job reads: a :class:`SceneDescriptor` needs no tables, a spec opens the dataset."""
    from .sources.descriptor import DescriptorSource, SceneDescriptor
    return DescriptorSource(job) if isinstance(job, SceneDescriptor) else open_source(job)


def build_scene(spec, scene: str, cfg: BuildConfig, progress: Callable | None = None) -> SceneResult:
    """The scene's arrays: fused OGMs for every LiDAR frame, poses, timestamps, cameras, maps.
    ``spec``: the dataset's :class:`SourceSpec`, or the scene's
    :class:`~ogmkit.sources.descriptor.SceneDescriptor` (what parallel builds ship to workers)."""
    from .occupancy import OccupancyFusion, measure_sweep
    src = _source_of(spec)
    info = src.scene_info(scene)
    grid = cfg.grid
    fusion = OccupancyFusion(grid=grid, model=cfg.fusion)
    n = info.n_frames
    ogm = np.zeros((n, *grid.shape), np.uint8)
    poses = np.zeros((n, 4, 4))
    ts = np.zeros(n, np.int64)
    tokens, key = [], np.zeros(n, bool)
    notes = list(info.notes)
    want_map = cfg.maps and info.has_map
    maps = np.zeros((n, len(MAP_LAYERS), *grid.shape), np.uint8) if want_map else None
    prev = None
    invalid = 0
    i = -1
    for i, fr in enumerate(src.frames(scene)):
        m = measure_sweep(fr.points, fr.sensor_origin[:2], grid, ground_method=cfg.ground,
                          free_missing=cfg.free_missing, mark_ego=cfg.mark_ego)
        cur = _planar(fr.world_from_ego)
        p = fusion.update(m.measurement, None if prev is None else prev_from_curr_se2(prev, cur))
        prev = cur
        ogm[i] = encode_ogm(p)
        poses[i] = fr.world_from_ego
        ts[i] = fr.timestamp_us
        tokens.append(fr.token)
        key[i] = fr.is_keyframe
        invalid += fr.invalid_points + m.prefilter.n_nonfinite
        if want_map:
            try:
                maps[i] = src.map_raster(scene, fr.world_from_ego, grid)
            except SourceError as e:
                notes.append(f"{e}: map absent")
                want_map, maps = False, None
        if progress is not None:
            progress(i + 1, n)
    if i + 1 != n:
        raise SourceError(f"scene {scene}: expected {n} LiDAR frames, read {i + 1}")
    if invalid:
        notes.append(f"{invalid} NaN/inf LiDAR points dropped")
    arrays = dict(ogm=ogm, ego_pose=poses, timestamp=ts, token=np.array(tokens, dtype=str), is_keyframe=key)
    modalities = dict(ogm=True, map=bool(want_map), camera=False)
    channels = []
    if want_map:
        arrays["map"] = maps
    if cfg.cameras and info.camera_channels:
        cams, cam_notes = _cameras(src, scene, ts, cfg.camera_size)
        notes += cam_notes
        if cams is not None:
            arrays.update(cams["arrays"])
            modalities["camera"] = True
            channels = cams["channels"]
    elif cfg.cameras:
        notes.append("no camera channels: camera absent")
    rate = float(1e6 / np.median(np.diff(ts))) if n > 1 else 0.0
    attrs = dict(location=info.location, source=src.spec.kind, rate_hz=round(rate, 3), modalities=modalities,
                 build_config=cfg.to_json(), notes=notes, camera_channels=channels,
                 map_layers=list(MAP_LAYERS) if want_map else [])
    return SceneResult(name=scene, arrays=arrays, attrs=attrs)


def run_scene(spec: SourceSpec, scene: str, cfg: BuildConfig, store_path: str,
              progress: Callable | None = None) -> SceneReport:
    """Build and write one scene; never raises for bad input (the report says what failed)."""
    from .store import write_scene_arrays
    t0 = time.perf_counter()
    if progress is not None:
        progress(scene, 0, 1)
    try:
        res = build_scene(spec, scene, cfg, None if progress is None else (lambda d, n: progress(scene, d, n)))
        write_scene_arrays(store_path, scene, res.arrays, res.attrs, cfg.camera_codec, cfg.camera_quality)
        return SceneReport(scene, "built", frames=int(res.arrays["ogm"].shape[0]),
                           seconds=time.perf_counter() - t0, notes=res.attrs["notes"], threads=thread_counts(),
                           peak_rss_mb=peak_rss_mb())
    except SourceError as e:
        return SceneReport(scene, "failed", seconds=time.perf_counter() - t0, message=str(e))
    except Exception as e:  # noqa: BLE001 - a bug or an unforeseen fault must not stop other scenes
        tb = traceback.format_exc(limit=3)
        return SceneReport(scene, "failed", seconds=time.perf_counter() - t0,
                           message=f"scene {scene}: {type(e).__name__}: {e}\n{tb}")


# ---------------------------------------------------------------------- executors
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:                       # not Linux
        return os.cpu_count() or 1


def peak_rss_mb() -> float:
    """Peak resident memory of this process since it started (Linux ``VmHWM``; ``ru_maxrss``, which
    a child can inherit from its parent at fork, elsewhere)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def thread_counts() -> dict:
    """The thread pools this process runs with: Numba's and the largest BLAS / OpenMP pool."""
    out = {}
    try:
        import numba
        out["numba"] = int(numba.get_num_threads())
    except ImportError:
        pass
    try:
        from threadpoolctl import threadpool_info
        out["blas"] = max((int(p["num_threads"]) for p in threadpool_info()), default=1)
    except ImportError:
        pass
    return out


def load_kernels() -> None:
    """Load every compiled kernel a build runs (from Numba's cache, or compile it) by building a
    two-point sweep into a tiny grid: the one-off cost a process pays before its first frame."""
    from .occupancy import OccupancyFusion, measure_sweep
    g = GridSpec(shape=(8, 8), resolution_m=1.0)
    m = measure_sweep(np.array([[1.0, 0.0, 0.5], [2.0, 1.0, -1.7]], np.float32), np.zeros(2), g)
    fusion = OccupancyFusion(grid=g)
    fusion.update(m.measurement)
    encode_ogm(fusion.update(m.measurement, se2(0.5, 0.0, 0.1)))


def _preload_for_fork() -> None:
    """What a forked worker should inherit instead of redoing: the compiled kernels and the Zarr
    modules (0.3 s and 0.2 s of CPU per worker otherwise). Then ``gc.freeze()``, as the ``gc`` docs
    advise before a fork: the inherited objects leave the collector's generations, so a worker's
    collections neither touch nor copy their pages. The caller unfreezes once the workers exist.
    Zarr is only imported here; its IO thread starts with the first store access, after the fork."""
    load_kernels()
    from .store import load_codecs
    load_codecs()
    gc.freeze()


def _worker_start(threads: int) -> None:
    """A build worker's one-off start-up: cap its thread pools, load the compiled kernels."""
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(threads)
    except ImportError:
        pass
    import numba
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    load_kernels()


def default_start_method() -> str:
    """``fork`` where the platform has it (Linux): a worker forked from the process that loaded the
    build's modules and kernels starts in milliseconds and shares those pages instead of paying
    about 0.8 s of CPU for its own imports; ``spawn`` elsewhere (macOS, Windows), or when
    ``OGMKIT_START_METHOD`` says so."""
    import multiprocessing as mp
    import sys
    wanted = os.environ.get("OGMKIT_START_METHOD")
    if wanted:
        if wanted not in mp.get_all_start_methods():
            raise ValueError(f"OGMKIT_START_METHOD={wanted!r}: not one of {', '.join(mp.get_all_start_methods())}")
        return wanted
    return "fork" if sys.platform.startswith("linux") and "fork" in mp.get_all_start_methods() else "spawn"


class LocalExecutor:
    """Scenes in-process (workers=1) or in a pool of local processes.

    Each worker runs ``threads`` threads per pool (default: the cores this process may use divided
    by the workers, at least 1), so workers x threads never oversubscribe the cores; the limits are
    in the workers' environment from their start (BLAS libraries read them when they load) and are
    set again with threadpoolctl. :meth:`start` spawns the workers and pays their start-up (imports,
    the compiled kernels) while the main process indexes the dataset.
    """

    def __init__(self, workers: int = 1, threads: int | None = None, start_method: str | None = None):
        self.workers = max(1, int(workers))
        self.threads = max(1, int(threads)) if threads else max(1, available_cores() // self.workers)
        self.start_method = start_method or default_start_method()
        self._pool = None

    def start(self) -> "LocalExecutor":
        if self.workers == 1 or self._pool is not None:
            return self
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        forking = self.start_method == "fork"
        if forking:
            _preload_for_fork()
        saved = {k: os.environ.get(k) for k in THREAD_ENV}
        os.environ.update({k: str(self.threads) for k in THREAD_ENV})
        try:                                     # children copy the environment at start
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context(self.start_method),
                                             initializer=_worker_start, initargs=(self.threads,))
            for _ in range(self.workers):
                self._pool.submit(int)           # starts the workers now (a fork pool starts them all at once)
        finally:
            if forking:
                gc.unfreeze()
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        return self

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def map_unordered(self, fn, jobs: list[tuple]) -> Iterable:
        if self.workers == 1:
            for job in jobs:
                yield fn(*job)
            return
        from concurrent.futures import as_completed
        self.start()
        futs = [self._pool.submit(fn, *job) for job in jobs]
        for f in as_completed(futs):
            yield f.result()


class DaskExecutor:
    """Scenes on a Dask distributed cluster (the store path must be visible to the workers)."""

    def __init__(self, scheduler: str | None = None, client=None):
        if client is None:
            from ._optional import optional_import
            distributed = optional_import("distributed")
            client = distributed.Client(scheduler)
        self.client = client

    def map_unordered(self, fn, jobs: list[tuple]) -> Iterable:
        from distributed import as_completed
        futs = [self.client.submit(fn, *job, pure=False) for job in jobs]
        for f in as_completed(futs):
            yield f.result()


def _damaged_scenes(out: Path, cfg: BuildConfig, names: set[str], explicit: bool) -> set[str]:
    """Complete scenes to redo: those whose files disagree with their manifest (sizes; for scenes
    named explicitly also the checksums, which reads their bytes). The damaged copy is removed."""
    from .integrity import checksum_faults
    from .store import scene_faults

    damaged = set()
    for name in sorted(names):
        faults = scene_faults(out, name, cfg.grid.shape)
        if not faults and explicit:
            faults = checksum_faults(out / "scenes" / name)
        if faults:
            damaged.add(name)
            shutil.rmtree(out / "scenes" / name)
    return damaged


def _jobs(src, spec: SourceSpec, scenes: list[str], in_process: bool) -> list[tuple]:
    """``(scene, job)`` pairs, largest first (so the last worker does not idle at the end): the
    scene's descriptor where the source makes them and the work leaves this process, else the spec."""
    if in_process or not hasattr(src, "describe"):
        return [(s, spec) for s in scenes]
    jobs = []
    for s in scenes:
        try:
            jobs.append((s, src.describe(s)))
        except SourceError:
            jobs.append((s, spec))                 # the worker reports the fault, naming the file
    return sorted(jobs, key=lambda sj: -getattr(sj[1], "work", 0))


def _caller_thread_pools_kept():
    """Numba's parallel kernels set the thread count of the OpenMP runtime they share with torch
    (one libgomp): an in-process build would leave a caller's torch at every core. threadpoolctl
    puts each pool's count back on exit."""
    import contextlib
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=None)


def build_store(spec: SourceSpec, out: str | Path, cfg: BuildConfig, scenes: list[str] | None = None,
                executor=None, overwrite: bool = False, on_report: Callable | None = None,
                frame_progress: Callable | None = None) -> list[SceneReport]:
    """Build (or resume) a store. Returns one report per requested scene."""
    out = Path(out)
    executor = executor or LocalExecutor(1)
    owned = isinstance(executor, LocalExecutor) and executor._pool is None
    if hasattr(executor, "start"):
        executor.start()                         # workers start up while the dataset is indexed
    try:
        with _caller_thread_pools_kept():
            return _build(spec, out, cfg, scenes, executor, overwrite, on_report, frame_progress)
    finally:
        if owned:
            executor.close()


def _build(spec: SourceSpec, out: Path, cfg: BuildConfig, scenes, executor, overwrite: bool, on_report,
           frame_progress) -> list[SceneReport]:
    from .store import StoreLock, clean_partials, complete_scenes, consolidate, create_or_open
    src = open_source(spec)
    available = src.scenes()
    explicit = scenes is not None
    if scenes is None:
        scenes = available
    missing = [s for s in scenes if s not in available]
    reports = [SceneReport(s, "failed", message=f"scene {s} is not in the dataset") for s in missing]
    todo_all = [s for s in scenes if s in available]
    with StoreLock(out):
        create_or_open(out, cfg.grid, spec.kind, overwrite=overwrite)
        clean_partials(out)
        complete = set(complete_scenes(out))
        done = complete - _damaged_scenes(out, cfg, complete & set(todo_all), explicit=explicit)
        todo = []
        for s in todo_all:
            if s in done:
                rep = SceneReport(s, "skipped", message="already complete")
                reports.append(rep)
                if on_report:
                    on_report(rep)
            else:
                todo.append(s)
        in_process = isinstance(executor, LocalExecutor) and executor.workers == 1
        extra = (frame_progress,) if in_process and frame_progress is not None else ()
        for rep in executor.map_unordered(run_scene, [(job, s, cfg, str(out)) + extra
                                                      for s, job in _jobs(src, spec, todo, in_process)]):
            reports.append(rep)
            if rep.status == "built":
                consolidate(out)
            if on_report:
                on_report(rep)
        consolidate(out)
    order = {s: i for i, s in enumerate(scenes)}
    reports.sort(key=lambda r: order.get(r.name, 0))
    return reports


def summary_dict(reports: list[SceneReport]) -> dict:
    return dict(built=sum(r.status == "built" for r in reports), skipped=sum(r.status == "skipped" for r in reports),
                failed=sum(r.status == "failed" for r in reports), frames=sum(r.frames for r in reports),
                seconds=round(sum(r.seconds for r in reports), 2))
