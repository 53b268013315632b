"""``lopr train vaegan``, ``lopr train lopr``, ``lopr train baseline`` and ``lopr train diffusion`` (all run under
``torchrun`` too)."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Callable, Optional

import typer

from .options import (MODEL_HELP, DeviceOption, QuietOption, ResumeOption, RunDirOption, SceneOption, SetOption,
                      SplitOption, StepsOption, StopAfterOption, WorkersOption, fail, is_main_process,
                      parse_overrides)

__all__ = ["train_app"]

train_app = typer.Typer(help="Train models of the zoo (run directories are resumable; torchrun for several "
                             "processes).", no_args_is_help=True)


def _overrides(workers: int | None, sets: list[str] | None) -> dict[str, Any]:
    out = parse_overrides(sets)
    if workers is not None:
        out["num_workers"] = workers
    return out


def _run(train: Callable[[], dict]) -> None:
    """Run a trainer, turning the errors a user can fix into one line, and print the summary (rank 0)."""
    from ..registry import UnknownModelError
    from ..training import ConfigMismatch

    try:
        summary = train()
    except (ConfigMismatch, FileNotFoundError, KeyError, UnknownModelError, RuntimeError, ValueError, TypeError,
            FloatingPointError) as e:
        if type(e) in (RuntimeError, TypeError) and "CUDA" not in str(e) and "config" not in str(e):
            raise
        fail(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e))
    if is_main_process():
        losses = ", ".join(f"{k}={v:.4g}" for k, v in summary["last"].items() if k != "lr")
        typer.echo(f"step {summary['step']}: {losses}")
        typer.echo(f"checkpoint: {summary['checkpoint']}")


def _log(message: str) -> None:
    typer.echo(message, err=True)


def _check_paths(stores: list[Path], config: Path | None, latents: Path | None = None) -> None:
    for p in stores:
        if not p.exists():
            fail(f"store {p} does not exist")
    if latents is not None and not latents.exists():
        fail(f"latent store {latents} does not exist")
    if config is not None and not config.is_file():
        fail(f"config file {config} does not exist")


def _engine_args(device, steps, resume, split, scene, quiet, stop_after, workers, sets) -> dict[str, Any]:
    """The keyword arguments every trainer of the shared engine takes, from the shared options."""
    return dict(device=device, steps=steps, resume=resume, split=split, scenes=scene or None, progress=not quiet,
                log=_log, stop_after=stop_after, train_overrides=_overrides(workers, sets))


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
    workers: WorkersOption = None,
    set_: SetOption = None,
    stop_after: StopAfterOption = None,
    quiet: QuietOption = False,
):
    """Train the VAE-GAN that defines LOPR's latent space (resumable; see docs/vaegan.md)."""
    from ..training import train_vaegan

    _check_paths(data, config)
    args = _engine_args(device, steps, resume, split, scene, quiet, stop_after, workers, set_)
    _run(lambda: train_vaegan([str(p) for p in data], out, config,
                              lpips_weights=str(lpips_weights) if lpips_weights else None, **args))


@train_app.command("lopr")
def lopr(
    data: Annotated[Path, typer.Option("--data", help="The L-OGM store the latents were encoded from.")],
    out: RunDirOption,
    latents: Annotated[Optional[Path], typer.Option(
        "--latents", help="LATENTS.zarr written by `lopr encode` from --data (optional with train.augment "
                          "'online').")] = None,
    vaegan: Annotated[Optional[str], typer.Option(
        "--vaegan", help=f"The VAE-GAN that wrote the latents: {MODEL_HELP}; it is embedded in the LOPR "
                         "checkpoint. Not needed to resume.")] = None,
    config: Annotated[Optional[Path], typer.Option(
        "--config", help="JSON config (configs/lopr_tiny.json, configs/lopr_paper.json); default: paper size, "
                         "or the run's own config when resuming.")] = None,
    device: DeviceOption = "auto",
    steps: StepsOption = None,
    resume: ResumeOption = True,
    split: SplitOption = None,
    scene: SceneOption = None,
    workers: WorkersOption = None,
    set_: SetOption = None,
    stop_after: StopAfterOption = None,
    quiet: QuietOption = False,
):
    """Train LOPR, the stochastic latent transformer, on VAE-GAN latents (resumable; see docs/lopr.md)."""
    from ..training import train_lopr

    _check_paths([data], config, latents)
    args = _engine_args(device, steps, resume, split, scene, quiet, stop_after, workers, set_)
    _run(lambda: train_lopr(data, latents, vaegan, out, config, **args))


@train_app.command("baseline")
def baseline(
    data: Annotated[Path, typer.Option("--data", help="The L-OGM store to train on.")],
    out: RunDirOption,
    model: Annotated[Optional[str], typer.Option(
        "--model", help="A trainable baseline (simvp, simvp_tiny, ...; `lopr list`); default: model.name of "
                        "--config, or the run's own model when resuming.")] = None,
    config: Annotated[Optional[Path], typer.Option(
        "--config", help="JSON config with \"model\" (name and config fields) and \"train\" sections.")] = None,
    device: DeviceOption = "auto",
    steps: StepsOption = None,
    resume: ResumeOption = True,
    split: SplitOption = None,
    scene: SceneOption = None,
    workers: WorkersOption = None,
    set_: SetOption = None,
    stop_after: StopAfterOption = None,
    quiet: QuietOption = False,
):
    """Train a frame-space baseline (SimVP, ...) on L-OGM windows through the engine (resumable; docs/baselines.md)."""
    from ..training.baselines import train_baseline

    _check_paths([data], config)
    args = _engine_args(device, steps, resume, split, scene, quiet, stop_after, workers, set_)
    _run(lambda: train_baseline(model, data, out, config, **args))


@train_app.command("diffusion")
def diffusion(
    data: Annotated[Path, typer.Option("--data", help="The L-OGM store to train on.")],
    out: RunDirOption,
    vaegan: Annotated[Optional[str], typer.Option(
        "--vaegan", help="The frozen VAE-GAN whose decodings of the true latents the decoder refines: a run "
                         "directory (its latest checkpoint) or a checkpoint. Not needed to resume.")] = None,
    config: Annotated[Optional[Path], typer.Option(
        "--config", help="JSON config with \"model\" (preset and DiffusionDecoderConfig fields) and \"train\" "
                         "sections; default: paper size, or the run's own config when resuming.")] = None,
    model_config: Annotated[Optional[str], typer.Option(
        "--model-config", help="Decoder size: tiny or paper (over the config file's model section).")] = None,
    device: DeviceOption = "auto",
    steps: StepsOption = None,
    resume: ResumeOption = True,
    split: SplitOption = None,
    scene: SceneOption = None,
    workers: WorkersOption = None,
    set_: SetOption = None,
    stop_after: StopAfterOption = None,
    quiet: QuietOption = False,
):
    """Train LOPR's diffusion batch decoder on a frozen VAE-GAN's decodings (resumable; docs/diffusion.md)."""
    from ..extras import MissingExtraError, diffusion_decoder_module
    from ..training.diffusion import PRESETS, train_diffusion

    try:
        diffusion_decoder_module()
    except MissingExtraError as e:
        fail(str(e))
    _check_paths([data], config)
    if model_config is not None and model_config not in PRESETS:
        fail(f"--model-config must be one of {', '.join(PRESETS)}, got {model_config!r}")
    args = _engine_args(device, steps, resume, split, scene, quiet, stop_after, workers, set_)
    _run(lambda: train_diffusion(vaegan, data, out, config, model_config=model_config, **args))
