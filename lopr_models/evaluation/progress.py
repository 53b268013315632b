"""Evaluations that survive an interruption: per-horizon progress saved after every batch.

An evaluation of ten samples over a few dozen windows takes an hour on a CPU (a diffusion-refined
model more). :class:`EvalProgress` keeps, in ``OUT/.eval_progress/``, one file per horizon with the
windows done so far, every model's accumulated per-window figures, their random generators' states
and the window the models are timed on. A rerun of the same evaluation (same store, split, models and
weights, horizons, samples, seed, batch size, windows) picks up after the last finished batch and
gives the figures an uninterrupted run gives; any other evaluation in that folder starts over. The
folder is removed when the evaluation completes.

The models are identified by what they compute with, not by their names: a digest of every
parameter and buffer and of the module tree's printed configs, so a run directory that trained on
meanwhile is a different model.
"""
from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
from pathlib import Path
from typing import Any

import torch

__all__ = ["EvalProgress", "model_digest"]

FOLDER = ".eval_progress"


def model_digest(model: torch.nn.Module) -> str:
    """A digest of ``model``'s parameters, buffers and printed module tree (configs included)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(repr(model).encode())
    for name, t in model.state_dict().items():
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode() + str(t.dtype).encode())
        h.update(t.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class EvalProgress:
    """Progress of one evaluation under ``out`` (see the module docstring); ``key``: the evaluation's
    arguments and model digests, JSON-serialisable."""

    def __init__(self, out: str | os.PathLike, key: dict):
        self.dir = Path(out) / FOLDER
        self.key = json.dumps(key, sort_keys=True, default=str)
        stamp = self.dir / "key.json"
        if self.dir.is_dir() and (not stamp.is_file() or stamp.read_text() != self.key):
            shutil.rmtree(self.dir)              # another evaluation's progress: not ours to resume
        self.dir.mkdir(parents=True, exist_ok=True)
        stamp.write_text(self.key)

    def _file(self, horizon: int) -> Path:
        return self.dir / f"horizon_{int(horizon)}.pkl"

    def load(self, horizon: int) -> dict[str, Any] | None:
        """The saved state of ``horizon`` (None when it has none, or an unreadable one)."""
        f = self._file(horizon)
        if not f.is_file():
            return None
        try:
            with open(f, "rb") as fh:
                return pickle.load(fh)
        except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ValueError):
            return None                          # a torn file: that horizon starts over

    def save(self, horizon: int, state: dict[str, Any]) -> None:
        """Replace the state of ``horizon`` atomically (a kill mid-write leaves the previous one)."""
        f = self._file(horizon)
        tmp = f.with_suffix(".partial")
        with open(tmp, "wb") as fh:
            pickle.dump(state, fh, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, f)

    def finish(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
