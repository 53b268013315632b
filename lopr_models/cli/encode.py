"""``lopr encode``: every frame of a store to VAE-GAN latents."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from .options import MODEL_HELP, DeviceOption, SceneOption, fail

__all__ = ["encode"]


def encode(
    model: Annotated[str, typer.Option("--model", "--checkpoint", help=f"The VAE-GAN: {MODEL_HELP}.")],
    data: Annotated[Path, typer.Option("--data", help="Source L-OGM store.")],
    out: Annotated[Path, typer.Option("--out", help="Latent store to write (LATENTS.zarr).")],
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, help="Frames per encoder call.")] = 64,
    device: DeviceOption = "auto",
    dtype: Annotated[str, typer.Option("--dtype", help="float16 or float32.")] = "float16",
    scene: SceneOption = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing latent store.")] = False,
):
    """Encode every frame of a store to VAE-GAN latents (mu, logvar), aligned frame by frame."""
    from ..encode import encode_store
    from ..registry import UnknownModelError

    if not data.exists():
        fail(f"store {data} does not exist")
    try:
        res = encode_store(model, data, out, batch_size=batch_size, device=device, dtype=dtype,
                           scenes=scene or None, overwrite=overwrite, progress=lambda m: typer.echo(m, err=True))
    except (FileNotFoundError, KeyError, ValueError, UnknownModelError, RuntimeError) as e:
        if type(e) is RuntimeError and "CUDA" not in str(e):
            raise
        fail(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e))
    skipped = f", {len(res['skipped'])} already done" if res["skipped"] else ""
    typer.echo(f"{res['out']}: {len(res['scenes'])} scenes, {res['frames']} frames{skipped} ({res['seconds']:.1f} s)")
    typer.echo(json.dumps({"scenes": res["scenes"]}))
