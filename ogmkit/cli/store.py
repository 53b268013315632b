"""``ogmkit info`` and ``ogmkit validate``."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer


def info(store: Annotated[Path, typer.Argument(help="A store written by ogmkit build.")],
         as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False):
    """Scenes, frames, modalities and size of a store."""
    from rich.console import Console
    from rich.table import Table

    from ..schema import SchemaError
    from ..store import store_info
    try:
        d = store_info(store)
    except SchemaError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    if as_json:
        typer.echo(json.dumps(d, indent=1))
        return
    t = Table(title=f"{store}: {len(d['scenes'])} scenes, {d['frames']} frames, {d['bytes'] / 1e6:.1f} MB, "
                    f"grid {d['grid']['shape']} at {d['grid']['resolution_m']:.4f} m")
    for col in ("scene", "location", "source", "frames", "rate Hz", "modalities", "MB"):
        t.add_column(col)
    for s in d["scenes"]:
        t.add_row(s["name"], str(s["location"]), str(s["source"]), str(s["frames"]), str(s["rate_hz"]),
                  ",".join(s["modalities"]), f"{s['bytes'] / 1e6:.1f}")
    Console().print(t)


def validate(store: Annotated[Path, typer.Argument(help="A store written by ogmkit build.")],
             deep: Annotated[bool, typer.Option("--deep", help="Also verify every chunk's checksum and decode every "
                                                              "chunk (reads the whole store).")] = False):
    """Check schema, grid, shapes, dtypes, lengths and completeness (every chunk the writer wrote, with
    its size), and the poses and timestamps; exit 1 listing every fault."""
    import time

    from ..store import validate_store
    t0 = time.perf_counter()
    faults = validate_store(store, deep=deep)
    if faults:
        for f in faults:
            typer.echo(f"FAULT: {f}", err=True)
        typer.echo(f"{store}: {len(faults)} fault(s)", err=True)
        raise typer.Exit(1)
    typer.echo(f"{store}: valid{' (deep: every chunk decoded and checksummed)' if deep else ''} "
               f"in {time.perf_counter() - t0:.1f} s")
