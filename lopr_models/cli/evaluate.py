"""``lopr eval``: models on a store's split, in the results-table layout."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .options import MODEL_HELP, fail

__all__ = ["eval_"]


def _int_list(text: str, what: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"expected comma-separated integers, got {text!r}", param_hint=what) from None
    if not values or any(v < 1 for v in values):
        raise typer.BadParameter(f"expected positive integers, got {text!r}", param_hint=what)
    return values


def eval_(
    data: Annotated[Path, typer.Option("--data", help="An L-OGM store written by `ogmkit build`.")],
    models: Annotated[str, typer.Option(help=f"Comma-separated models, each {MODEL_HELP}.")],
    out: Annotated[Path, typer.Option(help="Output folder: results.md, results.csv, results.json, gifs/.")],
    split: Annotated[str, typer.Option(help="Split name of the manifests (val, train, mini_val...) or a scene "
                                            "list file; 'all' for every scene.")] = "val",
    split_kind: Annotated[str, typer.Option(help="Manifest family: auto (the store's source), nuscenes, waymo, "
                                                 "synthetic.")] = "auto",
    horizons: Annotated[str, typer.Option(help="Future frames to forecast, comma-separated.")] = "15,30",
    observed: Annotated[int, typer.Option(min=1, help="Observed frames.")] = 5,
    samples: Annotated[int, typer.Option(min=1, help="K samples per sequence for stochastic models.")] = 10,
    rate: Annotated[float, typer.Option(help="Frame rate in Hz (strides the store: 2 for 10 Hz from 20 Hz).")] = 10.0,
    max_sequences: Annotated[Optional[int], typer.Option(min=1, help="Evaluate at most N windows per horizon, "
                                                                     "evenly spread.")] = None,
    stride_between_windows: Annotated[Optional[int], typer.Option(
        min=1, help="Store frames between window starts (default: the stride, one window per output frame).")] = None,
    gifs: Annotated[int, typer.Option(min=0, help="Forecast GIFs per model and horizon.")] = 3,
    device: Annotated[str, typer.Option(help="torch device: cpu, cuda, cuda:1...")] = "cpu",
    batch_size: Annotated[int, typer.Option(min=1, help="Sequences per forward pass.")] = 4,
    seed: Annotated[int, typer.Option(help="Seed of the samples.")] = 0,
    speed_runs: Annotated[int, typer.Option(min=1, help="Timed runs for Hz.")] = 10,
    workers: Annotated[int, typer.Option(min=0, help="DataLoader workers.")] = 0,
    threads: Annotated[Optional[int], typer.Option(min=1, help="torch CPU threads (default: torch's).")] = None,
    weights: Annotated[str, typer.Option(help="A checkpoint's weights: auto (EMA when it has them), ema, raw.")] = "auto",
):
    """Evaluate models on a store's split: the Table 2 layout of LOPR, as Markdown and CSV, plus GIFs."""
    import time

    import torch

    from ogmkit.schema import SchemaError
    from ogmkit.store import open_store

    from ..checkpoint import describe_model
    from ..evaluation import evaluate, write_results
    from ..registry import UnknownModelError

    hs = _int_list(horizons, "--horizons")
    if threads is not None:
        torch.set_num_threads(threads)
    specs = [m.strip() for m in models.split(",") if m.strip()]
    if not specs:
        raise typer.BadParameter("no model given", param_hint="--models")
    try:
        open_store(data)
    except SchemaError as e:
        raise typer.BadParameter(str(e), param_hint="--data") from None
    try:
        dev = torch.device(device)
    except RuntimeError as e:
        raise typer.BadParameter(str(e), param_hint="--device") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise typer.BadParameter(f"{device}: CUDA is not available here", param_hint="--device")
    for spec in specs:   # fail on a bad name before any data is read (without building the models)
        try:
            describe_model(spec)
        except (UnknownModelError, FileNotFoundError, ValueError) as e:
            raise typer.BadParameter(str(e), param_hint="--models") from None
    t0 = time.perf_counter()
    try:
        results = evaluate(data, None if split == "all" else split, specs, horizons=hs, observed=observed,
                           samples=samples, rate_hz=rate, window_step=stride_between_windows,
                           max_sequences=max_sequences, batch_size=batch_size, device=device,
                           split_kind=split_kind, seed=seed, gifs=gifs, out=out, speed_runs=speed_runs,
                           workers=workers, progress=typer.echo, weights=weights)
    except (ValueError, KeyError, TypeError) as e:
        fail(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e))
    paths = write_results(results, out, hs, meta=dict(store=str(data), split=split, observed=observed, rate_hz=rate,
                                                      horizons=hs, samples=samples, device=device,
                                                      threads=torch.get_num_threads(),
                                                      speed_horizon=15, seconds=time.perf_counter() - t0))
    typer.echo(paths["md"].read_text())
    n_gifs = sum(len(r.gifs) for r in results)
    typer.echo(f"wrote {paths['md']}, {paths['csv']}, {paths['json']}" + (f" and {n_gifs} GIFs" if n_gifs else ""))
