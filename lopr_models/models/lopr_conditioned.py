"""The map / planned-trajectory / camera side of :class:`~lopr_models.models.lopr.LOPR`, mixed into it.

Map / planned-trajectory / camera conditioning (``LOPRConfig.conditioning``, registered variants
``lopr_map``, ``lopr_traj``, ``lopr_cam``, ``lopr_map_traj``, ... ``lopr_map_traj_cam``): a shared
:class:`~lopr_models.models.conditioning.ConditioningEncoder` runs once per window; its tokens are
prepended (frame -1, after the location / augmentation tokens) to the decoder, prior and posterior
through a per-network projection. Later windows of a sliding-window roll-out drop the cameras and
re-express the trajectory (from ``pose``) and the map in the new current frame. See
docs/conditioning.md, "Using conditioning with LOPR".
"""
from __future__ import annotations

import os
from typing import Any, Mapping

import numpy as np
import torch
from torch import Tensor, nn

from .lopr_config import COND_INPUT_KEYS

__all__ = ["ConditionedTokens"]


class ConditionedTokens:
    """LOPR's conditioning interface: the encoder's inputs and tokens of each roll-out window, the
    training batch's conditioning, and loading the camera / conditioning weights. The host class
    (LOPR) has ``config`` (a ``LOPRConfig``), ``conditioning`` (a ``ConditioningEncoder`` or None)
    and, with conditioning, the ``camera_pretrained`` buffer."""

    @torch.no_grad()
    def load_camera_weights(self, path: str | os.PathLike | None = None) -> bool:
        """Load DINOv2 weights (``path``, default ``config.conditioning.camera_weights``; a local file,
        never downloaded) into the camera backbone; sets the ``camera_pretrained`` buffer, which a
        checkpoint keeps. Returns False (and does nothing) without cameras or without a path."""
        enc = self.conditioning
        if enc is None or enc.camera is None:
            return False
        path = path if path is not None else self.config.conditioning.camera_weights
        if not path:
            return False
        from .dinov2 import load_dinov2
        load_dinov2(path, enc.camera.backbone)
        enc.camera.pretrained = True
        self.camera_pretrained.fill_(True)
        return True

    @torch.no_grad()
    def load_conditioning_weights(self, source: nn.Module, freeze: bool = False) -> int:
        """Copy the shared conditioning encoder (map / trajectory / camera modules) from another LOPR
        with the same conditioning config (a model; ``load_checkpoint`` a directory first). This is the paper's
        two-stage recipe: the camera module is first trained on a short deterministic L-OGM
        prediction task (``lopr_deterministic`` with cameras), then used by the stochastic model.
        ``freeze``: no gradients for the copied encoder afterwards. Returns the number of tensors."""
        if self.conditioning is None:
            raise ValueError("this model has no conditioning to initialise")
        if not isinstance(source, nn.Module):
            raise TypeError("load_conditioning_weights takes a model; load a checkpoint with "
                            "lopr_models.load_checkpoint first")
        other, where = source, getattr(source, "checkpoint_path", type(source).__name__)
        if getattr(other, "conditioning", None) is None:
            raise ValueError(f"{where}: the source model has no conditioning encoder")
        mine, theirs = self.conditioning.state_dict(), other.conditioning.state_dict()
        missing = sorted(set(mine) - set(theirs))
        extra = sorted(set(theirs) - set(mine))
        shapes = sorted(k for k in set(mine) & set(theirs) if mine[k].shape != theirs[k].shape)
        if missing or extra or shapes:
            raise ValueError(f"{where}: its conditioning encoder does not match this model's (missing "
                             f"{missing[:3]}, unexpected {extra[:3]}, other shapes {shapes[:3]}); the "
                             f"conditioning configs must agree")
        self.conditioning.load_state_dict(theirs, strict=True)
        if freeze:
            for p in self.conditioning.parameters():
                p.requires_grad_(False)
        if getattr(other, "camera_pretrained", None) is not None and self.conditioning.camera is not None:
            self.camera_pretrained.copy_(other.camera_pretrained)
        return len(theirs)

    @staticmethod
    def _trajectory_from_pose(pose: Tensor, current: int, length: int) -> Tensor | None:
        """Positions ``(B, <= length, 3)`` of the frames after ``current`` in the ego frame of frame
        ``current`` from relative poses ``(B, T, 4, 4)`` (any common frame); None when none is left."""
        if pose.dim() != 4 or pose.shape[-2:] != (4, 4):
            raise ValueError(f"pose must be (B, T, 4, 4), got {tuple(pose.shape)}")
        if not 0 <= current < pose.shape[1] - 1:
            return None
        p = pose.to(torch.float64)
        rel = torch.linalg.inv(p[:, current])[:, None] @ p[:, current + 1:current + 1 + length]
        return rel[..., :3, 3].to(torch.float32)

    def conditioning_batch(self, conditioning: Mapping | None, current: int, window: int = 0) -> dict:
        """The :class:`~lopr_models.models.conditioning.ConditioningEncoder` inputs of one window.

        ``conditioning``: the caller's dict (``map`` ``(B, T, 3, H, W)`` or ``(B, 3, H, W)``,
        ``trajectory`` ``(B, T_F, 3)``, ``pose`` ``(B, T, 4, 4)``, ``camera`` / ``cameras``
        ``(B, T_C, V, 3, h, w)``, ``*_present``); ``current``: the index of the window's current frame
        (its last context frame) on the time axis of ``map`` and ``pose`` (the caller's frames: the
        last observed one is ``T_O - 1``). Window 0 uses the inputs as given (the trajectory, else
        one derived from ``pose``); later windows (sliding-window extrapolation) drop the cameras
        (there are no images of predicted frames), re-express the trajectory in the new current
        frame from ``pose`` and take the map of that frame; what is not available gives the
        modality's absent tokens."""
        cc = self.config.conditioning
        cond = conditioning or {}
        out: dict[str, Any] = {}
        if cc.use_map:
            m = cond.get("map")
            if isinstance(m, Tensor) and m.dim() == 5:
                m = m[:, current] if 0 <= current < m.shape[1] else None
            elif window > 0:          # a single raster belongs to the first window's current frame
                m = None
            out["map"] = m
        if cc.use_trajectory:
            tr = cond.get("trajectory") if window == 0 else None
            if tr is None and isinstance(cond.get("pose"), Tensor):
                tr = self._trajectory_from_pose(cond["pose"], current, cc.future)
            out["trajectory"] = tr
        if cc.use_cameras and window == 0:
            out["cameras"] = cond.get("cameras", cond.get("camera"))
        for m in ("map", "trajectory") + (("cameras", "camera") if window == 0 else ()):
            if cond.get(f"{m}_present") is not None:
                out[f"{m}_present"] = cond[f"{m}_present"]
        return out

    def condition_tokens(self, conditioning: Mapping | None, current: int, window: int, context: Tensor,
                         repeats: int = 1, generator: torch.Generator | None = None,
                         drop: Mapping | None = None) -> Tensor:
        """The shared conditioning tokens ``(N, M, d_model)`` of one window, ``N = B * repeats``:
        computed on the ``B`` inputs once and repeated (``repeat_interleave``) for the samples.
        ``context`` ``(N, F, k, token_dim)``: the window's context tokens (the camera module's L-OGM
        embedding: its last frames, sample 0 of each repeat group)."""
        enc = self.conditioning
        n = context.shape[0]
        if n % repeats:
            raise ValueError(f"{n} sequences are not {repeats} repeats of a batch")
        batch = self.conditioning_batch(conditioning, current, window)
        if enc.camera is not None and batch.get("cameras") is not None:
            e = context[::repeats].detach()
            batch["ogm_embedding"] = e if e.shape[2] == self.config.conditioning.camera_slots else e.mean(2)
        tokens = enc(batch, generator=generator, drop=drop, batch_size=n // repeats).tokens
        return tokens.repeat_interleave(repeats, 0) if repeats > 1 else tokens

    @staticmethod
    def dropout_generator(seed: int, step: int) -> torch.Generator:
        """The CPU generator of training step ``step``'s modality dropout: a function of (seed,
        step) only, so a resumed run draws the same dropout as an uninterrupted one."""
        s = int(np.random.SeedSequence([int(seed), int(step), 0x636F6E64]).generate_state(1, np.uint64)[0])
        return torch.Generator().manual_seed(s)

    def training_conditioning(self, batch: Mapping, seed: int, step: int) -> dict:
        """Keyword arguments of :meth:`forward_train` for a training batch (``{}`` without
        conditioning): the batch's conditioning inputs and the dropout generator of (seed, step)."""
        if self.conditioning is None:
            return {}
        return {"conditioning": {k: batch[k] for k in COND_INPUT_KEYS if k in batch},
                "cond_generator": self.dropout_generator(seed, step)}
