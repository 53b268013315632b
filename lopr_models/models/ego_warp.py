"""Ego-motion warps of the last frame: the classical baselines a learned forecaster must beat.

An ego-centric L-OGM changes mostly because the ego moves. These two models keep the last observed
grid fixed in the world and move the grid's window with the ego:

* ``ego_warp_cv``: constant velocity. The motion between the last two observed frames repeats at
  every future step (frame ``k`` after the last: that motion applied ``k`` times).
* ``ego_warp_plan``: along the planned trajectory, i.e. the future ego poses a trajectory-conditioned
  model is given (``conditioning["pose"]``, the window's poses in the last observed ego frame).

Future frame ``k``'s cell ``(r, c)`` takes the value of the last observed grid at the same world
point (nearest cell, so a map moved by whole cells is reproduced exactly); cells that come from
outside the observed grid are unknown (``unknown``, 0.5). Both are deterministic: every sample is
the same forecast. Poses are used in the plane (x, y, yaw), as the grids are.

Shapes: ``observed`` ``(B, T_O, H, W)``; ``conditioning["pose"]`` ``(B, T, 4, 4)`` with
``pose[:, T_O - 1]`` the identity (what :class:`~lopr_models.data.OGMSequenceDataset` gives with
``trajectory=True``); the constant-velocity warp reads only ``pose[:, T_O - 2]``, the planned one
``pose[:, T_O : T_O + horizon]``. The grid's geometry (``resolution_m``, ``ego_offset_m``) must be the
store's (``ogmkit.grid.GridSpec``; the defaults are the build's).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..registry import register_model
from ..ego_frame import (STORE_RESOLUTION_M, OnStoreGrid, future_poses, planar,  # noqa: F401  (planar: re-exported)
                         warp_frames, window_pose)
from .base import Predictor, conditioning_for

__all__ = ["EgoWarpConfig", "EgoWarp", "EgoCompensated", "EGO_OPTIONS", "planar", "warp_last_frame"]


@dataclass(frozen=True)
class EgoWarpConfig:
    """``motion``: ``constant_velocity`` or ``planned``; the grid geometry of the store."""

    motion: str = "constant_velocity"
    resolution_m: float = STORE_RESOLUTION_M
    ego_offset_m: tuple = (0.0, 0.0)     #: the ego origin relative to the grid centre (x, y), metres
    unknown: float = 0.5                 #: the value of cells that enter the grid

    def __post_init__(self):
        if self.motion not in ("constant_velocity", "planned"):
            raise ValueError(f"EgoWarpConfig.motion must be 'constant_velocity' or 'planned', got {self.motion!r}")
        if not self.resolution_m > 0:
            raise ValueError(f"EgoWarpConfig.resolution_m must be positive, got {self.resolution_m}")
        if not 0.0 <= self.unknown <= 1.0:
            raise ValueError(f"EgoWarpConfig.unknown must be a probability, got {self.unknown}")


def warp_last_frame(last: Tensor, last_from_future: Tensor, res: float, offset: tuple = (0.0, 0.0),
                    unknown: float = 0.5) -> Tensor:
    """``last`` ``(B, H, W)`` seen from each future ego frame: ``last_from_future`` ``(B, F, 3, 3)``
    planar poses of the future frames in the last frame. Returns ``(B, F, H, W)``, nearest cell."""
    frames = last[:, None].expand(-1, last_from_future.shape[1], -1, -1)
    return warp_frames(frames, last_from_future, res, offset, unknown)


@register_model("ego_warp_cv", config=EgoWarpConfig)
@register_model("ego_warp_plan", config=EgoWarpConfig, motion="planned")
class EgoWarp(OnStoreGrid, Predictor):
    """The last observed frame moved with the ego (module docstring). No parameters."""

    conditioning_keys = ("pose",)

    def _predict(self, observed: Tensor, horizon: int, num_samples: int, conditioning: dict,
                 generator: torch.Generator | None) -> Tensor:
        pose = window_pose(conditioning, self.registry_name or "EgoWarp", observed.device)
        if pose.ndim != 4 or pose.shape[0] != observed.shape[0] or pose.shape[-2:] != (4, 4):
            raise ValueError(f"conditioning['pose'] must be (B, T, 4, 4) with B = {observed.shape[0]}, "
                             f"got {tuple(pose.shape)}")
        future = future_poses(pose, observed.shape[1], horizon, self.config.motion)
        cfg = self.config
        out = warp_last_frame(observed[:, -1], future, cfg.resolution_m, tuple(cfg.ego_offset_m), cfg.unknown)
        out = out.to(observed.dtype)
        return out[:, None].expand(-1, num_samples, -1, -1, -1).clone()


EGO_OPTIONS = {"cv": "constant_velocity", "plan": "planned"}


class EgoCompensated(OnStoreGrid, Predictor):
    """Any predictor run in the last observed ego frame: the observed frames are moved into it
    (:func:`~lopr_models.ego_frame.to_last_observed`, with the window's observed poses), ``inner``
    forecasts there, and each forecast frame is moved to its future ego frame by constant velocity or
    the planned trajectory (``config.motion``). The inner model then only has to forecast what moves
    in the world; the ego's own motion is geometry. With ``fixed_frame`` inside it is exactly
    :class:`EgoWarp`. Spec: ``MODEL::ego=cv`` or ``MODEL::ego=plan`` (``lopr eval``, ``lopr predict``).

    Where cells entered the grid during the observed frames, the aligned frames hold ``unknown``:
    an inner model trained on aligned windows (``train.ego_frame``) has seen the same."""

    def __init__(self, inner: Predictor, config: EgoWarpConfig):
        super().__init__(config)
        self.inner = inner

    @property
    def is_stochastic(self) -> bool:
        return bool(getattr(self.inner, "is_stochastic", True))

    @property
    def conditioning_keys(self):
        return tuple(dict.fromkeys(tuple(getattr(self.inner, "conditioning_keys", ())) + ("pose",)))

    def _predict(self, observed: Tensor, horizon: int, num_samples: int, conditioning: dict,
                 generator: torch.Generator | None) -> Tensor:
        from ..ego_frame import to_future_frames, to_last_observed

        pose = window_pose(conditioning, "an ego-compensated model (MODEL::ego=...)", observed.device)
        t_obs, cfg = observed.shape[1], self.config
        geometry = (cfg.resolution_m, tuple(cfg.ego_offset_m), cfg.unknown)
        aligned = to_last_observed(observed, pose[:, :t_obs], *geometry)
        pred = self.inner.predict(aligned, horizon, num_samples, conditioning_for(self.inner, conditioning), generator)
        return to_future_frames(pred, pose, t_obs, cfg.motion, *geometry).to(observed.dtype)
