"""The training settings every family shares (:class:`EngineConfig`, the ``"train"`` section of a config
file, extended by each family) and the config-file helpers the families use.

Every failure to read a config raises :class:`ConfigError` (a ValueError) with a one-line message that
starts with where the value came from and names the key: ``F.json: not JSON (line 3, column 9: ...)``,
``F.json: unknown key 'model.hiden' (did you mean 'hidden'?); keys of model are ...``,
``F.json: train.lr must be float, got str 'abc'``, ``F.json: train.batch_size = 0: ... batch_size >= 1 ...``;
a ``--set KEY=VALUE`` override is named ``--set KEY`` instead of the file."""
from __future__ import annotations

import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

from ..jsonfile import ConfigError, check_config, config_from_dict

__all__ = ["EngineConfig", "ConfigMismatch", "ConfigError", "LR_SCHEDULES", "AMP_DTYPES", "RESUME_MUTABLE",
           "read_config_file", "strip_comments", "config_diff", "section", "check_overrides", "train_config",
           "apply_overrides", "state_config"]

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
    :class:`ConfigError` naming the file: JSON syntax (line and column), not an object, unknown sections;
    ``FileNotFoundError`` when it does not exist."""
    if path is None:
        return {}
    import difflib

    from ..jsonfile import read_json

    p = Path(path)
    data = read_json(p, "config file", ConfigError)
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: a config file is a JSON object, got {type(data).__name__}", str(p))
    data = strip_comments(data)
    unknown = [k for k in data if k not in sections]
    if unknown:
        said = ", ".join(f"'{k}'" + (f" (did you mean '{m[0]}'?)" if (m := difflib.get_close_matches(k, sections, 1))
                                     else "") for k in unknown)
        raise ConfigError(f"{p}: unknown section{'s' if len(unknown) > 1 else ''} {said}; sections are "
                          f"{', '.join(sections)}", str(p))
    return data


def section(data: Mapping, key: str, source: str, path: str | None = None) -> dict:
    """The object ``data[key]`` without its comments (``{}`` when absent); ConfigError when it is not an object."""
    value = data.get(key)
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{source}: {path or key} must be an object, got {type(value).__name__} {value!r:.60}",
                          source)
    return strip_comments(value)


def _origins(overrides: Mapping, named: Mapping[str, str] | None) -> dict[str, str]:
    return {k: (named or {}).get(k, f"--set {k}") for k in overrides}


def check_overrides(config_cls: type, overrides: Mapping[str, Any], named: Mapping[str, str] | None = None) -> dict:
    """``--set`` values checked one by one against the train fields (unknown key, type), each error naming
    ``--set KEY`` (or ``named[KEY]``, e.g. ``--steps``); the converted values."""
    out: dict[str, Any] = {}
    for k, v in overrides.items():
        out.update(check_config(config_cls, {k: v}, source=_origins({k: v}, named)[k], path="train"))
    return out


def train_config(config_cls: type, file_values: Mapping, overrides: Mapping, source: str,
                 named: Mapping[str, str] | None = None):
    """The train config of a file's ``"train"`` section plus the overrides (which win), checked: errors name
    the file, or ``--set KEY`` for a key that came from the overrides."""
    overrides = check_overrides(config_cls, overrides, named)
    return config_from_dict(config_cls, {**file_values, **overrides}, source=source, path="train", comments=True,
                            origins=_origins(overrides, named))


def apply_overrides(config: Any, overrides: Mapping[str, Any], named: Mapping[str, str] | None = None):
    """``dataclasses.replace(config, **overrides)``, checked; a refused value names its ``--set KEY``."""
    if not overrides:
        return config
    overrides = check_overrides(type(config), overrides, named)
    values = {f.name: getattr(config, f.name) for f in fields(config) if f.init}
    origins = _origins(overrides, named)
    return config_from_dict(type(config), {**values, **overrides}, source=", ".join(origins.values()), path="train",
                            origins=origins, fixed=[k for k in values if k not in overrides])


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


def state_config(config_cls: type, state: Mapping, key: str, ckpt: str | os.PathLike):
    """The config saved under the dotted ``key`` of a training state, checked: a
    :class:`~lopr_models.checkpoint.CheckpointError` naming ``training_state.pt`` when it is absent or
    does not fit ``config_cls`` (a hand-edited or foreign state)."""
    from ..checkpoint import TRAINING_STATE_FILE, CheckpointConfigInvalid, CheckpointError

    src = str(Path(ckpt) / TRAINING_STATE_FILE)
    value: Any = state
    for part in key.split("."):
        value = value.get(part) if isinstance(value, Mapping) else None
    if not isinstance(value, Mapping):
        raise CheckpointError(f"{src}: damaged training state ({key} is {type(value).__name__}, not a config)")
    try:
        return config_from_dict(config_cls, value, source=src, path=key)
    except ConfigError as e:
        raise CheckpointConfigInvalid(str(e), e.source, e.path, e.problem) from None
