"""Options and helpers that the ``lopr`` commands share (typer ``Annotated`` aliases), so that
``--device``, ``--steps``, ``--resume``, ``--split``, ``--scene``, ``--out`` and ``--quiet`` read and
behave the same in ``lopr train vaegan``, ``lopr train lopr`` and the others."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, NoReturn, Optional

import typer

__all__ = ["fail", "RunDirOption", "DeviceOption", "StepsOption", "ResumeOption", "SplitOption",
           "SceneOption", "QuietOption"]


def fail(message: str) -> NoReturn:
    """End a command with a one-line ``error: ...`` on stderr and exit code 2 (an error the user can fix)."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


RunDirOption = Annotated[Path, typer.Option("--out", help="Run directory (checkpoints, log.csv, images).")]
DeviceOption = Annotated[str, typer.Option("--device", help="auto, cpu, cuda, cuda:N.")]
StepsOption = Annotated[Optional[int], typer.Option(
    "--steps", help="Total steps to reach (steps of earlier sessions count); default: the config's.")]
ResumeOption = Annotated[bool, typer.Option(
    "--resume/--no-resume", help="Continue from the run directory's latest checkpoint (default), or wipe it "
                                 "and start over.")]
SplitOption = Annotated[Optional[str], typer.Option(
    "--split", help="Split name of manifests/ (train, val...) or a file of scene names.")]
SceneOption = Annotated[Optional[list[str]], typer.Option("--scene", help="Only these scenes (repeatable).")]
QuietOption = Annotated[bool, typer.Option("--quiet", "-q", help="No progress line.")]
