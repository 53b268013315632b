"""Ego-motion geometry of L-OGM windows: frames moved between ego frames by known planar poses.

An ego-centric L-OGM changes mostly because the ego moves. These functions move grids between ego
frames so that a forecaster can work in one fixed frame (the last observed one) and its forecast can
be moved back to each future ego frame:

* :func:`warp_frames`: frame ``f`` of a sequence seen from another ego pose (nearest cell; cells that
  come from outside the source grid are ``unknown``);
* :func:`to_last_observed`: a window's frames all seen from its last observed ego frame (the static
  world then stands still in the window);
* :func:`future_poses`: the future ego poses in the last observed frame, by constant velocity (the
  motion between the last two observed frames repeated) or from the planned trajectory.

Conventions: poses are ``(B, T, 4, 4)`` rigid transforms of each frame's ego into the last observed
ego frame (``pose[:, T_O - 1]`` is the identity, as :class:`~lopr_models.data.OGMSequenceDataset`
gives with ``trajectory=True``), used in the plane (x, y and the yaw of the x axis). The grid's
geometry (``resolution_m``, ``ego_offset_m``) is the store's :class:`ogmkit.grid.GridSpec`.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["planar", "warp_frames", "to_last_observed", "future_poses", "covered_cells", "to_future_frames",
           "window_pose", "MOTIONS",
           "STORE_RESOLUTION_M", "grid_geometry", "OnStoreGrid"]

MOTIONS = ("constant_velocity", "planned")
#: the cell size of the stores ``ogmkit build`` writes by default (ogmkit.grid.GridSpec)
STORE_RESOLUTION_M = 1.0 / 3.0


def planar(pose: Tensor) -> Tensor:
    """``(..., 4, 4)`` rigid poses -> ``(..., 3, 3)`` planar ones (x, y and the yaw of the x axis)."""
    yaw = torch.atan2(pose[..., 1, 0], pose[..., 0, 0])
    c, s = torch.cos(yaw), torch.sin(yaw)
    out = torch.zeros(pose.shape[:-2] + (3, 3), dtype=pose.dtype, device=pose.device)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    out[..., 0, 2], out[..., 1, 2], out[..., 2, 2] = pose[..., 0, 3], pose[..., 1, 3], 1.0
    return out


def grid_geometry(grid) -> tuple[float, tuple[float, float]]:
    """``(resolution_m, ego_offset_m)`` of an :class:`ogmkit.grid.GridSpec`: what the warps need."""
    res = float(grid.resolution_m)
    if not res > 0:
        raise ValueError(f"a grid's cell size must be positive, got {grid.resolution_m}")
    return res, tuple(float(v) for v in grid.ego_offset_m)


class OnStoreGrid:
    """Mixin of the predictors whose config has ``resolution_m`` and ``ego_offset_m``: they take a
    store's grid geometry (:func:`lopr_models.models.base.use_grid`)."""

    def adopt_grid(self, grid) -> None:
        import dataclasses

        res, offset = grid_geometry(grid)
        self.config = dataclasses.replace(self.config, resolution_m=res, ego_offset_m=offset)


def warp_frames(frames: Tensor, source_from_target: Tensor, res: float, offset: tuple = (0.0, 0.0),
                unknown: float = 0.5) -> Tensor:
    """Each frame ``frames[:, f]`` ``(B, F, H, W)`` seen from a target ego frame, given that frame's
    planar pose in the frame's own ego frame, ``source_from_target`` ``(B, F, 3, 3)``. Returns
    ``(B, F, H, W)``: target cell ``(r, c)`` takes the source cell at the same world point (nearest
    cell, so grids moved by whole cells are reproduced exactly), ``unknown`` outside the source grid."""
    from ogmkit.grid import GridSpec             # the one grid convention (ogmkit/grid.py)

    b, f, h, w = frames.shape
    dev = frames.device
    grid = GridSpec(shape=(h, w), resolution_m=res, ego_offset_m=tuple(offset))
    cell_from_ego = torch.tensor(grid.cell_from_ego, dtype=torch.float64, device=dev)
    ego_from_cell = torch.tensor(grid.ego_from_cell, dtype=torch.float64, device=dev)
    rows, cols = torch.meshgrid(torch.arange(h, dtype=torch.float64, device=dev),
                                torch.arange(w, dtype=torch.float64, device=dev), indexing="ij")
    cells = torch.stack([rows.flatten(), cols.flatten(), torch.ones(h * w, dtype=torch.float64, device=dev)])
    m = cell_from_ego @ source_from_target.to(torch.float64) @ ego_from_cell         # (B, F, 3, 3)
    src = m @ cells                                                                   # (B, F, 3, H*W)
    r = torch.floor(src[:, :, 0] + 0.5).long()
    c = torch.floor(src[:, :, 1] + 0.5).long()
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    flat = r.clamp(0, h - 1) * w + c.clamp(0, w - 1)                                  # (B, F, H*W)
    values = torch.gather(frames.reshape(b, f, h * w), 2, flat)
    out = torch.where(inside, values, torch.full_like(values, unknown))
    return out.view(b, f, h, w)


def to_last_observed(frames: Tensor, pose: Tensor, res: float, offset: tuple = (0.0, 0.0),
                     unknown: float = 0.5) -> Tensor:
    """A window's frames ``(B, T, H, W)`` all seen from the last observed ego frame, given each frame's
    pose in it, ``pose`` ``(B, T, 4, 4)`` (the last observed frame is the identity, so it is unchanged)."""
    if pose.ndim != 4 or pose.shape[:2] != frames.shape[:2] or pose.shape[-2:] != (4, 4):
        raise ValueError(f"pose must be (B, T, 4, 4) for frames {tuple(frames.shape)}, got {tuple(pose.shape)}")
    frame_from_last = torch.linalg.inv(planar(pose.to(torch.float64)))
    return warp_frames(frames, frame_from_last, res, offset, unknown).to(frames.dtype)


def future_poses(pose: Tensor, t_obs: int, horizon: int, motion: str = "constant_velocity") -> Tensor:
    """``(B, horizon, 3, 3)``: each future frame's planar pose in the last observed frame.

    ``constant_velocity`` reads only ``pose[:, t_obs - 2]`` (the fixed frame when ``t_obs < 2``);
    ``planned`` reads ``pose[:, t_obs : t_obs + horizon]``, the planned trajectory."""
    pose = pose.to(torch.float64)
    if motion == "planned":
        if pose.shape[1] < t_obs + horizon:
            raise ValueError(f"the planned motion needs the poses of {t_obs} observed + {horizon} future frames, "
                             f"conditioning['pose'] has {pose.shape[1]}")
        return planar(pose[:, t_obs:t_obs + horizon])
    if motion != "constant_velocity":
        raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
    if t_obs < 2:                         # no motion observed: the fixed frame
        step = torch.eye(3, dtype=pose.dtype, device=pose.device).expand(pose.shape[0], 3, 3)
    else:
        step = torch.linalg.inv(planar(pose[:, t_obs - 2]))                         # last_from_next
    steps = [step]
    for _ in range(horizon - 1):
        steps.append(steps[-1] @ step)
    return torch.stack(steps, 1)


def covered_cells(future: Tensor, shape: tuple[int, int], res: float, offset: tuple = (0.0, 0.0)) -> Tensor:
    """``(B, F, H, W)`` bool: the cells of each future frame whose world point lies inside the last
    observed grid, given the future frames' planar poses in it (``future`` ``(B, F, 3, 3)``,
    :func:`future_poses`). Geometry alone: the cells a move of the last grid fills."""
    ones = torch.ones(future.shape[0], future.shape[1], *shape, device=future.device)
    return warp_frames(ones, future, res, offset, unknown=0.0) > 0.5


def to_future_frames(forecast: Tensor, pose: Tensor, t_obs: int, motion: str, res: float,
                     offset: tuple = (0.0, 0.0), unknown: float = 0.5) -> Tensor:
    """A forecast made in the last observed ego frame, ``(B, K, F, H, W)``, each frame moved to its future
    ego frame (:func:`future_poses` of ``motion``; every sample ``k`` moves the same way)."""
    b, k, f = forecast.shape[:3]
    fut = future_poses(pose, t_obs, f, motion)                                            # (B, F, 3, 3)
    fut = fut[:, None].expand(b, k, *fut.shape[1:]).reshape(b * k, *fut.shape[1:])
    out = warp_frames(forecast.reshape(b * k, *forecast.shape[2:]), fut, res, offset, unknown)
    return out.view(forecast.shape).to(forecast.dtype)


def window_pose(conditioning, who: str, device, why: str = "") -> Tensor:
    """``conditioning["pose"]`` on ``device``: the window's ego poses in its last observed frame, which
    ``who`` (the model, in words) needs, ``why`` (a clause, optional); a one-line error when they are
    not given."""
    pose = (conditioning or {}).get("pose")
    if pose is None:
        reason = f" ({why})" if why else ""
        raise ValueError(f"{who}{reason} needs conditioning['pose'] (the window's ego poses in the last observed "
                         "frame; OGMSequenceDataset(trajectory=True) gives them)")
    return torch.as_tensor(pose, device=device)
