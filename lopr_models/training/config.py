"""The training settings every family shares (:class:`EngineConfig`, the ``"train"`` section of a config
file, extended by each family) and the config-file helpers the families use."""
from __future__ import annotations

import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

__all__ = ["EngineConfig", "ConfigMismatch", "LR_SCHEDULES", "AMP_DTYPES", "RESUME_MUTABLE", "read_config_file",
           "strip_comments", "config_diff"]

LR_SCHEDULES = ("constant", "cosine")
AMP_DTYPES = ("auto", "bfloat16", "float16")


@dataclass(frozen=True)
class EngineConfig:
    """Optimisation, data loading and bookkeeping of :class:`~lopr_models.training.engine.Trainer`."""

    steps: int = 100_000
    #: the global batch: split over the ranks of a distributed run and the accumulation micro-steps
    #: (each process computes ``batch_size / (world_size * accumulate)`` samples per micro-step), so a
    #: config means the same optimisation on one GPU or on many.
    batch_size: int = 16
    accumulate: int = 1            #: gradient accumulation micro-steps per optimisation step
    lr: float = 1e-4               #: AdamW learning rate
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.01
    warmup_steps: int = 0          #: linear learning-rate warm-up
    lr_schedule: str = "constant"  #: constant | cosine (to min_lr_ratio * lr at the last step)
    min_lr_ratio: float = 0.1
    grad_clip: float = 0.0         #: max gradient norm (0: off)
    seed: int = 0
    amp: bool = True               #: mixed precision on CUDA (ignored on CPU unless amp_dtype is set)
    amp_dtype: str = "auto"        #: auto (bfloat16 where supported, else float16 + GradScaler) | bfloat16 | float16
    ema_decay: float = 0.0         #: exponential moving average of the weights (0: off), saved and used by evaluation
    compile: bool = False          #: torch.compile the training graph
    compile_backend: str = "inductor"
    num_workers: int = 2           #: DataLoader worker processes (0: load in the training process)
    prefetch_factor: int = 4       #: batches each worker loads ahead
    deterministic: bool = False    #: torch.use_deterministic_algorithms during training
    log_every: int = 10            #: CSV / TensorBoard flush and progress interval (every step is logged)
    image_every: int = 500         #: image grid interval (0: never)
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3      #: newest checkpoints kept (0: all)
    tensorboard: bool = True

    def __post_init__(self):
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        if self.steps < 0 or self.batch_size < 1 or self.accumulate < 1:
            raise ValueError("steps >= 0, batch_size >= 1 and accumulate >= 1 needed")
        if self.checkpoint_every < 1 or self.log_every < 1:
            raise ValueError("checkpoint_every >= 1 and log_every >= 1 needed")
        if self.lr <= 0 or len(self.betas) != 2 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError("lr must be > 0, betas a pair and min_lr_ratio in [0, 1]")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.amp_dtype not in AMP_DTYPES:
            raise ValueError(f"amp_dtype must be one of {AMP_DTYPES}, got {self.amp_dtype!r}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.num_workers < 0 or self.prefetch_factor < 1:
            raise ValueError("num_workers >= 0 and prefetch_factor >= 1 needed")

    def lr_factor(self, step: int) -> float:
        """The learning-rate multiplier at 0-based step ``step`` (linear warm-up, then the schedule)."""
        f = min(1.0, (step + 1) / self.warmup_steps) if self.warmup_steps > 0 else 1.0
        if self.lr_schedule == "cosine" and self.steps > self.warmup_steps:
            import math

            prog = min(1.0, max(0.0, (step - self.warmup_steps) / max(self.steps - self.warmup_steps, 1)))
            f *= self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * prog))
        return f


#: train fields that may change when resuming (bookkeeping and throughput; the weights do not depend
#: on them). ``steps`` too, but a cosine schedule then changes shape (noted when it happens).
RESUME_MUTABLE = frozenset({"steps", "log_every", "image_every", "num_images", "checkpoint_every", "keep_checkpoints",
                            "num_workers", "prefetch_factor", "tensorboard", "compile", "compile_backend"})


class ConfigMismatch(ValueError):
    """Resuming a run with a configuration that differs from the checkpoint's."""


def strip_comments(d: Mapping | None) -> dict:
    """The keys of a config section that do not start with ``_`` (those are comments)."""
    return {k: v for k, v in (d or {}).items() if not k.startswith("_")}


def read_config_file(path: str | os.PathLike | None, sections: tuple[str, ...]) -> dict:
    """A JSON config file as a dict of its ``sections`` (comments dropped); ``None`` gives ``{}``.
    Errors name the file: JSON syntax (line and column), not an object, unknown sections."""
    if path is None:
        return {}
    from ..jsonfile import read_json

    p = Path(path)
    data = read_json(p, "config file")
    if not isinstance(data, dict):
        raise ValueError(f"{p}: a config file is a JSON object")
    data = strip_comments(data)
    unknown = set(data) - set(sections)
    if unknown:
        raise ValueError(f"{p}: unknown section(s) {sorted(unknown)}; sections are {', '.join(sections)}")
    return data


def config_diff(a: Mapping, b: Mapping, prefix: str = "") -> list[str]:
    """``"key: a -> b"`` for every (nested) key where two config dicts differ."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return out


def field_names(cls: type) -> set[str]:
    return {f.name for f in fields(cls) if f.init}


def resume_diff(saved: Any, given: Any) -> list[str]:
    """Differences between two train configs outside :data:`RESUME_MUTABLE`."""
    from ..registry import config_to_dict

    a = {k: v for k, v in config_to_dict(saved).items() if k not in RESUME_MUTABLE}
    b = {k: v for k, v in config_to_dict(given).items() if k not in RESUME_MUTABLE}
    return config_diff(a, b, "train.")
