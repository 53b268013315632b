"""Options and helpers that the ``lopr`` commands share (typer ``Annotated`` aliases), so that
``--device``, ``--steps``, ``--resume``, ``--split``, ``--scene``, ``--out``, ``--quiet`` and the way a
model is named read and behave the same in every command."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any, NoReturn, Optional

import typer

__all__ = ["fail", "is_main_process", "parse_overrides", "MODEL_HELP", "RunDirOption", "DeviceOption", "StepsOption",
           "ResumeOption", "SplitOption", "SceneOption", "QuietOption", "WorkersOption", "SetOption",
           "StopAfterOption"]

#: how every command that takes a model says so
MODEL_HELP = "a registered name (lopr list), a checkpoint directory, or a run directory (its latest checkpoint)"


def fail(message: str) -> NoReturn:
    """End a command with a one-line ``error: ...`` on stderr and exit code 2 (an error the user can
    fix); with ``--debug``, inside an ``except`` block, the exception's traceback instead."""
    from ogmkit.cli.errors import fail as _fail
    _fail(message)


def is_main_process() -> bool:
    """Rank 0 of a torchrun launch, or a plain process: the one that prints summaries."""
    return int(os.environ.get("RANK", "0")) == 0


def parse_overrides(items: list[str] | None, what: str = "--set") -> dict[str, Any]:
    """``["lr=0.001", "ema_decay=0.999"]`` -> ``{"lr": 0.001, "ema_decay": 0.999}`` (values parsed as
    JSON when they are, else kept as strings)."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise typer.BadParameter(f"expected KEY=VALUE, got {item!r}", param_hint=what)
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


RunDirOption = Annotated[Path, typer.Option("--out", help="Run directory (checkpoints, log.csv, tensorboard/, images).")]
DeviceOption = Annotated[str, typer.Option("--device", help="auto, cpu, cuda, cuda:N (under torchrun: cuda:LOCAL_RANK).")]
StepsOption = Annotated[Optional[int], typer.Option(
    "--steps", help="Total steps to reach (steps of earlier sessions count); default: the config's.")]
ResumeOption = Annotated[bool, typer.Option(
    "--resume/--no-resume", help="Continue from the run directory's latest checkpoint (default), or wipe it "
                                 "and start over.")]
SplitOption = Annotated[Optional[str], typer.Option(
    "--split", help="Split name of ogmkit's manifests (train, val...) or a file of scene names.")]
SceneOption = Annotated[Optional[list[str]], typer.Option("--scene", help="Only these scenes (repeatable).")]
QuietOption = Annotated[bool, typer.Option("--quiet", "-q", help="No progress display.")]
WorkersOption = Annotated[Optional[int], typer.Option(
    "--workers", min=0, help="DataLoader worker processes (default: the config's train.num_workers).")]
SetOption = Annotated[Optional[list[str]], typer.Option(
    "--set", help="Override a train field, KEY=VALUE (repeatable; e.g. --set ema_decay=0.999 --set accumulate=2).")]
StopAfterOption = Annotated[Optional[int], typer.Option(
    "--stop-after", min=1, help="Stop after this many steps of this session (after a checkpoint).")]
