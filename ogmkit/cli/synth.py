"""``ogmkit synth``: generate synthetic driving logs in real dataset formats."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(help="Generate a synthetic driving world in real dataset formats.", no_args_is_help=True)


@app.command("nuscenes")
def nuscenes(
    out: Annotated[Path, typer.Option("--out", help="Dataroot to write (a nuScenes v1.0 folder).")],
    scenes: Annotated[int, typer.Option(min=1, help="Number of scenes (round robin over the 4 map names).")] = 2,
    seconds: Annotated[float, typer.Option(min=0.5, help="Length of each scene in seconds.")] = 20.0,
    seed: Annotated[int, typer.Option(help="Seed: the same seed gives the same files.")] = 0,
    version: Annotated[str, typer.Option(help="Version folder name (NuScenes(version=...)).")] = "v1.0-synth",
    camera_hz: Annotated[float, typer.Option(help="Camera frame rate (>= 2, nuScenes uses 12).")] = 4.0,
    cameras: Annotated[bool, typer.Option("--cameras/--no-cameras", help="Render the six cameras.")] = True,
    location: Annotated[Optional[list[str]], typer.Option(help="Restrict to these map names (repeatable).")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Scenes generated in parallel processes.")] = 1,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing non-empty --out.")] = False,
    world: Annotated[str, typer.Option(help="Building layout: suburb (set back from the sidewalk) or downtown "
                                            "(fronting it, narrow gaps).")] = "suburb",
):
    """Write a procedural city seen by a nuScenes-like sensor rig as a nuScenes dataroot."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from ..synth.world import LOCATIONS
    from ..synth.write_nuscenes import SynthConfig, generate

    console = Console(stderr=True)
    for loc in location or []:
        if loc not in LOCATIONS:
            raise typer.BadParameter(f"unknown location {loc!r}; choose from {', '.join(LOCATIONS)}")
    from ..synth.world import world_overrides

    try:
        world_overrides(world)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    cfg = SynthConfig(n_scenes=scenes, seconds=seconds, seed=seed, version=version, camera_hz=camera_hz,
                      cameras=cameras, locations=tuple(location or ()), world=world)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, transient=False) as prog:
        tasks = {}

        def progress(name, done, total):
            if name not in tasks:
                tasks[name] = prog.add_task(f"{name} LiDAR sweeps", total=total)
            prog.update(tasks[name], completed=done)

        try:
            manifest = generate(out, cfg, workers=workers, overwrite=overwrite, progress=progress)
        except (FileExistsError, ValueError) as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2)
    console.print(f"wrote {out} ({manifest['bytes'] / 1e6:.1f} MB, {len(manifest['scenes'])} scenes, "
                  f"{manifest['mean_points_per_sweep']:.0f} points per sweep) in {manifest['total_seconds']:.1f} s")
    console.print(f"open it with: NuScenes(version='{version}', dataroot='{out}')")


@app.command("waymo")
def waymo(
    out: Annotated[Path, typer.Option("--out", help="Folder to write (Waymo v2: <out>/<split>/<component>/<segment>.parquet).")],
    segments: Annotated[int, typer.Option(min=1, help="Number of segments (scene i = the nuScenes writer's scene i).")] = 2,
    seconds: Annotated[float, typer.Option(min=0.2, help="Length of each segment in seconds (10 Hz frames).")] = 20.0,
    seed: Annotated[int, typer.Option(help="Seed: the same seed gives the same files (and the same scenes as nuscenes).")] = 0,
    split: Annotated[str, typer.Option(help="Split folder name (SourceSpec(version=...)).")] = "training",
    cameras: Annotated[bool, typer.Option("--cameras/--no-cameras", help="Render the five cameras.")] = True,
    location: Annotated[Optional[list[str]], typer.Option(help="Restrict to these map names (repeatable).")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Segments generated in parallel processes.")] = 1,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing non-empty --out.")] = False,
):
    """Write the procedural city seen by a Waymo-like TOP LiDAR and five cameras as Waymo v2 Parquet."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from ..synth.world import LOCATIONS
    from ..synth.write_waymo import WaymoSynthConfig, generate_waymo

    console = Console(stderr=True)
    for loc in location or []:
        if loc not in LOCATIONS:
            raise typer.BadParameter(f"unknown location {loc!r}; choose from {', '.join(LOCATIONS)}")
    cfg = WaymoSynthConfig(n_segments=segments, seconds=seconds, seed=seed, split=split, cameras=cameras,
                           locations=tuple(location or ()))
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, transient=False) as prog:
        tasks = {}

        def progress(name, done, total):
            if name not in tasks:
                tasks[name] = prog.add_task(f"{name} frames", total=total)
            prog.update(tasks[name], completed=done)

        try:
            manifest = generate_waymo(out, config=cfg, workers=workers, overwrite=overwrite, progress=progress)
        except (FileExistsError, ValueError) as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2)
    console.print(f"wrote {out} ({manifest['bytes'] / 1e6:.1f} MB, {len(manifest['segments'])} segments, "
                  f"{manifest['mean_points_per_frame']:.0f} points per frame) in {manifest['total_seconds']:.1f} s")
    console.print(f"open it with: WaymoSource(SourceSpec(kind='waymo', dataroot='{out}', version='{split}'))")
