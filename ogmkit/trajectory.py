"""Planned ego trajectory, derived from the poses of a scene."""
from __future__ import annotations

import numpy as np


def future_positions(world_from_ego: np.ndarray, t: int, horizon: int, stride: int = 1) -> np.ndarray:
    """Future ego positions relative to frame ``t``.

    ``world_from_ego``: (T, 4, 4). Returns (horizon, 3) float32: the positions (x, y, z, metres) of
    frames ``t + stride * k`` for k = 1..horizon in the ego frame of frame ``t``; indices past the end
    of the scene repeat the last pose (the ego is assumed to stop).
    """
    T = len(world_from_ego)
    if not 0 <= t < T:
        raise IndexError(f"frame {t} outside the scene's {T} frames")
    idx = np.minimum(t + stride * np.arange(1, horizon + 1), T - 1)
    ego_from_world = np.linalg.inv(world_from_ego[t])
    p = world_from_ego[idx, :3, 3]
    return (p @ ego_from_world[:3, :3].T + ego_from_world[:3, 3]).astype(np.float32)
