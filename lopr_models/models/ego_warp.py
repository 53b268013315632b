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
from .base import Predictor

__all__ = ["EgoWarpConfig", "EgoWarp", "planar", "warp_last_frame"]


@dataclass(frozen=True)
class EgoWarpConfig:
    """``motion``: ``constant_velocity`` or ``planned``; the grid geometry of the store."""

    motion: str = "constant_velocity"
    resolution_m: float = 1.0 / 3.0
    ego_offset_m: tuple = (0.0, 0.0)     #: the ego origin relative to the grid centre (x, y), metres
    unknown: float = 0.5                 #: the value of cells that enter the grid

    def __post_init__(self):
        if self.motion not in ("constant_velocity", "planned"):
            raise ValueError(f"EgoWarpConfig.motion must be 'constant_velocity' or 'planned', got {self.motion!r}")
        if not self.resolution_m > 0:
            raise ValueError(f"EgoWarpConfig.resolution_m must be positive, got {self.resolution_m}")
        if not 0.0 <= self.unknown <= 1.0:
            raise ValueError(f"EgoWarpConfig.unknown must be a probability, got {self.unknown}")


def planar(pose: Tensor) -> Tensor:
    """``(..., 4, 4)`` rigid poses -> ``(..., 3, 3)`` planar ones (x, y and the yaw of the x axis)."""
    yaw = torch.atan2(pose[..., 1, 0], pose[..., 0, 0])
    c, s = torch.cos(yaw), torch.sin(yaw)
    out = torch.zeros(pose.shape[:-2] + (3, 3), dtype=pose.dtype, device=pose.device)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    out[..., 0, 2], out[..., 1, 2], out[..., 2, 2] = pose[..., 0, 3], pose[..., 1, 3], 1.0
    return out


def warp_last_frame(last: Tensor, last_from_future: Tensor, res: float, offset: tuple = (0.0, 0.0),
                    unknown: float = 0.5) -> Tensor:
    """``last`` ``(B, H, W)`` seen from each future ego frame: ``last_from_future`` ``(B, F, 3, 3)``
    planar poses of the future frames in the last frame. Returns ``(B, F, H, W)``, nearest cell."""
    from ogmkit.grid import GridSpec             # the one grid convention (ogmkit/grid.py)

    b, h, w = last.shape
    grid = GridSpec(shape=(h, w), resolution_m=res, ego_offset_m=tuple(offset))
    cell_from_ego = torch.tensor(grid.cell_from_ego, dtype=torch.float64, device=last.device)
    ego_from_cell = torch.tensor(grid.ego_from_cell, dtype=torch.float64, device=last.device)
    rows, cols = torch.meshgrid(torch.arange(h, dtype=torch.float64, device=last.device),
                                torch.arange(w, dtype=torch.float64, device=last.device), indexing="ij")
    cells = torch.stack([rows.flatten(), cols.flatten(), torch.ones(h * w, dtype=torch.float64, device=last.device)])
    m = cell_from_ego @ last_from_future.to(torch.float64) @ ego_from_cell          # (B, F, 3, 3)
    src = m @ cells                                                                   # (B, F, 3, H*W)
    r = torch.floor(src[:, :, 0] + 0.5).long()
    c = torch.floor(src[:, :, 1] + 0.5).long()
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    flat = (r.clamp(0, h - 1) * w + c.clamp(0, w - 1)).flatten(1)                     # (B, F*H*W)
    values = torch.gather(last.flatten(1), 1, flat).view_as(r)
    out = torch.where(inside, values, torch.full_like(values, unknown))
    return out.view(b, -1, h, w)


@register_model("ego_warp_cv", config=EgoWarpConfig)
@register_model("ego_warp_plan", config=EgoWarpConfig, motion="planned")
class EgoWarp(Predictor):
    """The last observed frame moved with the ego (module docstring). No parameters."""

    conditioning_keys = ("pose",)

    def _future_poses(self, pose: Tensor, t_obs: int, horizon: int) -> Tensor:
        """``(B, horizon, 3, 3)``: each future frame's planar pose in the last observed frame."""
        if self.config.motion == "planned":
            if pose.shape[1] < t_obs + horizon:
                raise ValueError(f"ego_warp_plan needs the poses of {t_obs} observed + {horizon} future frames, "
                                 f"conditioning['pose'] has {pose.shape[1]}")
            return planar(pose[:, t_obs:t_obs + horizon])
        if t_obs < 2:                         # no motion observed: the fixed frame
            step = torch.eye(3, dtype=pose.dtype, device=pose.device).expand(pose.shape[0], 3, 3)
        else:
            step = torch.linalg.inv(planar(pose[:, t_obs - 2].to(torch.float64)))   # last_from_next
        steps = [step]
        for _ in range(horizon - 1):
            steps.append(steps[-1] @ step)
        return torch.stack(steps, 1)

    def _predict(self, observed: Tensor, horizon: int, num_samples: int, conditioning: dict,
                 generator: torch.Generator | None) -> Tensor:
        pose = (conditioning or {}).get("pose")
        if pose is None:
            raise ValueError(f"{self.registry_name or 'EgoWarp'} needs conditioning['pose'] (the window's ego poses "
                             "in the last observed frame; OGMSequenceDataset(trajectory=True) gives them)")
        pose = torch.as_tensor(pose, device=observed.device)
        if pose.ndim != 4 or pose.shape[0] != observed.shape[0] or pose.shape[-2:] != (4, 4):
            raise ValueError(f"conditioning['pose'] must be (B, T, 4, 4) with B = {observed.shape[0]}, "
                             f"got {tuple(pose.shape)}")
        future = self._future_poses(pose.to(torch.float64), observed.shape[1], horizon)
        cfg = self.config
        out = warp_last_frame(observed[:, -1], future, cfg.resolution_m, tuple(cfg.ego_offset_m), cfg.unknown)
        out = out.to(observed.dtype)
        return out[:, None].expand(-1, num_samples, -1, -1, -1).clone()
