"""``ogmkit import``: OGM sequences of your own (another sensor, a simulator) into a store.

    ogmkit import npz drive.npz --out mine.zarr --scene drive-001 --resolution 0.333
    ogmkit import zarr drives.zarr --out mine.zarr --resolution 0.2

Both go through :func:`ogmkit.store.write_scene`, which checks shapes, dtypes and units first.
"""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(help="Write OGM sequences of your own into a store (the schema checks apply).",
                  no_args_is_help=True)

ResolutionOption = Annotated[Optional[float], typer.Option(
    help="Cell size in metres (needed to create a store; must match an existing one).")]
LocationOption = Annotated[Optional[str], typer.Option(help="Location name stored with the scene.")]
OverwriteOption = Annotated[bool, typer.Option(help="Replace a scene of the same name.")]
REQUIRED = ("ogm", "ego_pose", "timestamp")


def _grid(shape: tuple, resolution: float | None):
    from ..grid import GridSpec
    if resolution is None:
        return None
    if not resolution > 0:
        raise typer.BadParameter(f"must be positive, got {resolution}", param_hint="--resolution")
    return GridSpec(tuple(shape), resolution)


def _write(out: Path, name: str, arrays: dict, resolution: float | None, location: str | None, overwrite: bool,
           source: str) -> None:
    from ..store import write_scene
    missing = [k for k in REQUIRED if k not in arrays]
    if missing:
        raise typer.BadParameter(f"{source} lacks array(s) {', '.join(missing)} (needs {', '.join(REQUIRED)})")
    ogm = arrays.pop("ogm")
    if resolution is None and not (out / "zarr.json").exists():
        raise typer.BadParameter(f"{out} does not exist yet: give its cell size", param_hint="--resolution")
    grid = _grid(ogm.shape[1:], resolution) if getattr(ogm, "ndim", 0) == 3 else None
    d = write_scene(out, name, ogm, arrays.pop("ego_pose"), arrays.pop("timestamp"), grid=grid,
                    location=location, overwrite=overwrite, **arrays)
    typer.echo(f"wrote {d} ({len(ogm)} frames)")


@app.command("npz")
def npz(src: Annotated[Path, typer.Argument(help="An .npz with ogm, ego_pose, timestamp (+ optional arrays).")],
        out: Annotated[Path, typer.Option(help="Store to write (created when absent).")],
        scene: Annotated[Optional[str], typer.Option(help="Scene name (default: the file's stem).")] = None,
        resolution: ResolutionOption = None, location: LocationOption = None, overwrite: OverwriteOption = False):
    """One scene from an .npz file."""
    import numpy as np
    try:
        with np.load(src, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError) as e:
        raise typer.BadParameter(f"{src}: not a readable .npz ({e})") from None
    _write(out, scene or src.stem, arrays, resolution, location, overwrite, str(src))


@app.command("zarr")
def zarr_(src: Annotated[Path, typer.Argument(help="A Zarr group holding ogm, ego_pose, timestamp (one scene), or "
                                                   "subgroups that each do (one scene each).")],
          out: Annotated[Path, typer.Option(help="Store to write (created when absent).")],
          resolution: ResolutionOption = None, location: LocationOption = None, overwrite: OverwriteOption = False):
    """Scenes from a Zarr group (its arrays, or each subgroup's)."""
    import numpy as np
    import zarr
    try:
        root = zarr.open_group(str(src), mode="r")
    except Exception as e:  # noqa: BLE001  (zarr raises several types for a path that is not a group)
        raise typer.BadParameter(f"{src}: not a Zarr group ({type(e).__name__})") from None
    groups = [(src.stem, root)] if "ogm" in set(root.array_keys()) else \
        [(k, root[k]) for k in sorted(root.group_keys())]
    if not groups:
        raise typer.BadParameter(f"{src} holds neither an 'ogm' array nor subgroups with one")
    for name, g in groups:
        _write(out, name, {k: np.asarray(g[k][...]) for k in g.array_keys()}, resolution, location, overwrite,
               f"{src}/{name}")
