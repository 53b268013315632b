"""A DINOv2 vision transformer (Oquab et al., "DINOv2: Learning Robust Visual Features without
Supervision") built locally, with the official state-dict key names, so the released weights
(e.g. ``dinov2_vits14_pretrain.pth``) load into it strictly::

    model = DINOv2(DINOv2Config.vits14())                 # random initialisation
    load_dinov2("/path/to/dinov2_vits14_pretrain.pth", model)   # or a .safetensors file
    tokens = model(images)                                # (N, (h/14) * (w/14), 384) patch tokens

Nothing is ever downloaded: weights come from a file the user gives, else the model keeps its
random initialisation (callers such as :class:`lopr_models.models.conditioning.CameraEncoder` say
so with a logged warning and a flag).

Architecture (ViT-S/14: embed 384, depth 12, 6 heads, MLP ratio 4), keys in brackets::

    patch_embed.proj      Conv2d(3, E, 14, stride 14)                       [patch_embed.proj.weight/bias]
    cls_token             (1, 1, E)                                         [cls_token]
    register_tokens       (1, R, E), only when num_register_tokens > 0      [register_tokens]
    pos_embed             (1, 1 + (img_size / 14)^2, E): 37 x 37 + 1 = 1370  [pos_embed]
    mask_token            (1, E), iBOT masking (forward(..., masks=...))    [mask_token]
    blocks.N              pre-LayerNorm blocks (LayerNorm eps 1e-6):
        x = x + ls1(attn(norm1(x)))     attn.qkv Linear(E, 3E), attn.proj Linear(E, E)
        x = x + ls2(mlp(norm2(x)))      mlp.fc1 Linear(E, 4E), GELU, mlp.fc2 Linear(4E, E)
        ls1 / ls2: LayerScale, a per-channel ``gamma`` (E,)                 [blocks.N.ls1.gamma, ...]
    norm                  final LayerNorm                                   [norm.weight/bias]

The position embedding is learned for ``img_size`` (518 = 37 x 14 for the released weights) and
interpolated bicubically to the patch grid of each input (``(h / 14, w / 14)``; 224 x 224 camera
images of the store give 16 x 16 patches), with the official 0.1 offset on the scale factors so
that the weights' numbers reproduce those of the reference implementation. The output of
:meth:`DINOv2.forward` is the normalised patch tokens (``x_norm_patchtokens``), row-major over the
patch grid; :meth:`DINOv2.forward_features` also gives the class token.

Inputs are images already normalised with the ImageNet mean and std (see :func:`normalize_images`).
Weights are stored ``nn.Linear``-style ``(out, in)``, as the official checkpoints hold them.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DINOv2Config", "DINOv2", "load_dinov2", "read_state_dict", "normalize_images",
           "IMAGENET_MEAN", "IMAGENET_STD", "DINOV2_PRESETS"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class DINOv2Config:
    """Architecture of a DINOv2 ViT. :meth:`vits14` is the released ViT-S/14; :meth:`tiny` is the same
    code at a CPU-test size (embed 48, depth 2, 3 heads; its weights are never pretrained)."""

    img_size: int = 518            #: the size the position embedding is learned for (37 x 37 patches)
    patch_size: int = 14
    in_chans: int = 3
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    #: LayerScale initial value (the released models use 1.0; only matters for random init).
    layerscale_init: float = 1.0
    #: extra learned tokens after the class token ("ViTs need registers"; 0 for the plain models).
    num_register_tokens: int = 0
    layernorm_eps: float = 1e-6

    def __post_init__(self):
        for name in ("img_size", "patch_size", "in_chans", "embed_dim", "depth", "num_heads"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"DINOv2Config.{name} must be a positive integer, got {v!r}")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} must be divisible by num_heads {self.num_heads}")
        if self.img_size % self.patch_size:
            raise ValueError(f"img_size {self.img_size} must be a multiple of patch_size {self.patch_size}")
        if self.mlp_ratio <= 0 or self.num_register_tokens < 0:
            raise ValueError("mlp_ratio must be > 0 and num_register_tokens >= 0")

    @classmethod
    def vits14(cls) -> "DINOv2Config":
        """ViT-S/14 of the released DINOv2 weights (22.06 M parameters, position embedding included)."""
        return cls()

    @classmethod
    def vits14_reg(cls) -> "DINOv2Config":
        """ViT-S/14 with 4 registers (``dinov2_vits14_reg4_pretrain.pth``)."""
        return cls(num_register_tokens=4)

    @classmethod
    def tiny(cls) -> "DINOv2Config":
        """Same code, CPU-test size: embed 48, depth 2, 3 heads, position embedding for 112 (8 x 8)."""
        return cls(img_size=112, embed_dim=48, depth=2, num_heads=3)

    @classmethod
    def preset(cls, name: str) -> "DINOv2Config":
        try:
            return DINOV2_PRESETS[name]()
        except KeyError:
            raise ValueError(f"unknown DINOv2 preset {name!r}; known: {', '.join(DINOV2_PRESETS)}") from None

    @property
    def grid(self) -> int:
        """Patches per side of the learned position embedding (37 for ViT-S/14)."""
        return self.img_size // self.patch_size


DINOV2_PRESETS = {"vits14": DINOv2Config.vits14, "vits14_reg": DINOv2Config.vits14_reg, "tiny": DINOv2Config.tiny}


def normalize_images(x: Tensor) -> Tensor:
    """RGB images ``(..., 3, h, w)`` -> ImageNet-normalised float32. uint8 input is divided by 255;
    floating input is taken to be in [0, 1]."""
    x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
    mean = torch.tensor(IMAGENET_MEAN, device=x.device, dtype=x.dtype).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device, dtype=x.dtype).view(3, 1, 1)
    return (x - mean) / std


# --------------------------------------------------------------------------------------------------
# Modules (attribute names = the official state-dict keys)
# --------------------------------------------------------------------------------------------------

class PatchEmbed(nn.Module):
    def __init__(self, patch: int, in_chans: int, dim: int):
        super().__init__()
        self.patch = patch
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch, stride=patch)

    def forward(self, x: Tensor) -> Tensor:
        """``(N, 3, h, w)`` -> ``(N, (h/p) (w/p), E)``, row-major over the patch grid."""
        return self.proj(x).flatten(2).transpose(1, 2)


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        n, length, d = x.shape
        q, k, v = self.qkv(x).view(n, length, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)                  # scale d_head^-1/2, as DINOv2
        return self.proj(y.transpose(1, 2).reshape(n, length, d))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, cfg: DINOv2Config):
        super().__init__()
        d = cfg.embed_dim
        self.norm1 = nn.LayerNorm(d, eps=cfg.layernorm_eps)
        self.attn = Attention(d, cfg.num_heads)
        self.ls1 = LayerScale(d, cfg.layerscale_init)
        self.norm2 = nn.LayerNorm(d, eps=cfg.layernorm_eps)
        self.mlp = Mlp(d, int(d * cfg.mlp_ratio))
        self.ls2 = LayerScale(d, cfg.layerscale_init)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DINOv2(nn.Module):
    """DINOv2 ViT (module docstring). ``forward(x)``: ImageNet-normalised ``(N, 3, h, w)`` with ``h``
    and ``w`` multiples of ``patch_size`` -> patch tokens ``(N, (h/p) (w/p), embed_dim)``."""

    def __init__(self, config: DINOv2Config | None = None):
        super().__init__()
        cfg = config or DINOv2Config()
        if not isinstance(cfg, DINOv2Config):
            raise TypeError(f"DINOv2 takes a DINOv2Config, got {type(cfg).__name__}")
        self.config = cfg
        d = cfg.embed_dim
        self.patch_embed = PatchEmbed(cfg.patch_size, cfg.in_chans, d)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        if cfg.num_register_tokens:
            self.register_tokens = nn.Parameter(torch.zeros(1, cfg.num_register_tokens, d))
        else:
            self.register_tokens = None
        self.pos_embed = nn.Parameter(torch.zeros(1, cfg.grid ** 2 + 1, d))
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(d, eps=cfg.layernorm_eps)
        self.mask_token = nn.Parameter(torch.zeros(1, d))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """The reference initialisation: truncated normal (std 0.02) position embedding and Linear
        weights, zero biases, class token N(0, 1e-6); registers N(0, 1e-6)."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    @property
    def patch_size(self) -> int:
        return self.config.patch_size

    @property
    def embed_dim(self) -> int:
        return self.config.embed_dim

    def interpolate_pos_encoding(self, rows: int, cols: int, dtype: torch.dtype) -> Tensor:
        """Position embedding ``(1, 1 + rows * cols, E)`` for a ``rows x cols`` patch grid: the learned
        one when the grid is the one it was learned for, else its patch part resized bicubically."""
        g = self.config.grid
        if rows == g and cols == g:
            return self.pos_embed.to(dtype)
        pe = self.pos_embed.float()
        cls_pe, patch_pe = pe[:, :1], pe[:, 1:]
        d = pe.shape[-1]
        grid = patch_pe.reshape(1, g, g, d).permute(0, 3, 1, 2)
        # The reference adds 0.1 to the target size in the scale factor (floating-point safety), and
        # the scale factor (not the size) sets the sampling positions: keep both for equal numbers.
        grid = F.interpolate(grid, scale_factor=((rows + 0.1) / g, (cols + 0.1) / g), mode="bicubic",
                             align_corners=False)
        assert grid.shape[-2:] == (rows, cols), (grid.shape, rows, cols)
        patch_pe = grid.permute(0, 2, 3, 1).reshape(1, rows * cols, d)
        return torch.cat([cls_pe, patch_pe], dim=1).to(dtype)

    def prepare_tokens(self, x: Tensor, masks: Tensor | None = None) -> Tensor:
        n, _, h, w = x.shape
        p = self.config.patch_size
        if h % p or w % p:
            raise ValueError(f"image size {h} x {w} is not a multiple of the patch size {p}")
        t = self.patch_embed(x)
        if masks is not None:                    # (N, P) bool: replace those patches by mask_token
            t = torch.where(masks[..., None], self.mask_token.to(t.dtype)[None], t)
        t = torch.cat([self.cls_token.expand(n, -1, -1).to(t.dtype), t], dim=1)
        t = t + self.interpolate_pos_encoding(h // p, w // p, t.dtype)
        if self.register_tokens is not None:
            t = torch.cat([t[:, :1], self.register_tokens.expand(n, -1, -1).to(t.dtype), t[:, 1:]], dim=1)
        return t

    def forward_features(self, x: Tensor, masks: Tensor | None = None) -> dict[str, Tensor]:
        """``x_norm_clstoken`` ``(N, E)``, ``x_norm_patchtokens`` ``(N, P, E)``, ``x_prenorm``."""
        t = self.prepare_tokens(x, masks)
        for blk in self.blocks:
            t = blk(t)
        tn = self.norm(t)
        r = 1 + self.config.num_register_tokens
        return {"x_norm_clstoken": tn[:, 0], "x_norm_patchtokens": tn[:, r:], "x_prenorm": t}

    def forward(self, x: Tensor, masks: Tensor | None = None) -> Tensor:
        """Normalised patch tokens ``(N, (h/p) (w/p), E)``."""
        return self.forward_features(x, masks)["x_norm_patchtokens"]


# --------------------------------------------------------------------------------------------------
# Loading weights from a local file
# --------------------------------------------------------------------------------------------------

_CHUNKED = re.compile(r"^blocks\.(\d+)\.(\d+)\.")


def read_state_dict(path: str | os.PathLike) -> dict[str, Tensor]:
    """Tensors of a ``.pth`` / ``.pt`` (``torch.load(weights_only=True)``) or ``.safetensors`` file.

    A checkpoint that wraps the weights in a single ``state_dict`` / ``model`` / ``teacher`` entry is
    unwrapped, ``module.`` / ``backbone.`` prefixes are dropped, and FSDP-chunked block keys
    (``blocks.<chunk>.<i>.``) are renamed to ``blocks.<i>.``. Nothing is downloaded: a missing file
    is a FileNotFoundError."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise FileNotFoundError(f"DINOv2 weights: no file at {p} (give the path of a local .pth, .pt or "
                                ".safetensors file; nothing is downloaded)")
    suffix = p.suffix.lower()
    if suffix == ".safetensors":
        from safetensors.torch import load_file
        sd: object = load_file(str(p), device="cpu")
    elif suffix in (".pth", ".pt", ".bin"):
        try:
            sd = torch.load(str(p), map_location="cpu", weights_only=True)
        except Exception as e:     # noqa: BLE001 - re-raised with the file name
            raise ValueError(f"DINOv2 weights: {p} could not be read with torch.load(weights_only=True): "
                             f"{type(e).__name__}: {e}") from e
    else:
        raise ValueError(f"DINOv2 weights: {p} has suffix {suffix!r}; expected .pth, .pt or .safetensors")
    for _ in range(2):
        if isinstance(sd, dict) and len(sd) == 1 and next(iter(sd)) in ("state_dict", "model", "teacher"):
            sd = next(iter(sd.values()))
    if not isinstance(sd, dict) or not all(isinstance(v, Tensor) for v in sd.values()):
        raise ValueError(f"DINOv2 weights: {p} does not hold a flat state dict of tensors")
    out: dict[str, Tensor] = {}
    for k, v in sd.items():
        k = str(k)
        for prefix in ("module.", "backbone."):
            if k.startswith(prefix):
                k = k[len(prefix):]
        k = _CHUNKED.sub(r"blocks.\2.", k)
        out[k] = v
    return out


@torch.no_grad()
def load_dinov2(path: str | os.PathLike, model: DINOv2) -> DINOv2:
    """Load DINOv2 weights from a local file into ``model``, strictly: every key of the model must be
    in the file with the model's shape, and the file must hold no other key. Errors name the file
    and the keys (e.g. a ViT-B file given to a ViT-S model shows up as shape mismatches). Returns the
    model."""
    p = Path(path).expanduser()
    sd = read_state_dict(p)
    own = model.state_dict()
    unexpected = sorted(set(sd) - set(own))
    missing = sorted(set(own) - set(sd))
    problems = []
    if unexpected:
        problems.append(f"unexpected key(s) {', '.join(unexpected[:8])}" + (" ..." if len(unexpected) > 8 else ""))
    if missing:
        problems.append(f"missing key(s) {', '.join(missing[:8])}" + (" ..." if len(missing) > 8 else ""))
    # top-level keys (pos_embed, patch_embed...) first: they tell the architecture apart
    first = ("pos_embed", "patch_embed.proj.weight")
    common = sorted(set(sd) & set(own), key=lambda k: (k not in first, k.startswith("blocks."), k))
    bad = [f"{k} has shape {tuple(sd[k].shape)}, the model expects {tuple(own[k].shape)}"
           for k in common if tuple(sd[k].shape) != tuple(own[k].shape)]
    if bad:
        problems.append(f"{len(bad)} key(s) of another shape: " + "; ".join(bad[:4]) + (" ..." if len(bad) > 4 else ""))
    if problems:
        cfg = model.config
        raise ValueError(f"DINOv2 weights {p} do not fit the model (embed {cfg.embed_dim}, depth {cfg.depth}, "
                         f"patch {cfg.patch_size}, img_size {cfg.img_size}, registers "
                         f"{cfg.num_register_tokens}; the file: {_describe(sd)}): " + "; ".join(problems))
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in sd.items()}, strict=True)
    return model



def _describe(sd: dict[str, Tensor]) -> str:
    """What a state dict looks like: embed width, depth, patch size, position-embedding tokens."""
    parts = []
    if "cls_token" in sd:
        parts.append(f"embed {sd['cls_token'].shape[-1]}")
    blocks = {int(k.split(".")[1]) for k in sd if k.startswith("blocks.") and k.split(".")[1].isdigit()}
    parts.append(f"depth {max(blocks) + 1 if blocks else 0}")
    w = sd.get("patch_embed.proj.weight")
    if w is not None and w.dim() == 4:
        parts.append(f"patch {w.shape[-1]}")
    if "pos_embed" in sd:
        parts.append(f"pos_embed {tuple(sd['pos_embed'].shape)}")
    return ", ".join(parts)
