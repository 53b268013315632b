"""What a run reports: a CSV row per step, TensorBoard scalars and images, and a progress display.

* :class:`CSVLogger`: ``log.csv``, truncated past the resumed step on resume;
* :class:`TensorBoardLogger`: ``tensorboard/`` event files (``torch.utils.tensorboard``; the
  ``tensorboard`` package), events past the resumed step purged on resume;
* :class:`ProgressReporter`: a ``rich`` progress bar on a terminal, a plain line every ``every``
  steps otherwise (logs, CI, ``typer.testing.CliRunner``).
"""
from __future__ import annotations

import csv
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["CSVLogger", "TensorBoardLogger", "ProgressReporter", "RunLog", "read_tensorboard_scalars"]


class CSVLogger:
    """Rows of numbers to a CSV file with a fixed header.

    With ``resume_step`` the existing file is kept up to that step (rows with ``step >
    resume_step``, written after the checkpoint being resumed, are dropped); otherwise it is
    started afresh. Missing values are written empty; unknown keys raise.
    """

    def __init__(self, path: str | os.PathLike, fields: Sequence[str], resume_step: int | None = None,
                 flush_every: int = 50):
        self.path = Path(path)
        self.fields = list(fields)
        if "step" not in self.fields:
            self.fields.insert(0, "step")
        kept: list[dict] = []
        if resume_step is not None and self.path.is_file():
            with open(self.path, newline="") as fh:
                for row in csv.DictReader(fh):
                    try:
                        if int(row["step"]) <= resume_step:
                            kept.append({k: row.get(k, "") for k in self.fields})
                    except (KeyError, ValueError):
                        continue
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.partial")
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=self.fields)
            w.writeheader()
            w.writerows(kept)
        os.replace(tmp, self.path)
        self._fh = open(self.path, "a", newline="")
        self._w = csv.DictWriter(self._fh, fieldnames=self.fields)
        self._pending = 0
        self.flush_every = flush_every

    def log(self, row: Mapping[str, Any]) -> None:
        unknown = set(row) - set(self.fields)
        if unknown:
            raise KeyError(f"CSVLogger: unknown column(s) {sorted(unknown)}; columns are {self.fields}")
        out = {}
        for k in self.fields:
            v = row.get(k, "")
            if isinstance(v, float):
                v = f"{v:.6g}"
            out[k] = v
        self._w.writerow(out)
        self._pending += 1
        if self._pending >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        self._fh.flush()
        self._pending = 0

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    @staticmethod
    def read(path: str | os.PathLike) -> list[dict]:
        with open(path, newline="") as fh:
            return list(csv.DictReader(fh))


class TensorBoardLogger:
    """Scalars (and images) to TensorBoard event files under ``path``.

    ``resume_step``: events of a previous session with a later step are purged (``purge_step``), so
    a resumed run's curves have no duplicate tail. Without the ``tensorboard`` package it is a no-op
    that says so once (``available`` is False).
    """

    def __init__(self, path: str | os.PathLike, resume_step: int | None = None, enabled: bool = True,
                 note=None):
        self.writer = None
        self.available = False
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as e:       # torch's writer needs the tensorboard package
            if note is not None:
                note(f"TensorBoard logging off: {e} (pip install tensorboard)")
            return
        Path(path).mkdir(parents=True, exist_ok=True)
        self.writer = SummaryWriter(str(path), purge_step=(resume_step + 1) if resume_step else None)
        self.available = True

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        if self.writer is None:
            return
        for k, v in values.items():
            if isinstance(v, (int, float)) and math.isfinite(v):
                self.writer.add_scalar(f"train/{k}", v, step)

    def image(self, tag: str, step: int, rgb: np.ndarray) -> None:
        if self.writer is not None:
            self.writer.add_image(tag, rgb, step, dataformats="HWC")

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def read_tensorboard_scalars(path: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    """Every scalar series of the event files under ``path``: ``{tag: [(step, value), ...]}``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(path), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(s)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class ProgressReporter:
    """Progress of a run from ``start`` to ``total`` steps with the latest losses.

    On a terminal a ``rich`` progress bar (steps, rate, time left, losses); otherwise one plain line
    per :meth:`update` (the engine calls it every ``log_every`` steps and at the end), on ``stream``
    (stderr). ``enabled=False`` prints nothing.
    """

    def __init__(self, total: int, start: int = 0, enabled: bool = True, stream=None, description: str = "train"):
        self.total, self.start, self.enabled = int(total), int(start), enabled
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.perf_counter()
        self._bar = None
        if enabled and bool(getattr(self.stream, "isatty", lambda: False)()):
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)

            self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[losses]}"),
                                 console=Console(file=self.stream), transient=False)
            self._task = self._bar.add_task(description, total=self.total, completed=self.start, losses="")
            self._bar.start()

    def line(self, step: int, metrics: Mapping[str, float]) -> str:
        el = time.perf_counter() - self.t0
        done = step - self.start
        rate = el / done if done > 0 else float("nan")
        eta = rate * (self.total - step) if done > 0 else float("nan")
        m = " ".join(f"{k}={v:.4g}" for k, v in metrics.items())
        return f"step {step}/{self.total} {rate:.3f}s/step eta {_fmt_s(eta)} {m}"

    def update(self, step: int, metrics: Mapping[str, float]) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(self._task, completed=step,
                             losses=" ".join(f"{k}={v:.4g}" for k, v in metrics.items()))
        else:
            print(self.line(step, metrics), file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


class RunLog:
    """What a training session reports, step by step: the values of each step are kept as tensors
    until :meth:`flush` (every ``log_every`` steps and before a checkpoint), which reads them back once,
    stops on a non-finite value, and writes the CSV rows, the TensorBoard scalars and the progress.
    ``write=False`` (ranks other than 0) keeps the figures but writes nothing."""

    def __init__(self, run, fields: Sequence[str], total: int, start: int, resumed: bool, write: bool,
                 tensorboard: bool, progress: bool, progress_keys: Sequence[str], description: str, note=None):
        self.fields = ["step", "epoch", "lr", *[f for f in fields if f not in ("step", "epoch", "lr")], "sec", "data_s"]
        self.csv = CSVLogger(run.log_csv, self.fields, resume_step=start if resumed else None) if write else None
        self.tb = TensorBoardLogger(run.tensorboard, start if resumed else None, tensorboard and write, note)
        self.bar = ProgressReporter(total, start=start, enabled=progress, description=description)
        self.progress_keys, self.note = tuple(progress_keys), note
        self.pending: list[tuple[int, int, Mapping, float, float]] = []
        self.first: dict = {}
        self.last: dict = {}
        self.times: list[float] = []
        self.waits: list[float] = []

    def add(self, step: int, epoch: int, values: Mapping, seconds: float, wait: float) -> None:
        self.pending.append((step, epoch, values, seconds, wait))
        self.times.append(seconds)
        self.waits.append(wait)

    def flush(self, last_checkpoint=None) -> None:
        for s, epoch, logs, dt, wait in self.pending:
            vals = {k: float(v) for k, v in logs.items()}
            bad = {k: v for k, v in vals.items() if not math.isfinite(v)}
            if bad:
                if self.note is not None:
                    self.note(f"non-finite loss at step {s}: {bad}; stopping (last checkpoint: {last_checkpoint})")
                raise FloatingPointError(f"non-finite loss at step {s}: {bad}")
            self.first = self.first or vals
            self.last = vals
            if self.csv is not None:
                self.csv.log({"step": s, "epoch": epoch, **{k: v for k, v in vals.items() if k in self.fields},
                              "sec": dt, "data_s": wait})
            self.tb.scalars(s, {**vals, "sec_per_step": dt})
        if self.pending:
            self.bar.update(self.pending[-1][0], {k: self.last[k] for k in self.progress_keys if k in self.last})
        self.pending.clear()
        if self.csv is not None:
            self.csv.flush()
        self.tb.flush()

    @property
    def median_step_s(self) -> float:
        return float(np.median(self.times)) if self.times else float("nan")

    @property
    def data_wait_fraction(self) -> float:
        return float(np.sum(self.waits) / np.sum(self.times)) if self.times else float("nan")

    def close(self) -> None:
        self.bar.close()
        self.tb.close()
        if self.csv is not None:
            self.csv.close()
