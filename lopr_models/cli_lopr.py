"""``lopr train lopr ...`` and ``lopr predict ...``: plain typer command functions plus an app.

:mod:`lopr_models.cli` mounts them::

    from .cli_lopr import predict, train_lopr
    train_app.command("lopr")(train_lopr)       # lopr train lopr --data ... --latents ... --vaegan ...
    app.command("predict")(predict)             # lopr predict --checkpoint ... --scene ... --out x.gif

(``app`` below has both, as ``train-lopr`` and ``predict``, for use on its own.) Errors a user can
fix end with a one-line ``error: ...`` on stderr and exit code 2.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from .cli_options import (DeviceOption, QuietOption, ResumeOption, RunDirOption, SceneOption,
                          SplitOption, StepsOption, fail)

__all__ = ["train_lopr", "predict", "app"]




def train_lopr(
    data: Annotated[Path, typer.Option("--data", help="The L-OGM store the latents were encoded from.")],
    out: RunDirOption,
    latents: Annotated[Optional[Path], typer.Option(
        "--latents", help="LATENTS.zarr written by `lopr encode` from --data (optional with train.augment "
                          "'online').")] = None,
    vaegan: Annotated[Optional[Path], typer.Option(
        "--vaegan", help="The VAE-GAN checkpoint (or run directory) that wrote the latents; it is embedded in "
                         "the LOPR checkpoint. Not needed to resume.")] = None,
    config: Annotated[Optional[Path], typer.Option(
        "--config", help="JSON config (configs/lopr_tiny.json, configs/lopr_paper.json); default: paper size, "
                         "or the run's own config when resuming.")] = None,
    device: DeviceOption = "auto",
    steps: StepsOption = None,
    resume: ResumeOption = True,
    split: SplitOption = None,
    scene: SceneOption = None,
    quiet: QuietOption = False,
):
    """Train LOPR, the stochastic latent transformer, on VAE-GAN latents (resumable; see docs/lopr.md)."""
    from .registry import UnknownModelError
    from .train import ConfigMismatch
    from .train_lopr import train_lopr as _train

    if not data.exists():
        fail(f"store {data} does not exist")
    if latents is not None and not latents.exists():
        fail(f"latent store {latents} does not exist")
    if config is not None and not config.is_file():
        fail(f"config file {config} does not exist")
    if vaegan is not None and not vaegan.exists():
        fail(f"VAE-GAN checkpoint {vaegan} does not exist")
    try:
        summary = _train(data, latents, vaegan, out, config, device=device, steps=steps, resume=resume,
                         split=split, scenes=scene or None, progress=not quiet,
                         log=lambda m: typer.echo(m, err=True))
    except (ConfigMismatch, FileNotFoundError, KeyError, UnknownModelError, RuntimeError, ValueError) as e:
        if isinstance(e, RuntimeError) and "CUDA" not in str(e):
            raise
        fail(str(e).strip("'\""))
    last = summary["last"]
    losses = ", ".join(f"{k}={v:.4g}" for k, v in last.items() if k != "lr")
    typer.echo(f"step {summary['step']}: {losses}")
    typer.echo(f"checkpoint: {summary['checkpoint']}")


def predict(
    checkpoint: Annotated[str, typer.Option(
        "--checkpoint", help="A predictor checkpoint, a run directory (its latest checkpoint) or a registered "
                             "model name (fixed_frame...).")],
    data: Annotated[Path, typer.Option("--data", help="L-OGM store.")],
    scene: Annotated[str, typer.Option("--scene", help="Scene name.")],
    out: Annotated[Path, typer.Option("--out", help="Output animation: .gif, .mp4, or .png (a strip).")],
    start: Annotated[int, typer.Option("--start", min=0, help="Store frame of the first observed frame.")] = 0,
    samples: Annotated[int, typer.Option("--samples", min=1, help="K sampled futures.")] = 10,
    horizon: Annotated[int, typer.Option("--horizon", min=1, help="Future frames to forecast.")] = 15,
    observed: Annotated[Optional[int], typer.Option(
        "--observed", min=1, help="Observed frames (default: the model's config.observed, else 5).")] = None,
    rate: Annotated[float, typer.Option("--rate", help="Frame rate in Hz (strides the store).")] = 10.0,
    show: Annotated[int, typer.Option("--show", min=1, help="Samples drawn in the animation: the best ones "
                                                            "by mean IS.")] = 3,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the samples.")] = 0,
    device: DeviceOption = "auto",
):
    """Forecast one window of a scene and render it (IS per frame in the titles) with ogmkit.viz."""
    import numpy as np
    import torch

    from ogmkit.store import SceneReader, open_store
    from ogmkit.viz import render_forecast

    from . import registry as R
    from .data import location_one_hot, stride_for
    from .metrics import image_similarity
    from .train import RunDir, resolve_device

    try:
        dev = resolve_device(device)
    except RuntimeError as e:
        fail(str(e))
    from .models import lopr as _lopr, vaegan as _vaegan  # noqa: F401  (register the LOPR models)
    p = Path(checkpoint)
    try:
        if p.exists():
            ck = RunDir.resolve_checkpoint(p)
            model = R.load_checkpoint(ck, device=dev)
            label = f"{R.read_checkpoint_config(ck)['model']}:{ck.name}"
        else:
            model = R.create_model(checkpoint, device=dev).eval()
            label = checkpoint
    except (FileNotFoundError, R.UnknownModelError, ValueError) as e:
        fail(str(e).strip("'\""))
    if not hasattr(model, "predict"):
        fail(f"{checkpoint} holds a {type(model).__name__}, which does not forecast")
    if not data.exists():
        fail(f"store {data} does not exist")
    try:
        root = open_store(data)
        reader = SceneReader(root, scene)
        stride = stride_for(reader.attrs.get("rate_hz", 0.0), rate, where=f"scene {scene}")
    except (KeyError, ValueError) as e:
        fail(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e))
    t_o = observed or int(getattr(getattr(model, "config", None), "observed", 5))
    n = reader.n_frames
    last = start + (t_o + horizon - 1) * stride
    if last > n - 1:
        fit = (n - 1 - start) // stride + 1 - t_o
        fail(f"scene {scene} has {n} frames: {t_o} observed + {horizon} future frames at stride {stride} from "
              f"frame {start} need frame {last}" + (f"; at most --horizon {fit} fits" if fit >= 1 else
                                                     "; choose an earlier --start"))
    ogm = reader.ogm(slice(start, last + 1, stride))
    obs, target = ogm[:t_o], ogm[t_o:]
    cond = {}
    keys = set(getattr(model, "conditioning_keys", ()) or ())
    if "location" in keys:
        cond["location"] = torch.from_numpy(location_one_hot(reader.attrs.get("location")))[None].to(dev)
    unsupported = keys - {"location"}
    if unsupported:
        fail(f"the model needs conditioning {sorted(unsupported)}, which `lopr predict` does not provide")
    k = samples if getattr(model, "is_stochastic", False) else 1
    g = torch.Generator(device=dev).manual_seed(seed)
    with torch.inference_mode():
        pred = model.predict(torch.from_numpy(obs)[None].to(dev), horizon, k, conditioning=cond, generator=g)
    pred = pred[0].float().cpu().numpy()                                        # (K, H, h, w)
    is_v = np.asarray(image_similarity(pred, target[None], num_threads=max(1, torch.get_num_threads())))
    order = np.argsort(is_v.mean(axis=1), kind="stable")[:show]
    out.parent.mkdir(parents=True, exist_ok=True)
    render_forecast(obs, target, pred[order], reader.grid, out, is_values=is_v[order],
                    title=f"{label} {scene} @{start} best-of-{k} IS {is_v.mean(axis=1).min():.2f}")
    typer.echo(f"wrote {out}")
    typer.echo(json.dumps({"scene": scene, "start": start, "stride": stride, "observed": t_o, "horizon": horizon,
                           "samples": k, "best_sample": int(order[0]),
                           "is_best_of_k": float(is_v.mean(axis=1).min()),
                           "is_per_sample": [float(v) for v in is_v.mean(axis=1)],
                           "is_best_per_frame": [float(v) for v in is_v[order[0]]]}))


app = typer.Typer(help="LOPR commands (mounted by lopr_models.cli as `lopr train lopr` and `lopr predict`).",
                  no_args_is_help=True)
app.command("train-lopr")(train_lopr)
app.command("predict")(predict)

if __name__ == "__main__":
    app()
