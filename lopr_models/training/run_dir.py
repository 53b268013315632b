"""The layout of a run directory::

    RUN_DIR/run.json                    model / training configuration, data, sessions
    RUN_DIR/log.csv                     one row per optimisation step (losses, lr, seconds)
    RUN_DIR/tensorboard/                TensorBoard event files (the same scalars, and the images)
    RUN_DIR/events.log                  human-readable notes (choices made, resumes)
    RUN_DIR/images/step_00001000.png    image grids
    RUN_DIR/checkpoints/step_00001000/  checkpoints (config.json, model.safetensors, ema.safetensors,
                                        training_state.pt)
    RUN_DIR/checkpoints/latest          name of the newest complete checkpoint
    RUN_DIR/.lopr.lock                  the writer's lock (``pid N on HOST``; see :class:`RunDirLock`)

Only rank 0 of a distributed run writes here, and only one training run at a time: the trainer holds
:class:`RunDirLock` for its whole session, so a second one on the same directory fails at once with
:class:`RunDirLocked` naming the holder. The lock is an ``flock``: the OS releases it when the holder
dies, even by SIGKILL, so a killed run can be resumed at once.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

from ogmkit.locks import DirLock, DirLocked

from ..checkpoint import CHECKPOINT_PREFIX, _latest_in_run, _run_checkpoints, is_checkpoint

__all__ = ["RunDir", "RunDirLock", "RunDirLocked", "atomic_write_text"]


class RunDirLocked(DirLocked):
    """Another training run writes to this run directory; the message names it and the holder."""


class RunDirLock(DirLock):
    """The one-writer lock of a run directory (``.lopr.lock``), held by a trainer for its session."""

    lock_name = ".lopr.lock"
    what = "training run"
    error = RunDirLocked


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(text)
    os.replace(tmp, path)


class RunDir:
    """A run directory (see the module docstring)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    checkpoints = property(lambda self: self.path / "checkpoints")
    images = property(lambda self: self.path / "images")
    log_csv = property(lambda self: self.path / "log.csv")
    events = property(lambda self: self.path / "events.log")
    run_json = property(lambda self: self.path / "run.json")
    tensorboard = property(lambda self: self.path / "tensorboard")

    def create(self) -> "RunDir":
        for d in (self.path, self.checkpoints, self.images):
            d.mkdir(parents=True, exist_ok=True)
        return self

    def checkpoint_path(self, step: int) -> Path:
        return self.checkpoints / f"{CHECKPOINT_PREFIX}{int(step):08d}"

    def list_checkpoints(self) -> list[tuple[int, Path]]:
        """Complete checkpoints (those with a ``config.json``), oldest first."""
        return _run_checkpoints(self.path)

    def latest_checkpoint(self) -> Path | None:
        if is_checkpoint(self.path):
            return self.path
        return _latest_in_run(self.path) if self.path.is_dir() else None

    def mark_latest(self, ckpt: Path) -> None:
        atomic_write_text(self.checkpoints / "latest", ckpt.name + "\n")

    def prune(self, keep: int) -> None:
        """Delete all but the ``keep`` newest checkpoints (``keep <= 0``: keep all)."""
        if keep <= 0:
            return
        for _, d in self.list_checkpoints()[:-keep]:
            shutil.rmtree(d, ignore_errors=True)

    def has_state(self) -> bool:
        return self.run_json.exists() or bool(self.list_checkpoints()) or self.log_csv.exists()

    def reset(self) -> None:
        """Remove everything a previous run wrote (checkpoints, logs, images, events)."""
        for p in (self.checkpoints, self.images, self.tensorboard):
            shutil.rmtree(p, ignore_errors=True)
        for f in (self.log_csv, self.events, self.run_json):
            if f.exists():
                f.unlink()

    def note(self, message: str, when: float | None = None) -> None:
        """Append a line to ``events.log``, stamped with ``when`` (``time.time()``; default: now)."""
        self.path.mkdir(parents=True, exist_ok=True)
        with open(self.events, "a") as fh:
            fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(when))} {message}\n")

    def read_run_info(self) -> dict | None:
        """``run.json`` (None when absent); a ValueError naming it when it is damaged."""
        if not self.run_json.is_file():
            return None
        from ..jsonfile import read_json

        info = read_json(self.run_json, "run info")
        if not isinstance(info, dict) or not isinstance(info.get("sessions", []), list):
            raise ValueError(f"{self.run_json}: not the run.json of a training run (remove it to resume with a "
                             "new session history)")
        return info

    def write_run_info(self, info: dict) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.run_json, json.dumps(info, indent=2) + "\n")
