"""``ogmkit build``: datasets -> a validated L-OGM Zarr store."""
from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from ..schema import CAMERA_CODECS, DEFAULT_CAMERA_CODEC, DEFAULT_CAMERA_QUALITY

app = typer.Typer(help="Build aligned OGM / camera / map sequences into a Zarr store.", no_args_is_help=True)


class Fusion(str, Enum):
    ds = "ds"
    logodds = "logodds"


class Ground(str, Enum):
    radial = "radial"
    ransac = "ransac"


class ExecutorKind(str, Enum):
    local = "local"
    dask = "dask"


CameraCodec = Enum("CameraCodec", {c: c for c in CAMERA_CODECS}, type=str)   #: the build's codecs (ogmkit.schema)


CAMERA_CODEC_HELP = ("How camera images are stored: jpeg, webp, avif (lossy, at --camera-quality), png or zstd "
                     "(lossless; zstd: raw pixels). See docs/store.md, Camera images.")


#: where a build looks when --dataroot is not given (the last: the devkit's own ``NuScenes(dataroot=)`` default)
NUSCENES_ENV = "NUSCENES_DATAROOT"
WAYMO_ENV = "WAYMO_DATAROOT"
NUSCENES_DEVKIT_DATAROOT = "/data/sets/nuscenes"


def fail(message: str, code: int = 2):
    """One line ``error: ...`` on stderr and exit ``code`` (2: bad input or usage)."""
    typer.echo(f"error: {' '.join(str(message).split())}", err=True)
    raise typer.Exit(code)


def check_numbers(cells: int, resolution: float, workers: int, camera_quality: int = DEFAULT_CAMERA_QUALITY) -> None:
    """Reject numeric options that cannot make a grid or a pool, before anything is opened or created."""
    import math
    if cells < 1:
        fail(f"--cells must be a positive number of cells per side, got {cells}")
    if not (math.isfinite(resolution) and resolution > 0):
        fail(f"--resolution must be a positive, finite cell size in metres, got {resolution}")
    if workers < 1:
        fail(f"--workers must be at least 1, got {workers}")
    if not 1 <= camera_quality <= 100:
        fail(f"--camera-quality must be 1-100, got {camera_quality}")


def check_out(out: Path) -> None:
    """``--out`` must be a folder (a store) or not exist yet; an existing file is never touched."""
    if out.exists() and not out.is_dir():
        fail(f"--out {out} exists and is not a folder (a Zarr store is a folder); choose another path")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                fail(f"--out {out}: {parent} is a file, not a folder; choose another path")
            break


def _no_dataroot(kind: str, looked: str) -> None:
    fail(f"no {'nuScenes' if kind == 'nuscenes' else 'Waymo v2'} dataroot: {looked}; pass --dataroot DIR, or make "
         f"a synthetic one with: ogmkit synth {kind} --out DIR")


def resolve_nuscenes(dataroot: Optional[Path], version: Optional[str]) -> tuple[Path, str]:
    """``--dataroot`` (else ``$NUSCENES_DATAROOT``, else the devkit's ``/data/sets/nuscenes``) and
    ``--version`` (else the one folder of nuScenes tables found there)."""
    import os

    from ..sources.nuscenes import table_versions
    if dataroot is None:
        env = os.environ.get(NUSCENES_ENV, "")
        if env:
            dataroot = Path(env)
            if not dataroot.is_dir():
                why = "is not a folder" if dataroot.exists() else "does not exist"
                _no_dataroot("nuscenes", f"--dataroot not given, ${NUSCENES_ENV}={env} {why}")
        else:
            dataroot = Path(NUSCENES_DEVKIT_DATAROOT)
            if not dataroot.is_dir():
                _no_dataroot("nuscenes", f"--dataroot not given, ${NUSCENES_ENV} is not set, and the devkit "
                                         f"default {NUSCENES_DEVKIT_DATAROOT} does not exist")
    elif not dataroot.exists():
        _no_dataroot("nuscenes", f"--dataroot {dataroot} does not exist")
    if version is None and dataroot.is_dir():
        found = table_versions(dataroot)
        if len(found) == 1:
            version = found[0]
        elif found:
            fail(f"{dataroot} holds several nuScenes versions ({', '.join(found)}); choose one with --version")
        else:
            fail(f"{dataroot} holds no folder of nuScenes tables (a version folder such as v1.0-mini with "
                 f"scene.json); pass --dataroot DIR, or make a synthetic one with: ogmkit synth nuscenes --out DIR")
    return dataroot, version or ""


def resolve_waymo(dataroot: Optional[Path]) -> Path:
    """``--dataroot``, else ``$WAYMO_DATAROOT``."""
    import os
    if dataroot is not None:
        if not dataroot.exists():
            _no_dataroot("waymo", f"--dataroot {dataroot} does not exist")
        return dataroot
    env = os.environ.get(WAYMO_ENV, "")
    if not env:
        _no_dataroot("waymo", f"--dataroot not given and ${WAYMO_ENV} is not set")
    if not Path(env).is_dir():
        why = "is not a folder" if Path(env).exists() else "does not exist"
        _no_dataroot("waymo", f"--dataroot not given, ${WAYMO_ENV}={env} {why}")
    return Path(env)


def run_build(kind: str, dataroot: Path, version: str, out: Path, split: Optional[str], scenes: Optional[list[str]],
              cells: int, resolution: float, fusion: Fusion, ground: Ground, free_missing: bool, cameras: bool,
              maps: bool, workers: int, executor: ExecutorKind, scheduler: Optional[str], overwrite: bool,
              camera_codec: CameraCodec = CameraCodec(DEFAULT_CAMERA_CODEC),
              camera_quality: int = DEFAULT_CAMERA_QUALITY) -> None:
    """Validate every option, then open the source, then build. Bad input is one ``error:`` line, exit 2."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from ..build import BuildConfig, DaskExecutor, LocalExecutor, build_store, open_source, summary_dict
    from ..schema import SchemaError
    from ..sources.base import SourceError, SourceSpec
    from ..splits import scenes_of_split
    from ..store import StoreLocked

    console = Console(stderr=True)
    spec = SourceSpec(kind, str(dataroot), version)
    cfg = BuildConfig(grid_shape=(cells, cells), resolution_m=resolution, fusion=fusion.value, ground=ground.value,
                      free_missing=free_missing, cameras=cameras, maps=maps, camera_codec=camera_codec.value,
                      camera_quality=camera_quality)
    try:
        available = open_source(spec).scenes()
    except (SourceError, ImportError) as e:
        fail(e)
    if not available:
        fail(f"{dataroot}: the dataset holds no scenes")
    wanted = list(scenes or [])
    if split:
        try:
            wanted += scenes_of_split(split, kind, available)
        except ValueError as e:
            fail(e)
    try:
        ex = DaskExecutor(scheduler) if executor == ExecutorKind.dask else LocalExecutor(workers)
    except (ImportError, OSError) as e:      # no `dist` extra, or no scheduler at that address
        fail(f"--executor dask: {e}")
    target = wanted or available
    if isinstance(ex, LocalExecutor):
        ex.start()                           # workers fork before the progress display starts its thread
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console) as prog:
        overall = prog.add_task("scenes", total=len(target))
        frames_task = {}

        def on_report(rep):
            prog.advance(overall)
            style = {"built": "green", "skipped": "cyan", "failed": "red"}[rep.status]
            prog.console.print(f"[{style}]{rep.status:7s}[/{style}] {rep.name} {rep.frames} frames "
                               f"{rep.seconds:.1f} s")

        def frame_progress(scene, done, total):
            if scene not in frames_task:
                frames_task[scene] = prog.add_task(f"  {scene}", total=total)
            prog.update(frames_task[scene], completed=done, total=total)

        error = None
        try:
            reports = build_store(spec, out, cfg, scenes=target, executor=ex, overwrite=overwrite,
                                  on_report=on_report, frame_progress=frame_progress)
        except StoreLocked as e:
            error = (e, 3)
        except (SourceError, SchemaError) as e:
            error = (e, 2)
        except OSError as e:                 # e.g. no permission to create the store
            error = (f"{out}: cannot write the store ({e.strerror or e}"
                     f"{': ' + e.filename if e.filename else ''})", 2)
        finally:
            if isinstance(ex, LocalExecutor):
                ex.close()
        if error is not None:
            prog.live.transient = True       # a refused build leaves its error line alone, no empty bars
    if error is not None:
        fail(*error)
    table = Table(title=f"ogmkit build {kind} -> {out}")
    for col in ("scene", "status", "frames", "seconds", "message"):
        table.add_column(col)
    for r in reports:
        table.add_row(r.name, r.status, str(r.frames), f"{r.seconds:.1f}", (r.message or "; ".join(r.notes))[:120])
    s = summary_dict(reports)
    table.add_row("total", f"{s['built']} built, {s['skipped']} skipped, {s['failed']} failed", str(s["frames"]),
                  f"{s['seconds']:.1f}", "")
    Console().print(table)
    for r in reports:                       # full messages, never cropped by the table or the terminal
        if r.status == "failed":
            typer.echo(f"FAILED {r.name}: {r.message}", err=True)
        for note in r.notes:
            typer.echo(f"note {r.name}: {note}", err=True)
    if s["failed"]:
        raise typer.Exit(1)


@app.command("nuscenes")
def nuscenes(
    out: Annotated[Path, typer.Option(help="Zarr store (a folder) to write or resume.")],
    dataroot: Annotated[Optional[Path], typer.Option(
        help="nuScenes dataroot (the folder holding the version folder).",
        show_default=f"${NUSCENES_ENV}, else {NUSCENES_DEVKIT_DATAROOT}")] = None,
    version: Annotated[Optional[str], typer.Option(
        help="Version folder: v1.0-mini, v1.0-trainval, v1.0-synth, ...",
        show_default="the one folder of nuScenes tables (scene.json) in the dataroot")] = None,
    split: Annotated[Optional[str], typer.Option(help="A split of ogmkit/manifests/ (train, val, mini_train, ...) or a file of scene names.")] = None,
    scenes: Annotated[Optional[list[str]], typer.Option("--scene", help="Scene names (repeatable).")] = None,
    cells: Annotated[int, typer.Option(help="Grid cells per side (a positive integer).")] = 128,
    resolution: Annotated[float, typer.Option(help="Cell size in metres (positive, finite).",
                                              show_default="1/3")] = 1.0 / 3.0,
    fusion: Annotated[Fusion, typer.Option(help="Fusion model.")] = Fusion.ds,
    ground: Annotated[Ground, typer.Option(help="Ground segmentation method.")] = Ground.radial,
    free_missing: Annotated[bool, typer.Option(help="Directions without a return are free to the border.")] = False,
    cameras: Annotated[bool, typer.Option("--cameras/--no-cameras", help="Store the six cameras (224 x 224).")] = True,
    camera_codec: Annotated[CameraCodec, typer.Option(help=CAMERA_CODEC_HELP)] = CameraCodec(DEFAULT_CAMERA_CODEC),
    camera_quality: Annotated[int, typer.Option(help="Quality (1-100) of the lossy camera codecs.")] = DEFAULT_CAMERA_QUALITY,
    maps: Annotated[bool, typer.Option("--maps/--no-maps", help="Store the map raster.")] = True,
    workers: Annotated[int, typer.Option(help="Local worker processes (at least 1).")] = 1,
    executor: Annotated[ExecutorKind, typer.Option(help="local processes or a Dask cluster.")] = ExecutorKind.local,
    scheduler: Annotated[Optional[str], typer.Option(help="Dask scheduler address (with --executor dask).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Discard what the store holds and rebuild.")] = False,
):
    """Build a store from a nuScenes dataroot. Complete scenes are skipped: rerun to resume."""
    check_numbers(cells, resolution, workers, camera_quality)
    check_out(out)
    dataroot, version = resolve_nuscenes(dataroot, version)
    run_build("nuscenes", dataroot, version, out, split, scenes, cells, resolution, fusion, ground, free_missing,
              cameras, maps, workers, executor, scheduler, overwrite, camera_codec, camera_quality)


@app.command("waymo")
def waymo(
    out: Annotated[Path, typer.Option(help="Zarr store (a folder) to write or resume.")],
    dataroot: Annotated[Optional[Path], typer.Option(
        help="Waymo v2 root: holds <split>/<component>/<segment>.parquet.", show_default=f"${WAYMO_ENV}")] = None,
    split: Annotated[str, typer.Option(help="Split folder: training, validation, testing (\"\" if dataroot is the split).")] = "training",
    segments: Annotated[Optional[list[str]], typer.Option("--segment", help="Segment context names (repeatable).")] = None,
    scene_list: Annotated[Optional[str], typer.Option("--scene-list", help="A file of segment names.")] = None,
    cells: Annotated[int, typer.Option(help="Grid cells per side (a positive integer).")] = 128,
    resolution: Annotated[float, typer.Option(help="Cell size in metres (positive, finite).",
                                              show_default="1/3")] = 1.0 / 3.0,
    fusion: Annotated[Fusion, typer.Option(help="Fusion model.")] = Fusion.ds,
    ground: Annotated[Ground, typer.Option(help="Ground segmentation method.")] = Ground.radial,
    free_missing: Annotated[bool, typer.Option(help="Directions without a return are free to the border.")] = False,
    cameras: Annotated[bool, typer.Option("--cameras/--no-cameras", help="Store the five cameras (224 x 224).")] = True,
    camera_codec: Annotated[CameraCodec, typer.Option(help=CAMERA_CODEC_HELP)] = CameraCodec(DEFAULT_CAMERA_CODEC),
    camera_quality: Annotated[int, typer.Option(help="Quality (1-100) of the lossy camera codecs.")] = DEFAULT_CAMERA_QUALITY,
    maps: Annotated[bool, typer.Option("--maps/--no-maps", help="Store map rasters where the data has them.")] = True,
    workers: Annotated[int, typer.Option(help="Local worker processes (at least 1).")] = 1,
    executor: Annotated[ExecutorKind, typer.Option(help="local processes or a Dask cluster.")] = ExecutorKind.local,
    scheduler: Annotated[Optional[str], typer.Option(help="Dask scheduler address (with --executor dask).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Discard what the store holds and rebuild.")] = False,
):
    """Build a store from Waymo Open Dataset v2 Parquet (pyarrow only). Scenes are segments."""
    check_numbers(cells, resolution, workers, camera_quality)
    check_out(out)
    dataroot = resolve_waymo(dataroot)
    run_build("waymo", dataroot, split, out, scene_list, segments, cells, resolution, fusion, ground, free_missing,
              cameras, maps, workers, executor, scheduler, overwrite, camera_codec, camera_quality)
