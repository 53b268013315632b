"""The cells the ego drives into, filled from the map of each future frame: a learned inpainter.

A forecast made in the last observed ego frame and moved to the future ego frames (the ego warps,
an ego-frame LOPR) knows nothing of the cells that enter the grid: the move leaves them ``unknown``.
At 10 m/s that is about a fifth of the grid after 1.5 s and two fifths after 3 s. What lies there
was never observed, but the map says where the road goes, and the HD map is known ahead of time for
any planned pose. This model predicts those cells for each future frame from

* the last observed grid moved to that frame along the planned trajectory (its three IS classes
  as one-hot channels), and a channel saying which cells that move covers;
* the frame's map raster (``drivable_area``, ``stop_line``, ``ped_crossing``), unless ``use_map`` is
  off: ``map_fill_blind`` is the same network without the map, the ablation that says what the map adds;
* the frame's time after the last observed one.

A small U-Net (three poolings to 16 x 16, so a cell sees about 50 m of its surroundings) gives each
uncovered cell the logits of the three Image-Similarity classes (occupied ``p >= 0.85``, occluded,
free ``p < 0.2``), trained by cross-entropy on those cells only. It predicts the most likely class
(1.0, 0.5 or 0.0); covered cells keep the moved grid's value, so on its own it is ``ego_warp_plan``
with the entering cells filled. Its use is as the fill of an ego-frame forecast,
``SEEN::fill=RUN_DIR`` (:mod:`lopr_models.models.ego_fill`). Deterministic: every sample is the same.

Shapes: ``observed`` ``(B, T_O, H, W)``; ``conditioning["pose"]`` ``(B, T_O + F, 4, 4)`` (the planned
poses); ``conditioning["map"]`` ``(B, T_O + F, 3, H, W)`` 0/1, the map of every observed and future
frame in that frame's ego frame (what :class:`~lopr_models.data.OGMSequenceDataset` gives with
``maps=True``). Trained with ``lopr train baseline`` (the training contract of
:mod:`lopr_models.training.baselines`, with ``conditioning``).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..ego_frame import STORE_RESOLUTION_M, OnStoreGrid, covered_cells, future_poses, window_pose
from ..metrics import FREE_THRESHOLD, OCCUPIED_THRESHOLD
from ..registry import register_model
from .base import Predictor
from .ego_warp import warp_last_frame

__all__ = ["MapFillConfig", "MapFill", "CLASS_VALUES"]

#: the probability predicted for each class index (occupied, occluded, free: lopr_models.metrics' order)
CLASS_VALUES = (1.0, 0.5, 0.0)
MAP_LAYERS = 3


@dataclass(frozen=True)
class MapFillConfig:
    """``channels``: the U-Net's widths at 1/2, 1/4, 1/8 and 1/16 of the grid; ``train_frames``: the
    future frames of each window one training step uses (drawn at random); ``time_scale``: frames per
    unit of the time channel."""

    use_map: bool = True
    channels: tuple = (16, 32, 48, 64)
    train_frames: int = 4
    time_scale: float = 30.0
    resolution_m: float = STORE_RESOLUTION_M
    ego_offset_m: tuple = (0.0, 0.0)

    def __post_init__(self):
        if len(self.channels) != 4 or any(int(c) < 1 for c in self.channels):
            raise ValueError(f"MapFillConfig.channels must be four positive widths, got {self.channels!r}")
        if int(self.train_frames) < 1:
            raise ValueError(f"MapFillConfig.train_frames must be >= 1, got {self.train_frames}")
        if not self.time_scale > 0 or not self.resolution_m > 0:
            raise ValueError("MapFillConfig.time_scale and resolution_m must be positive")


def _block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    groups = 4 if c_out % 4 == 0 else 1
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1), nn.GroupNorm(groups, c_out), nn.SiLU(),
                         nn.Conv2d(c_out, c_out, 3, 1, 1), nn.GroupNorm(groups, c_out), nn.SiLU())


class _UNet(nn.Module):
    """``(N, c_in, H, W)`` -> ``(N, 3, H, W)`` logits; H and W divisible by 16."""

    def __init__(self, c_in: int, widths: tuple):
        super().__init__()
        w = [int(c) for c in widths]
        self.down = nn.ModuleList([_block(c_in, w[0], 2), _block(w[0], w[1], 2), _block(w[1], w[2], 2),
                                   _block(w[2], w[3], 2)])
        self.up = nn.ModuleList([_block(w[3] + w[2], w[2]), _block(w[2] + w[1], w[1]), _block(w[1] + w[0], w[0])])
        self.head = nn.Sequential(nn.Conv2d(w[0] + c_in, w[0], 3, 1, 1), nn.SiLU(), nn.Conv2d(w[0], 3, 1))

    def forward(self, x: Tensor) -> Tensor:
        skips, h = [], x
        for block in self.down:
            h = block(h)
            skips.append(h)
        for block, skip in zip(self.up, reversed(skips[:-1])):
            h = nn.functional.interpolate(h, size=skip.shape[-2:], mode="nearest")
            h = block(torch.cat([h, skip], 1))
        h = nn.functional.interpolate(h, size=x.shape[-2:], mode="nearest")
        return self.head(torch.cat([h, x], 1))


def _classes(p: Tensor) -> Tensor:
    """The IS class index of each probability (0 occupied, 1 occluded, 2 free; NaN -> free)."""
    out = torch.full(p.shape, 2, dtype=torch.long, device=p.device)
    out[p >= FREE_THRESHOLD] = 1
    out[p >= OCCUPIED_THRESHOLD] = 0
    return out


@register_model("map_fill", config=MapFillConfig)
@register_model("map_fill_blind", config=MapFillConfig, use_map=False)
@register_model("map_fill_tiny", config=MapFillConfig, channels=(4, 4, 8, 8), train_frames=2)
@register_model("map_fill_blind_tiny", config=MapFillConfig, channels=(4, 4, 8, 8), train_frames=2, use_map=False)
class MapFill(OnStoreGrid, Predictor):
    """The planned warp of the last observed frame with the entering cells inpainted (module docstring)."""

    training_terms = ("accuracy",)

    def __init__(self, config: MapFillConfig):
        super().__init__(config)
        self.net = _UNet(3 + 1 + 1 + (MAP_LAYERS if config.use_map else 0), config.channels)

    @property
    def conditioning_keys(self) -> tuple[str, ...]:
        return ("pose", "map") if self.config.use_map else ("pose",)

    def _moved_last(self, observed: Tensor, conditioning: dict, horizon: int) -> tuple[Tensor, Tensor]:
        """The last observed frame moved to each future frame ``(B, F, H, W)`` and the cells it covers."""
        pose = window_pose(conditioning, self.registry_name or "map_fill", observed.device,
                           why="it fills the cells that enter the grid along the planned trajectory")
        future = future_poses(pose, observed.shape[1], horizon, "planned")
        geometry = (self.config.resolution_m, tuple(self.config.ego_offset_m))
        moved = warp_last_frame(observed[:, -1], future, *geometry).to(observed.dtype)
        return moved, covered_cells(future, tuple(observed.shape[-2:]), *geometry)

    def _future_maps(self, conditioning: dict, t_obs: int, horizon: int, like: Tensor) -> Tensor | None:
        if not self.config.use_map:
            return None
        m = conditioning.get("map")
        if m is None:
            raise ValueError(f"{self.registry_name or 'map_fill'} needs conditioning['map'] (B, T_O + F, 3, H, W): "
                             "the map of every future frame (OGMSequenceDataset(maps=True) gives it)")
        m = torch.as_tensor(m, device=like.device)
        want = (like.shape[0], MAP_LAYERS) + tuple(like.shape[-2:])
        if m.ndim != 5 or (m.shape[0], m.shape[2]) + tuple(m.shape[-2:]) != want or m.shape[1] < t_obs + horizon:
            raise ValueError(f"conditioning['map'] must be (B, >= {t_obs + horizon}, {MAP_LAYERS}, H, W) for B, H, W = "
                             f"{like.shape[0]}, {like.shape[-2]}, {like.shape[-1]}, got {tuple(m.shape)}")
        return m[:, t_obs:t_obs + horizon].to(like.dtype)

    def _inputs(self, moved: Tensor, covered: Tensor, maps: Tensor | None, frames: Tensor) -> Tensor:
        """``(B * F, C, H, W)`` network inputs; ``frames`` ``(F,)`` the future frame indices (0 = next)."""
        b, f, h, w = moved.shape
        onehot = nn.functional.one_hot(_classes(moved), 3).permute(0, 1, 4, 2, 3).to(moved.dtype)
        t = ((frames.to(moved.dtype) + 1) / self.config.time_scale).view(1, f, 1, 1, 1).expand(b, f, 1, h, w)
        parts = [onehot, covered[:, :, None].to(moved.dtype), t] + ([maps] if maps is not None else [])
        return torch.cat(parts, 2).reshape(b * f, -1, h, w)

    def _predict(self, observed: Tensor, horizon: int, num_samples: int, conditioning: dict,
                 generator: torch.Generator | None) -> Tensor:
        moved, covered = self._moved_last(observed, conditioning, horizon)
        maps = self._future_maps(conditioning, observed.shape[1], horizon, observed)
        frames = torch.arange(horizon, device=observed.device)
        values = torch.tensor(CLASS_VALUES, dtype=observed.dtype, device=observed.device)
        filled = []
        for i in range(moved.shape[0]):            # one window at a time bounds the memory at 30 frames
            x = self._inputs(moved[i:i + 1], covered[i:i + 1], None if maps is None else maps[i:i + 1], frames)
            filled.append(values[self.net(x).argmax(1)])
        out = torch.where(covered, moved, torch.stack(filled).view(moved.shape))
        return out[:, None].expand(-1, num_samples, -1, -1, -1).clone()

    def training_losses(self, observed: Tensor, future: Tensor, step: int,
                        generator: torch.Generator | None = None, conditioning: dict | None = None) -> dict:
        """Cross-entropy of the three IS classes of the future frames on the cells the moved last frame
        does not cover, over ``train_frames`` future frames drawn per step (``generator``)."""
        cond = conditioning or {}
        f_all = future.shape[1]
        moved, covered = self._moved_last(observed, cond, f_all)
        maps = self._future_maps(cond, observed.shape[1], f_all, observed)
        n = min(int(self.config.train_frames), f_all)
        dev = generator.device if generator is not None else observed.device
        frames = torch.randperm(f_all, generator=generator, device=dev)[:n].sort().values.to(observed.device)
        pick = (lambda a: a[:, frames]) if n < f_all else (lambda a: a)
        logits = self.net(self._inputs(pick(moved), pick(covered), None if maps is None else pick(maps), frames))
        target = _classes(pick(future)).reshape(-1, *future.shape[-2:])
        uncovered = ~pick(covered).reshape(target.shape)
        ce = nn.functional.cross_entropy(logits, target, reduction="none")
        count = uncovered.sum().clamp_min(1)
        loss = (ce * uncovered).sum() / count
        accuracy = ((logits.argmax(1) == target) & uncovered).sum() / count
        return {"loss": loss, "accuracy": accuracy.detach()}
