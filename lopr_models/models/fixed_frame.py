"""FixedFrame: the trivial baseline that repeats the last observed frame over the whole horizon."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..registry import register_model
from .base import Predictor

__all__ = ["FixedFrameConfig", "FixedFrame"]


@dataclass(frozen=True)
class FixedFrameConfig:
    """No options and no learnable parameters."""


@register_model("fixed_frame", config=FixedFrameConfig)
class FixedFrame(Predictor):
    """Forecast = the last observation, for every future frame and every sample (deterministic)."""

    def _predict(self, observed: Tensor, horizon: int, num_samples: int, conditioning: dict,
                 generator: torch.Generator | None) -> Tensor:
        last = observed[:, -1]
        b, h, w = last.shape
        # A fresh tensor, not a view: callers may write into the forecast.
        return last[:, None, None].expand(b, num_samples, horizon, h, w).clone()
