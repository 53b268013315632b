"""``lopr train ...`` and ``lopr encode``: the typer pieces that :mod:`lopr_models.cli` mounts::

    app.add_typer(train_app, name="train")
    app.command("encode")(encode)

Errors a user can fix (missing files, configuration mismatches on resume, no CUDA) end with a
one-line ``error: ...`` on stderr and exit code 2.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from .cli_options import (DeviceOption, QuietOption, ResumeOption, RunDirOption, SceneOption,
                          SplitOption, StepsOption, fail)

__all__ = ["train_app", "vaegan", "encode"]

train_app = typer.Typer(help="Train models of the zoo (run directories are resumable).", no_args_is_help=True)




@train_app.command("vaegan")
def vaegan(
    data: Annotated[list[Path], typer.Option("--data", help="L-OGM store(s) to train on (repeat for several).")],
    out: RunDirOption,
    config: Annotated[Optional[Path], typer.Option(
        "--config", help="JSON config (configs/vaegan_tiny.json, configs/vaegan_paper.json); default: "
                         "paper size, or the run's own config when resuming.")] = None,
    device: DeviceOption = "auto",
    steps: StepsOption = None,
    resume: ResumeOption = True,
    split: SplitOption = None,
    scene: SceneOption = None,
    lpips_weights: Annotated[Optional[Path], typer.Option(
        "--lpips-weights", help="Local LPIPS (VGG16 + linear heads) state dict; without it the perceptual "
                                "term is discriminator feature matching.")] = None,
    quiet: QuietOption = False,
):
    """Train the VAE-GAN that defines LOPR's latent space (resumable; see docs/vaegan.md)."""
    from .registry import UnknownModelError
    from .train import ConfigMismatch, train_vaegan

    for p in data:
        if not p.exists():
            fail(f"store {p} does not exist")
    if config is not None and not config.is_file():
        fail(f"config file {config} does not exist")
    try:
        summary = train_vaegan([str(p) for p in data], out, config, device=device, steps=steps, resume=resume,
                               split=split, scenes=scene or None,
                               lpips_weights=str(lpips_weights) if lpips_weights else None,
                               progress=not quiet, log=lambda m: typer.echo(m, err=True))
    except (ConfigMismatch, FileNotFoundError, KeyError, UnknownModelError, RuntimeError, ValueError,
            FloatingPointError) as e:
        if type(e) is RuntimeError and "CUDA" not in str(e):
            raise
        fail(str(e).strip("'\""))
    last = summary["last"]
    losses = ", ".join(f"{k}={v:.4g}" for k, v in last.items() if k != "lr")
    typer.echo(f"step {summary['step']}: {losses}")
    typer.echo(f"checkpoint: {summary['checkpoint']}")


def encode(
    checkpoint: Annotated[Path, typer.Option("--checkpoint", help="VAE-GAN checkpoint, or a run directory "
                                                                   "(its latest checkpoint).")],
    data: Annotated[Path, typer.Option("--data", help="Source L-OGM store.")],
    out: Annotated[Path, typer.Option("--out", help="Latent store to write (LATENTS.zarr).")],
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, help="Frames per encoder call.")] = 64,
    device: DeviceOption = "auto",
    dtype: Annotated[str, typer.Option("--dtype", help="float16 or float32.")] = "float16",
    scene: SceneOption = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing latent store.")] = False,
):
    """Encode every frame of a store to VAE-GAN latents (mu, logvar), aligned frame by frame."""
    from .encode import encode_store

    if not data.exists():
        fail(f"store {data} does not exist")
    try:
        res = encode_store(checkpoint, data, out, batch_size=batch_size, device=device, dtype=dtype,
                           scenes=scene or None, overwrite=overwrite,
                           progress=lambda m: typer.echo(m, err=True))
    except (FileNotFoundError, KeyError, ValueError, RuntimeError) as e:
        if isinstance(e, RuntimeError) and "CUDA" not in str(e):
            raise
        fail(str(e).strip("'\""))
    skipped = f", {len(res['skipped'])} already done" if res["skipped"] else ""
    typer.echo(f"{res['out']}: {len(res['scenes'])} scenes, {res['frames']} frames{skipped} "
               f"({res['seconds']:.1f} s)")
    typer.echo(json.dumps({"scenes": res["scenes"]}))
