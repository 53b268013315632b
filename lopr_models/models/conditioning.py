"""Conditioning encoders for LOPR: the map raster, the planned trajectory and the cameras, each
turned into ``d_model`` tokens that LOPR's transformers can attend to (phase 1 of "LOPR
conditioning: maps, planned trajectory and cameras": standalone modules, not yet wired into
:mod:`lopr_models.models.lopr`).

    enc = ConditioningEncoder(ConditioningConfig())          # paper size; ConditioningConfig.tiny() for tests
    tokens, mask = enc(batch)                                # (B, N, d_model), (B, N) bool

``batch`` is a dict with any of these keys (the names and layouts of
:class:`lopr_models.data.OGMSequenceDataset` items, batched by ``default_collate``, are accepted as
they are)::

    map            (B, 3, H, W) or (B, T, 3, H, W)  uint8 / float 0-1  drivable_area, stop_line, ped_crossing
                   rasters on the L-OGM grid (128 x 128 cells of 1/3 m, ego at the centre, row 0 =
                   forward, column 0 = left). With a time axis the *current* frame ``observed - 1`` is
                   used (the frame the trajectory is expressed in).
    trajectory     (B, T_F, 3) or (B, 3, T_F)  float  planned ego positions (x forward, y left, z up; m)
                   of the T_F = ``future`` future frames, in the ego frame of the current frame
                   (the dataset's ``trajectory``). When the last axis is 3, (B, T, 3) is assumed.
                   Longer: the first T_F positions; shorter: extended at constant velocity.
    cameras        (B, T_C, V, 3, h, w)  uint8 0-255 or float 0-1  RGB images of V views (6 for nuScenes,
                   order of the store's ``camera_channels``) at the last T_C observed frames (the
                   dataset's ``camera`` key, accepted too: 224 x 224 in the store). Resized to
                   ``camera_image_size`` when they differ.
    ogm_embedding  (B, T_C, k, D) or (B, T_C, D)  float  embedding of the observed L-OGMs (for LOPR: its
                   latent patch tokens, k = 4, D = ``ogm_embed_dim``), aligned with the camera frames;
                   used by the camera module only (its cross-view attention); optional.
    <name>_present (B,) bool, optional: per-sample availability of modality ``map`` / ``trajectory`` /
                   ``cameras`` (e.g. a batch mixing stores with and without cameras).

Output: ``tokens`` ``(B, N, d_model)`` in a fixed layout (:meth:`ConditioningEncoder.token_layout`):
``map_grid ** 2`` map tokens, then ``trajectory_tokens`` trajectory tokens, then ``camera_slots``
camera tokens (only the modalities switched on in the config), each block plus a learned type
embedding, optionally mixed by ``fusion_layers`` of self-attention; ``mask`` ``(B, N)`` is True where
a token carries a real input. A modality that is missing from the batch, marked absent, or dropped
(modality dropout, training only) gives that block's learned "absent" tokens: **the token count never
changes**, so a model trained with cameras runs without them (and the mask says so).

Modules:

* :class:`MapEncoder`: strided CNN (``map_channels``, each a 3 x 3 stride-2 conv + GroupNorm + GELU:
  128 -> 8 with 4 stages), average-pooled to ``map_grid x map_grid`` cells, projected to
  ``d_model``, plus a learned cell embedding.
* :class:`TrajectoryEncoder`: MLP over the 3 T_F numbers (metres / ``trajectory_scale_m``) to
  ``trajectory_tokens`` tokens.
* :class:`CameraEncoder`: DINOv2 (:mod:`lopr_models.models.dinov2`, ViT-S/14 by default; weights from
  ``camera_weights``, a local file, else random init with a logged warning and ``pretrained=False``;
  frozen unless ``camera_backbone_trainable``) gives patch tokens per image; then, at width
  ``camera_dim`` with ``camera_heads`` heads: ``camera_view_layers`` (1) self-attention layers
  within each view, average pooling to ``camera_view_grid ** 2`` tokens per view, ``camera_cross_view_layers``
  (4) layers across the views of a frame together with ``camera_slots`` slot tokens (the L-OGM
  embedding of that frame, or a learned "no L-OGM" vector), ``camera_time_layers`` (4) layers across
  the observed frames' slots together with the trajectory embedding, and a convolution over
  (time, slot) with a kernel spanning the ``observed`` frames to ``camera_slots`` tokens of
  ``d_model`` (``z_cam``). Fewer camera frames than ``observed``: the missing (oldest) frames get a
  learned "no frame" slot; more: the most recent ``observed``.

Everything is plain torch, device-agnostic (tensors follow the module's parameters) and cheap at
:meth:`ConditioningConfig.tiny` (a few hundred thousand numbers per forward on the CPU).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Mapping, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .dinov2 import DINOV2_PRESETS, DINOv2, DINOv2Config, load_dinov2, normalize_images

__all__ = ["ConditioningConfig", "ConditioningOutput", "MapEncoder", "TrajectoryEncoder", "CameraEncoder",
           "ConditioningEncoder", "AttentionStack", "MODALITIES", "count_parameters", "trajectory_btc"]

logger = logging.getLogger(__name__)

#: Modality names in token order, and the batch keys they are read from (first found wins).
MODALITIES: tuple[str, ...] = ("map", "trajectory", "cameras")
_KEYS = {"map": ("map",), "trajectory": ("trajectory",), "cameras": ("cameras", "camera")}


@dataclass(frozen=True)
class ConditioningConfig:
    """Which conditioning modalities are on, their sizes, and the modality dropout. Defaults: paper
    size for LOPR's ``d_model = 264``, 5 observed + 15 future frames at 10 Hz."""

    #: width of the output tokens (LOPRConfig.d_model).
    d_model: int = 264
    #: observed frames T_O (current frame = ``observed - 1``; camera frames at most) and future
    #: frames T_F (the planned trajectory's length).
    observed: int = 5
    future: int = 15
    use_map: bool = True
    use_trajectory: bool = True
    use_cameras: bool = True

    # -- map ----------------------------------------------------------------------------------------
    map_layers: int = 3                                   #: raster channels (ogmkit.schema.MAP_LAYERS)
    map_channels: tuple[int, ...] = (32, 64, 128, 256)    #: stride-2 conv stages (128 -> 8)
    map_grid: int = 4                                     #: map tokens = map_grid ** 2

    # -- trajectory ---------------------------------------------------------------------------------
    trajectory_hidden: int = 256
    trajectory_tokens: int = 1
    trajectory_scale_m: float = 10.0                      #: positions are divided by this

    # -- cameras ------------------------------------------------------------------------------------
    camera_backbone: str = "vits14"                       #: a DINOV2_PRESETS name ("vits14", "tiny", ...)
    #: local DINOv2 weights (.pth / .pt / .safetensors); None: random init (warned). Never downloaded.
    camera_weights: str | None = None
    camera_backbone_trainable: bool = False
    camera_image_size: int = 224                          #: images are resized to this square size
    camera_views: int = 6                                 #: most views (learned view embeddings)
    camera_dim: int = 256                                 #: width of the camera attention stack
    camera_heads: int = 4
    camera_view_layers: int = 1
    camera_cross_view_layers: int = 4
    camera_time_layers: int = 4
    camera_view_grid: int = 2                             #: tokens per view after pooling = grid ** 2
    camera_slots: int = 4                                 #: z_cam tokens (LOPR: num_patches = 4)
    ogm_embed_dim: int = 256                              #: D of batch["ogm_embedding"] (LOPR token_dim)
    camera_backbone_batch: int = 64                       #: images per backbone call

    # -- joint self-attention over all conditioning tokens ----------------------------------------------
    fusion_layers: int = 1
    fusion_heads: int = 4
    dropout: float = 0.1                                  #: inside the attention stacks

    # -- modality dropout (training only; per sample) -------------------------------------------------
    map_dropout: float = 0.1
    trajectory_dropout: float = 0.1
    camera_dropout: float = 0.5

    def __post_init__(self):
        object.__setattr__(self, "map_channels", tuple(int(c) for c in self.map_channels))
        ints = ("d_model", "observed", "future", "map_layers", "map_grid", "trajectory_hidden", "trajectory_tokens",
                "camera_image_size", "camera_views", "camera_dim", "camera_heads", "camera_view_grid",
                "camera_slots", "ogm_embed_dim", "camera_backbone_batch", "fusion_heads")
        for name in ints:
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"ConditioningConfig.{name} must be a positive integer, got {v!r}")
        for name in ("camera_view_layers", "camera_cross_view_layers", "camera_time_layers", "fusion_layers"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 0:
                raise ValueError(f"ConditioningConfig.{name} must be an integer >= 0, got {v!r}")
        if not self.map_channels or min(self.map_channels) < 1:
            raise ValueError(f"map_channels must be a non-empty list of positive widths, got {self.map_channels}")
        if self.camera_backbone not in DINOV2_PRESETS:
            raise ValueError(f"camera_backbone {self.camera_backbone!r} is not a DINOv2 preset "
                             f"({', '.join(DINOV2_PRESETS)})")
        patch = self.backbone_config.patch_size
        if self.camera_image_size % patch:
            raise ValueError(f"camera_image_size {self.camera_image_size} must be a multiple of the patch size {patch}")
        if self.camera_dim % self.camera_heads:
            raise ValueError(f"camera_dim {self.camera_dim} must be divisible by camera_heads {self.camera_heads}")
        if self.fusion_layers and self.d_model % self.fusion_heads:
            raise ValueError(f"d_model {self.d_model} must be divisible by fusion_heads {self.fusion_heads}")
        for name in ("map_dropout", "trajectory_dropout", "camera_dropout"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        if not 0.0 <= self.dropout < 1.0 or not self.trajectory_scale_m > 0:
            raise ValueError("dropout must be in [0, 1) and trajectory_scale_m > 0")

    @classmethod
    def tiny(cls, **overrides) -> "ConditioningConfig":
        """CPU-test size (same code): d_model 24, 2 conv stages, tiny DINOv2 on 28 x 28 images."""
        base = dict(d_model=24, map_channels=(8, 16), map_grid=2, trajectory_hidden=32, camera_backbone="tiny",
                    camera_image_size=28, camera_dim=16, camera_view_grid=1, ogm_embed_dim=16, fusion_heads=4,
                    dropout=0.0)
        base.update(overrides)
        return cls(**base)

    @property
    def backbone_config(self) -> DINOv2Config:
        return DINOv2Config.preset(self.camera_backbone)

    @property
    def modalities(self) -> tuple[str, ...]:
        """The modalities switched on, in token order."""
        on = {"map": self.use_map, "trajectory": self.use_trajectory, "cameras": self.use_cameras}
        return tuple(m for m in MODALITIES if on[m])

    def tokens_of(self, modality: str) -> int:
        return {"map": self.map_grid ** 2, "trajectory": self.trajectory_tokens,
                "cameras": self.camera_slots}[modality]

    def dropout_of(self, modality: str) -> float:
        return {"map": self.map_dropout, "trajectory": self.trajectory_dropout,
                "cameras": self.camera_dropout}[modality]

    @property
    def num_tokens(self) -> int:
        return sum(self.tokens_of(m) for m in self.modalities)


def count_parameters(module: nn.Module | None, trainable_only: bool = False) -> int:
    if module is None:
        return 0
    return int(sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only))


# --------------------------------------------------------------------------------------------------
# Attention building block
# --------------------------------------------------------------------------------------------------

class _Block(nn.Module):
    """Pre-LayerNorm self-attention block: x + attn(LN x), x + MLP(LN x) (GELU, 4 x width)."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))
        self.drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        n, length, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(n, length, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        x = x + self.drop(self.out(y.transpose(1, 2).reshape(n, length, d)))
        return x + self.drop(self.mlp(self.ln2(x)))


class AttentionStack(nn.Module):
    """``layers`` :class:`_Block` s (full self-attention over the sequence) and a final LayerNorm;
    0 layers: the identity."""

    def __init__(self, d: int, heads: int, layers: int, dropout: float = 0.0):
        super().__init__()
        self.blocks = nn.ModuleList(_Block(d, heads, dropout) for _ in range(layers))
        self.norm = nn.LayerNorm(d) if layers else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        """``(N, L, d)`` -> ``(N, L, d)``."""
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)


def _param(*shape: int) -> nn.Parameter:
    return nn.Parameter(torch.randn(*shape) * 0.02)


def _groups(c: int) -> int:
    return math.gcd(8, c)


# --------------------------------------------------------------------------------------------------
# Map
# --------------------------------------------------------------------------------------------------

class MapEncoder(nn.Module):
    """Map raster ``(B, map_layers, H, W)`` (0/1 layers, uint8 or float; 3 x 128 x 128 on the L-OGM grid)
    -> ``(B, map_grid ** 2, d_model)`` tokens, row-major over the pooled grid (row 0 = forward,
    column 0 = left, like the raster). Any H, W of at least ``2 ** len(map_channels)`` works."""

    def __init__(self, cfg: ConditioningConfig):
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        c_in = cfg.map_layers
        for c in cfg.map_channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(_groups(c), c), nn.GELU()]
            c_in = c
        self.cnn = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(cfg.map_grid)
        self.proj = nn.Linear(c_in, cfg.d_model)
        self.cell = _param(cfg.map_grid ** 2, cfg.d_model)

    def forward(self, m: Tensor) -> Tensor:
        cfg = self.cfg
        if m.dim() != 4 or m.shape[1] != cfg.map_layers:
            raise ValueError(f"map must be (B, {cfg.map_layers}, H, W), got {tuple(m.shape)}")
        x = m.to(device=self.cell.device, dtype=self.cell.dtype)
        h = self.pool(self.cnn(x)).flatten(2).transpose(1, 2)            # (B, g*g, C)
        return self.proj(h) + self.cell[None]


# --------------------------------------------------------------------------------------------------
# Trajectory
# --------------------------------------------------------------------------------------------------

def trajectory_btc(traj: Tensor, length: int) -> Tensor:
    """``(B, T, 3)`` or ``(B, 3, T)`` -> ``(B, length, 3)``. ``(B, T, 3)`` is assumed when the last axis
    has 3 entries (so also when T == 3). ``T > length``: the first ``length`` positions (e.g. a 5 -> 30
    evaluation passes 30, a model planning 15 frames uses the first 15); ``T < length``: extended at
    constant velocity (the last step repeated; from the origin, the current position, when T == 1)."""
    if traj.dim() == 3 and traj.shape[-1] == 3:
        pass
    elif traj.dim() == 3 and traj.shape[1] == 3:
        traj = traj.transpose(1, 2)
    else:
        traj = None
    if traj is None or traj.shape[1] < 1:
        raise ValueError(f"trajectory must be (B, T, 3) or (B, 3, T) with T >= 1 planned positions (metres in the "
                         f"current ego frame; the model uses {length})")
    t = traj.shape[1]
    if t >= length:
        return traj[:, :length]
    last = traj[:, -1:]
    step = last - (traj[:, -2:-1] if t > 1 else torch.zeros_like(last))
    k = torch.arange(1, length - t + 1, device=traj.device, dtype=traj.dtype)[None, :, None]
    return torch.cat([traj, last + k * step], dim=1)


class TrajectoryEncoder(nn.Module):
    """Planned trajectory ``(B, T_F, 3)`` or ``(B, 3, T_F)`` (x forward, y left, z up, metres, in the
    current frame's ego frame) -> ``(B, trajectory_tokens, d_model)``: an MLP (two hidden GELU layers)
    over the ``3 T_F`` positions divided by ``trajectory_scale_m``. Other lengths than ``T_F =
    future`` are cut or extended at constant velocity (:func:`trajectory_btc`)."""

    def __init__(self, cfg: ConditioningConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.trajectory_hidden
        self.mlp = nn.Sequential(nn.Linear(3 * cfg.future, h), nn.GELU(), nn.Linear(h, h), nn.GELU(),
                                 nn.Linear(h, cfg.trajectory_tokens * cfg.d_model))
        self.norm = nn.LayerNorm(cfg.d_model)

    def forward(self, traj: Tensor) -> Tensor:
        cfg = self.cfg
        w = self.mlp[0].weight
        x = trajectory_btc(traj, cfg.future).to(device=w.device, dtype=w.dtype) / cfg.trajectory_scale_m
        y = self.mlp(x.reshape(x.shape[0], -1)).view(x.shape[0], cfg.trajectory_tokens, cfg.d_model)
        return self.norm(y)


# --------------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------------

class CameraEncoder(nn.Module):
    """Camera images ``(B, T_C, V, 3, h, w)`` -> ``z_cam`` tokens ``(B, camera_slots, d_model)`` (module
    docstring). ``ogm_embedding`` ``(B, T_C, k, ogm_embed_dim)`` (k = ``camera_slots``, or 1:
    broadcast) or ``(B, T_C, ogm_embed_dim)``; ``trajectory_tokens`` ``(B, N, d_model)`` (e.g. the
    :class:`TrajectoryEncoder` output). Both optional (learned stand-ins otherwise).

    ``load_weights=False`` skips reading ``camera_weights`` (for rebuilding from a checkpoint that
    holds the backbone weights). :attr:`pretrained` says whether DINOv2 weights were loaded."""

    def __init__(self, cfg: ConditioningConfig, load_weights: bool = True):
        super().__init__()
        self.cfg = cfg
        bcfg = cfg.backbone_config
        self.backbone = DINOv2(bcfg)
        self.pretrained = False
        if cfg.camera_weights and load_weights:
            load_dinov2(cfg.camera_weights, self.backbone)
            self.pretrained = True
            logger.info("CameraEncoder: DINOv2 %s weights loaded from %s", cfg.camera_backbone, cfg.camera_weights)
        elif not cfg.camera_weights:
            logger.warning("CameraEncoder: no DINOv2 weights given (ConditioningConfig.camera_weights is None): the "
                           "%s backbone is randomly initialised%s", cfg.camera_backbone,
                           "" if cfg.camera_backbone_trainable else " and frozen, so its features are random")
        self.backbone.requires_grad_(bool(cfg.camera_backbone_trainable))
        dc, heads, drop = cfg.camera_dim, cfg.camera_heads, cfg.dropout
        k = cfg.camera_slots
        self.in_proj = nn.Sequential(nn.LayerNorm(bcfg.embed_dim), nn.Linear(bcfg.embed_dim, dc))
        self.view_attn = AttentionStack(dc, heads, cfg.camera_view_layers, drop)
        self.view_embed = _param(cfg.camera_views, dc)
        self.cell_embed = _param(cfg.camera_view_grid ** 2, dc)
        self.slot_embed = _param(k, dc)
        self.ogm_proj = nn.Linear(cfg.ogm_embed_dim, dc)
        self.no_ogm = _param(k, dc)
        self.cross_view = AttentionStack(dc, heads, cfg.camera_cross_view_layers, drop)
        self.no_frame = _param(k, dc)
        self.time_embed = _param(cfg.observed, dc)
        self.traj_proj = nn.Linear(cfg.d_model, dc)
        self.traj_type = _param(1, dc)
        self.no_traj = _param(1, dc)
        self.time_attn = AttentionStack(dc, heads, cfg.camera_time_layers, drop)
        self.to_tokens = nn.Conv2d(dc, cfg.d_model, kernel_size=(cfg.observed, 1))

    def train(self, mode: bool = True):
        super().train(mode)
        if not self.cfg.camera_backbone_trainable:
            self.backbone.eval()
        return self

    # ---------------------------------------------------------------------------------------------
    def image_tokens(self, images: Tensor) -> Tensor:
        """``(N, 3, h, w)`` RGB (uint8 or float 0-1) -> backbone patch tokens ``(N, P, E)``, after
        resizing to ``camera_image_size`` and ImageNet normalisation, ``camera_backbone_batch`` images
        per call (no gradient when the backbone is frozen)."""
        cfg = self.cfg
        s = cfg.camera_image_size
        dev = self.view_embed.device
        outs = []
        for i in range(0, images.shape[0], cfg.camera_backbone_batch):
            x = normalize_images(images[i:i + cfg.camera_backbone_batch].to(dev))
            if tuple(x.shape[-2:]) != (s, s):
                x = F.interpolate(x, size=(s, s), mode="bilinear", align_corners=False, antialias=True)
            with torch.set_grad_enabled(torch.is_grad_enabled() and cfg.camera_backbone_trainable):
                outs.append(self.backbone(x.to(self.view_embed.dtype)))
        return torch.cat(outs)

    def forward(self, cameras: Tensor, ogm_embedding: Tensor | None = None,
                trajectory_tokens: Tensor | None = None) -> Tensor:
        cfg = self.cfg
        if cameras.dim() != 6 or cameras.shape[3] != 3:
            raise ValueError(f"cameras must be (B, T, V, 3, h, w), got {tuple(cameras.shape)}")
        b, t, v = cameras.shape[:3]
        if v > cfg.camera_views:
            raise ValueError(f"{v} camera views; the module has view embeddings for {cfg.camera_views} "
                             "(ConditioningConfig.camera_views)")
        if t > cfg.observed:                         # the most recent observed frames
            cameras = cameras[:, -cfg.observed:]
            t = cfg.observed
        k, dc, g = cfg.camera_slots, cfg.camera_dim, cfg.camera_view_grid
        # 1. backbone, per image; 2. attention within each view, pooled to g x g tokens per view
        pt = self.image_tokens(cameras.reshape(b * t * v, *cameras.shape[3:]))     # (BTV, P, E)
        side = cfg.camera_image_size // cfg.backbone_config.patch_size
        h = self.view_attn(self.in_proj(pt))                                        # (BTV, P, dc)
        h = F.adaptive_avg_pool2d(h.transpose(1, 2).reshape(-1, dc, side, side), g)
        h = h.flatten(2).transpose(1, 2) + self.cell_embed[None]                    # (BTV, g*g, dc)
        h = h.reshape(b * t, v, g * g, dc) + self.view_embed[None, :v, None]
        h = h.reshape(b * t, v * g * g, dc)
        # 3. across the views of each frame, with the frame's L-OGM embedding as slot tokens
        slots = self.slot_embed[None].expand(b * t, k, dc)
        if ogm_embedding is not None:
            slots = slots + self._ogm_slots(ogm_embedding, b, t)
        else:
            slots = slots + self.no_ogm[None]
        s = self.cross_view(torch.cat([slots, h], dim=1))[:, :k].reshape(b, t, k, dc)
        # 4. across observed time, with the trajectory embedding
        if t < cfg.observed:                         # the oldest frames have no images
            s = torch.cat([self.no_frame[None, None].expand(b, cfg.observed - t, k, dc), s], dim=1)
        s = s + self.time_embed[None, :, None]
        if trajectory_tokens is not None:
            if trajectory_tokens.dim() != 3 or trajectory_tokens.shape[0] != b or \
                    trajectory_tokens.shape[-1] != cfg.d_model:
                raise ValueError(f"trajectory_tokens must be ({b}, N, {cfg.d_model}), got "
                                 f"{tuple(trajectory_tokens.shape)}")
            tr = self.traj_proj(trajectory_tokens.to(s.dtype)) + self.traj_type[None]
        else:
            tr = (self.no_traj + self.traj_type)[None].expand(b, 1, dc)
        n_s = cfg.observed * k
        s = self.time_attn(torch.cat([s.reshape(b, n_s, dc), tr], dim=1))[:, :n_s]
        # 5. convolution over (time, slot) with a kernel spanning the observed frames -> z_cam
        z = self.to_tokens(s.reshape(b, cfg.observed, k, dc).permute(0, 3, 1, 2))   # (B, d, 1, k)
        return z[:, :, 0].transpose(1, 2)                                           # (B, k, d_model)

    def _ogm_slots(self, e: Tensor, b: int, t: int) -> Tensor:
        cfg = self.cfg
        if e.dim() == 3:
            e = e[:, :, None]
        if e.dim() != 4 or e.shape[0] != b or e.shape[-1] != cfg.ogm_embed_dim \
                or e.shape[2] not in (1, cfg.camera_slots):
            raise ValueError(f"ogm_embedding must be ({b}, T, {cfg.camera_slots} or 1, {cfg.ogm_embed_dim}) or "
                             f"({b}, T, {cfg.ogm_embed_dim}); got {tuple(e.shape)}")
        if e.shape[1] < t:
            raise ValueError(f"ogm_embedding has {e.shape[1]} frames, the cameras {t}: give the L-OGM embedding of "
                             "every camera frame (the last frames are aligned)")
        e = e[:, e.shape[1] - t:].to(device=self.ogm_proj.weight.device, dtype=self.ogm_proj.weight.dtype)
        p = self.ogm_proj(e).expand(b, t, cfg.camera_slots, cfg.camera_dim)
        return p.reshape(b * t, cfg.camera_slots, cfg.camera_dim)


# --------------------------------------------------------------------------------------------------
# All together
# --------------------------------------------------------------------------------------------------

class ConditioningOutput(NamedTuple):
    tokens: Tensor      #: (B, N, d_model)
    mask: Tensor        #: (B, N) bool: True where the token encodes a real (present, not dropped) input


class ConditioningEncoder(nn.Module):
    """All conditioning modalities of ``cfg.modalities`` -> ``(tokens, mask)`` (module docstring).

    Modality dropout: in training mode each sample's modality ``m`` is replaced by its absent tokens
    with probability ``cfg.<m>_dropout`` (drawn from ``generator`` when given, on the CPU). The
    encoders run only on the samples that keep the modality. ``drop`` forces it: ``{"cameras": True}``
    (every sample) or a ``(B,)`` bool tensor, in any mode.
    """

    def __init__(self, cfg: ConditioningConfig | None = None, load_weights: bool = True):
        super().__init__()
        cfg = cfg or ConditioningConfig()
        if not isinstance(cfg, ConditioningConfig):
            raise TypeError(f"ConditioningEncoder takes a ConditioningConfig, got {type(cfg).__name__}")
        self.config = cfg
        self.map = MapEncoder(cfg) if cfg.use_map else None
        self.trajectory = TrajectoryEncoder(cfg) if cfg.use_trajectory else None
        self.camera = CameraEncoder(cfg, load_weights=load_weights) if cfg.use_cameras else None
        self.absent = nn.ParameterDict({m: _param(cfg.tokens_of(m), cfg.d_model) for m in cfg.modalities})
        self.type_embed = nn.ParameterDict({m: _param(1, cfg.d_model) for m in cfg.modalities})
        self.fusion = AttentionStack(cfg.d_model, cfg.fusion_heads, cfg.fusion_layers, cfg.dropout) \
            if cfg.fusion_layers and cfg.modalities else None

    @property
    def num_tokens(self) -> int:
        return self.config.num_tokens

    @property
    def camera_pretrained(self) -> bool:
        """True when the camera backbone holds loaded DINOv2 weights."""
        return bool(self.camera is not None and self.camera.pretrained)

    def token_layout(self) -> dict[str, slice]:
        """Where each modality's tokens are in the output."""
        out, i = {}, 0
        for m in self.config.modalities:
            n = self.config.tokens_of(m)
            out[m] = slice(i, i + n)
            i += n
        return out

    def parameter_counts(self) -> dict[str, int]:
        c = {"map": count_parameters(self.map), "trajectory": count_parameters(self.trajectory),
             "camera_backbone": count_parameters(self.camera.backbone) if self.camera is not None else 0}
        c["camera_head"] = count_parameters(self.camera) - c["camera_backbone"]
        c["shared"] = count_parameters(self.fusion) + sum(p.numel() for p in self.absent.values()) \
            + sum(p.numel() for p in self.type_embed.values())
        c["total"] = count_parameters(self)
        c["trainable"] = count_parameters(self, trainable_only=True)
        return c

    # ---------------------------------------------------------------------------------------------
    @staticmethod
    def _get(batch: Mapping, m: str):
        for key in _KEYS[m]:
            if batch.get(key) is not None:
                return batch[key]
        return None

    def _map_input(self, x: Tensor) -> Tensor:
        if x.dim() == 5:                          # (B, T, 3, H, W): the current frame
            if x.shape[1] < self.config.observed:
                raise ValueError(f"map has {x.shape[1]} frames; the current frame is {self.config.observed - 1}")
            x = x[:, self.config.observed - 1]
        return x

    def forward(self, batch: Mapping, generator: torch.Generator | None = None,
                drop: Mapping[str, bool | Tensor] | None = None, batch_size: int | None = None) -> ConditioningOutput:
        cfg = self.config
        dev = next(iter(self.absent.values())).device if len(self.absent) else torch.device("cpu")
        inputs = {m: self._get(batch, m) for m in cfg.modalities}
        if inputs.get("map") is not None:
            inputs["map"] = self._map_input(inputs["map"])
        sizes = {int(x.shape[0]) for x in inputs.values() if isinstance(x, Tensor)}
        if not sizes and batch_size is None:       # no modality given: any other batched tensor
            sizes = {int(x.shape[0]) for x in batch.values() if isinstance(x, Tensor) and x.dim() >= 1}
        if batch_size is not None:
            sizes.add(int(batch_size))
        if len(sizes) != 1:
            raise ValueError("cannot tell the batch size" if not sizes else
                             f"the modalities have different batch sizes {sorted(sizes)}")
        b = sizes.pop()
        drop = dict(drop or {})
        if set(drop) - set(MODALITIES):
            raise ValueError(f"drop: unknown modalities {sorted(set(drop) - set(MODALITIES))} (known: {MODALITIES})")
        keep: dict[str, Tensor] = {}
        for m in cfg.modalities:
            k = torch.full((b,), inputs[m] is not None, dtype=torch.bool)
            pres = batch.get(f"{m}_present", batch.get("camera_present") if m == "cameras" else None)
            if pres is not None:
                k &= torch.as_tensor(pres, dtype=torch.bool).reshape(b).cpu()
            if self.training and cfg.dropout_of(m) > 0:
                k &= ~(torch.rand(b, generator=generator) < cfg.dropout_of(m))
            d = drop.get(m)
            if d is not None:
                k &= ~(torch.as_tensor(d, dtype=torch.bool).expand(b).cpu())
            keep[m] = k
        blocks, masks = [], []
        traj_tokens = None
        for m in cfg.modalities:
            n = cfg.tokens_of(m)
            idx = keep[m].nonzero().flatten()
            out = self.absent[m][None].expand(b, n, cfg.d_model)
            if idx.numel():
                sel = idx.to(dev)
                x = inputs[m]
                if m == "map":
                    enc = self.map(x.index_select(0, sel.to(x.device)))
                elif m == "trajectory":
                    enc = self.trajectory(x.index_select(0, sel.to(x.device)))
                else:
                    e = batch.get("ogm_embedding")
                    e = e.index_select(0, sel.to(e.device)) if e is not None else None
                    tt = traj_tokens.index_select(0, sel) if traj_tokens is not None else None
                    enc = self.camera(x.index_select(0, sel.to(x.device)), e, tt)
                out = enc if idx.numel() == b else out.index_copy(0, sel, enc.to(out.dtype))
            if m == "trajectory":
                traj_tokens = out                 # what the camera module sees: real or absent tokens
            blocks.append(out + self.type_embed[m][None])
            masks.append(keep[m].to(dev)[:, None].expand(b, n))
        if not blocks:
            return ConditioningOutput(torch.zeros(b, 0, cfg.d_model, device=dev), torch.zeros(b, 0, dtype=torch.bool,
                                                                                                device=dev))
        tokens = torch.cat(blocks, dim=1)
        if self.fusion is not None:
            tokens = self.fusion(tokens)
        return ConditioningOutput(tokens, torch.cat(masks, dim=1))
