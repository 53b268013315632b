"""``ogmkit build``: datasets -> a validated L-OGM Zarr store."""
from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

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


def run_build(kind: str, dataroot: Path, version: str, out: Path, split: Optional[str], scenes: Optional[list[str]],
              cells: int, resolution: float, fusion: Fusion, ground: Ground, free_missing: bool, cameras: bool,
              maps: bool, workers: int, executor: ExecutorKind, scheduler: Optional[str], overwrite: bool) -> None:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from ..build import BuildConfig, DaskExecutor, LocalExecutor, build_store, summary_dict
    from ..sources.base import SourceError, SourceSpec
    from ..splits import scenes_of_split
    from ..store import StoreLocked

    console = Console(stderr=True)
    spec = SourceSpec(kind, str(dataroot), version)
    cfg = BuildConfig(grid_shape=(cells, cells), resolution_m=resolution, fusion=fusion.value, ground=ground.value,
                      free_missing=free_missing, cameras=cameras, maps=maps)
    try:
        from ..build import open_source
        available = open_source(spec).scenes()
    except SourceError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    wanted = list(scenes or [])
    if split:
        try:
            wanted += scenes_of_split(split, kind, available)
        except ValueError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2)
    ex = DaskExecutor(scheduler) if executor == ExecutorKind.dask else LocalExecutor(workers)
    target = wanted or available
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

        try:
            reports = build_store(spec, out, cfg, scenes=target, executor=ex, overwrite=overwrite,
                                  on_report=on_report, frame_progress=frame_progress)
        except StoreLocked as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(3)
        except SourceError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2)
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
    dataroot: Annotated[Path, typer.Option(help="nuScenes dataroot (the folder holding the version folder).")],
    out: Annotated[Path, typer.Option(help="Zarr store to write or resume.")],
    version: Annotated[str, typer.Option(help="Version folder: v1.0-mini, v1.0-trainval, v1.0-synth, ...")] = "v1.0-trainval",
    split: Annotated[Optional[str], typer.Option(help="A split of ogmkit/manifests/ (train, val, mini_train, ...) or a file of scene names.")] = None,
    scenes: Annotated[Optional[list[str]], typer.Option("--scene", help="Scene names (repeatable).")] = None,
    cells: Annotated[int, typer.Option(help="Grid cells per side.")] = 128,
    resolution: Annotated[float, typer.Option(help="Cell size in metres.")] = 1.0 / 3.0,
    fusion: Annotated[Fusion, typer.Option(help="Fusion model.")] = Fusion.ds,
    ground: Annotated[Ground, typer.Option(help="Ground segmentation method.")] = Ground.radial,
    free_missing: Annotated[bool, typer.Option(help="Directions without a return are free to the border.")] = False,
    cameras: Annotated[bool, typer.Option("--cameras/--no-cameras", help="Store the six cameras (224 x 224).")] = True,
    maps: Annotated[bool, typer.Option("--maps/--no-maps", help="Store the map raster.")] = True,
    workers: Annotated[int, typer.Option(min=1, help="Local worker processes.")] = 1,
    executor: Annotated[ExecutorKind, typer.Option(help="local processes or a Dask cluster.")] = ExecutorKind.local,
    scheduler: Annotated[Optional[str], typer.Option(help="Dask scheduler address (with --executor dask).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Discard what the store holds and rebuild.")] = False,
):
    """Build a store from a nuScenes dataroot. Complete scenes are skipped: rerun to resume."""
    run_build("nuscenes", dataroot, version, out, split, scenes, cells, resolution, fusion, ground, free_missing,
              cameras, maps, workers, executor, scheduler, overwrite)


@app.command("waymo")
def waymo(
    dataroot: Annotated[Path, typer.Option(help="Waymo v2 root: holds <split>/<component>/<segment>.parquet.")],
    out: Annotated[Path, typer.Option(help="Zarr store to write or resume.")],
    split: Annotated[str, typer.Option(help="Split folder: training, validation, testing (\"\" if dataroot is the split).")] = "training",
    segments: Annotated[Optional[list[str]], typer.Option("--segment", help="Segment context names (repeatable).")] = None,
    scene_list: Annotated[Optional[str], typer.Option("--scene-list", help="A file of segment names.")] = None,
    cells: Annotated[int, typer.Option(help="Grid cells per side.")] = 128,
    resolution: Annotated[float, typer.Option(help="Cell size in metres.")] = 1.0 / 3.0,
    fusion: Annotated[Fusion, typer.Option(help="Fusion model.")] = Fusion.ds,
    ground: Annotated[Ground, typer.Option(help="Ground segmentation method.")] = Ground.radial,
    free_missing: Annotated[bool, typer.Option(help="Directions without a return are free to the border.")] = False,
    cameras: Annotated[bool, typer.Option("--cameras/--no-cameras", help="Store the five cameras (224 x 224).")] = True,
    maps: Annotated[bool, typer.Option("--maps/--no-maps", help="Store map rasters where the data has them.")] = True,
    workers: Annotated[int, typer.Option(min=1, help="Local worker processes.")] = 1,
    executor: Annotated[ExecutorKind, typer.Option(help="local processes or a Dask cluster.")] = ExecutorKind.local,
    scheduler: Annotated[Optional[str], typer.Option(help="Dask scheduler address (with --executor dask).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Discard what the store holds and rebuild.")] = False,
):
    """Build a store from Waymo Open Dataset v2 Parquet (pyarrow only). Scenes are segments."""
    run_build("waymo", dataroot, split, out, scene_list, segments, cells, resolution, fusion, ground, free_missing,
              cameras, maps, workers, executor, scheduler, overwrite)
