"""A forecast from the last observed ego frame with the cells that enter the grid filled by a second model.

A model that forecasts in the last observed ego frame (a LOPR with ``ego_frame``, ``ego_warp_*``,
``MODEL::ego=...``) and moves its forecast to the future ego frames has nothing to say about the
cells the ego drives into: they lie outside the last observed grid, and the move leaves them
``unknown`` (0.5). At 10 m/s that is about a fifth of a 128 x 128 grid at 1/3 m after 1.5 s. A
forecaster that works in each frame's own ego frame (the paper's LOPR) does fill them, from what
it learned of the scenes' layout. :class:`EgoFilled` takes each cell from where it is best known:

* cells whose world point lay inside the last observed grid: the ego-frame model's forecast;
* cells from outside it: the own-frame model's forecast, sample ``k`` with sample ``k``.

Which cells came from outside is geometry alone (the same future poses, constant velocity or
planned, that moved the ego-frame forecast), never the forecast's values. Spec: ``SEEN::fill=FILL``
(``lopr eval``, ``lopr predict``), e.g. ``runs/lopr_ego_cv::decode=residual::fill=runs/lopr``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..ego_frame import STORE_RESOLUTION_M, OnStoreGrid, covered_cells, future_poses, window_pose
from .base import Predictor, conditioning_for

__all__ = ["EgoFillConfig", "EgoFilled", "ego_motion_of", "split_fill_spec", "FILL_OPTION"]

#: the spec suffix that names the filling model (the last ``::fill=`` of a spec)
FILL_OPTION = "::fill="


@dataclass(frozen=True)
class EgoFillConfig:
    """``motion``: the ego-frame model's (``constant_velocity`` or ``planned``); the store's grid geometry."""

    motion: str = "constant_velocity"
    resolution_m: float = STORE_RESOLUTION_M
    ego_offset_m: tuple = (0.0, 0.0)


def split_fill_spec(spec: str) -> tuple[str, str] | None:
    """``"SEEN::fill=FILL"`` -> ``(SEEN, FILL)``; None for a spec without a fill option."""
    seen, sep, fill = str(spec).rpartition(FILL_OPTION)
    if not sep:
        return None
    if not seen or not fill:
        raise ValueError(f"model spec {spec!r}: expected SEEN::fill=FILL, two model specs")
    return seen, fill


def ego_motion_of(model: Predictor) -> str:
    """The motion by which ``model`` moves its forecast out of the last observed ego frame."""
    cfg = getattr(model, "config", None)
    frame = getattr(cfg, "ego_frame", "none")
    if frame != "none":
        return frame
    motion = getattr(cfg, "motion", None)
    if motion in ("constant_velocity", "planned"):
        return motion
    raise ValueError(f"fill= completes a forecast made in the last observed ego frame (a LOPR with ego_frame, "
                     f"ego_warp_cv / ego_warp_plan, MODEL::ego=...); {type(model).__name__} forecasts in its own frames")


class EgoFilled(OnStoreGrid, Predictor):
    """``seen`` (an ego-frame forecaster) where the last observed grid saw the cell, ``fill`` elsewhere
    (module docstring). Both draw ``num_samples`` samples; sample ``k`` is made of both samples ``k``."""

    def __init__(self, seen: Predictor, fill: Predictor, config: EgoFillConfig):
        super().__init__(config)
        self.seen, self.fill = seen, fill

    @property
    def is_stochastic(self) -> bool:
        return any(bool(getattr(m, "is_stochastic", True)) for m in (self.seen, self.fill))

    @property
    def conditioning_keys(self):
        keys = tuple(getattr(self.seen, "conditioning_keys", ())) + tuple(getattr(self.fill, "conditioning_keys", ()))
        return tuple(dict.fromkeys(keys + ("pose",)))

    def seen_mask(self, pose: Tensor, t_obs: int, horizon: int, shape: tuple[int, int]) -> Tensor:
        """``(B, horizon, H, W)`` bool: the future cells whose world point lay inside the last observed grid."""
        cfg = self.config
        future = future_poses(pose, t_obs, horizon, cfg.motion)                          # (B, F, 3, 3)
        return covered_cells(future, shape, cfg.resolution_m, tuple(cfg.ego_offset_m))

    def _predict(self, observed: Tensor, horizon: int, num_samples: int, conditioning: dict,
                 generator: torch.Generator | None) -> Tensor:
        cond = conditioning or {}
        pose = window_pose(cond, "a filled ego-frame forecast (SEEN::fill=FILL)", observed.device)
        seen = self.seen.predict(observed, horizon, num_samples, conditioning_for(self.seen, cond), generator)
        fill = self.fill.predict(observed, horizon, num_samples, conditioning_for(self.fill, cond), generator)
        mask = self.seen_mask(pose, observed.shape[1], horizon, tuple(observed.shape[-2:]))
        return torch.where(mask[:, None], seen, fill.to(seen.dtype))
