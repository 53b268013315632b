"""lopr_models: forecasting models for L-OGM sequences (LOPR and baselines).

    from lopr_models import create_model, list_models, load_checkpoint, load_model

    list_models()                                    # registered names: fixed_frame, lopr, vaegan, ...
    model = load_model("runs/lopr")                  # a registered name, a checkpoint or a run directory
    out = model.predict(observed, horizon=15, num_samples=10)

The names below import lazily (``import lopr_models`` alone does not import torch).
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "create_model": "lopr_models.models",
    "list_models": "lopr_models.models",
    "get_model_entry": "lopr_models.models",
    "Predictor": "lopr_models.models.base",
    "register_model": "lopr_models.registry",
    "load_checkpoint": "lopr_models.checkpoint",
    "save_checkpoint": "lopr_models.checkpoint",
    "load_model": "lopr_models.checkpoint",
    "Trainer": "lopr_models.training",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'lopr_models' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
