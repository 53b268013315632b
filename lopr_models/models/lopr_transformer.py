"""The transformer of LOPR: a causal transformer over frame tokens with a key/value cache for
roll-outs, and the token embedding (patches, frame positions, location / augmentation tokens).
Shapes: tokens ``(B, L, d_model)``; ``frames`` ``(L,)`` the frame index of each token.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .lopr_config import LOPRConfig

__all__ = ["sinusoidal_encoding", "Dense", "KVCache", "Attention", "Block", "CausalTransformer", "TokenEmbedding",
           "count_parameters"]

def sinusoidal_encoding(positions: Tensor, dim: int) -> Tensor:
    """``(L,)`` positions -> ``(L, dim)`` sine / cosine encoding (Vaswani et al.): channel ``2i`` is
    ``sin(p / 10000^(2i/dim))``, channel ``2i+1`` the cosine."""
    half = (dim + 1) // 2
    freq = torch.exp(torch.arange(half, device=positions.device, dtype=torch.float32)
                     * (-math.log(10000.0) / max(half, 1)))
    ang = positions.to(torch.float32)[:, None] * freq[None]
    pe = torch.stack([ang.sin(), ang.cos()], dim=-1).flatten(1)
    return pe[:, :dim]


class Dense(nn.Module):
    """``y = x W + b`` with the weight stored as ``(in, out)`` (the transpose of ``nn.Linear``'s), and
    initialised like ``nn.Linear``. Same numbers as a Linear; the layout is for speed: on the CPU
    MKL multiplies a few rows by an ``(in, out)`` matrix 2-2.5 x faster than by the transpose of an
    ``(out, in)`` one (4 x 264 by 264 x 1056: 67 against 162 us with 2 threads), and single steps of
    the cached roll-out are exactly such products."""

    def __init__(self, d_in: int, d_out: int, bias: bool = True):
        super().__init__()
        w = torch.empty(d_out, d_in)
        nn.init.kaiming_uniform_(w, a=math.sqrt(5))
        self.weight = nn.Parameter(w.t().contiguous())
        if bias:
            bound = 1 / math.sqrt(d_in) if d_in > 0 else 0
            self.bias = nn.Parameter(torch.empty(d_out).uniform_(-bound, bound))
        else:
            self.register_parameter("bias", None)
        self.d_in, self.d_out = d_in, d_out

    def forward(self, x: Tensor) -> Tensor:
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.d_in)
        y = torch.addmm(self.bias, x2, self.weight) if self.bias is not None else x2 @ self.weight
        return y.reshape(*lead, self.d_out)

    def extra_repr(self) -> str:
        return f"in={self.d_in}, out={self.d_out}, bias={self.bias is not None}"


class KVCache:
    """Keys and values of every layer of one :class:`CausalTransformer`, in buffers preallocated for
    ``capacity`` tokens (filled up to ``len(cache)``), plus the frame index of every cached token
    (a CPU tensor, for the block-causal mask). Without a capacity the buffers grow by concatenation."""

    def __init__(self, capacity: int | None = None):
        self.capacity = capacity
        self.layers: list[list[Tensor]] = []      # per layer [keys, values], (N, heads, capacity, d_head)
        self.frames: Tensor | None = None

    def __len__(self) -> int:
        return 0 if self.frames is None else int(self.frames.numel())


class Attention(nn.Module):
    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.qkv = Dense(d, 3 * d)
        self.out = Dense(d, d)

    def forward(self, x: Tensor, mask: Tensor | None, cache: KVCache | None = None, layer: int = 0,
                past: int = 0) -> Tensor:
        n, length, d = x.shape
        q, k, v = self.qkv(x).view(n, length, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        if cache is not None:
            if len(cache.layers) <= layer:            # first call: allocate (or start) this layer's buffers
                if cache.capacity is not None and cache.capacity >= length:
                    kb = k.new_empty((n, self.heads, cache.capacity, d // self.heads))
                    vb = torch.empty_like(kb)
                    cache.layers.append([kb, vb])
                else:
                    cache.layers.append([k[:, :, :0], v[:, :, :0]])
            kb, vb = cache.layers[layer]
            end = past + length
            if cache.capacity is not None and end <= kb.shape[2]:
                kb[:, :, past:end] = k
                vb[:, :, past:end] = v
                k, v = kb[:, :, :end], vb[:, :, :end]
            else:                                     # no (or too small a) buffer: concatenate
                k = torch.cat([kb[:, :, :past], k], dim=2)
                v = torch.cat([vb[:, :, :past], v], dim=2)
                cache.layers[layer] = [k, v]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).reshape(n, length, d))


class Block(nn.Module):
    """Pre-LayerNorm transformer block: x + attn(LN x), then x + MLP(LN x) (GELU)."""

    def __init__(self, d: int, heads: int, d_ff: int, dropout: float):
        super().__init__()
        self.ln1 = nn.LayerNorm(d)
        self.attn = Attention(d, heads, dropout)
        self.ln2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(Dense(d, d_ff), nn.GELU(), Dense(d_ff, d))
        self.drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x: Tensor, mask: Tensor | None, cache: KVCache | None = None, layer: int = 0,
                past: int = 0) -> Tensor:
        x = x + self.drop(self.attn(self.ln1(x), mask, cache, layer, past))
        return x + self.drop(self.mlp(self.ln2(x)))


class CausalTransformer(nn.Module):
    """A stack of :class:`Block` s with a final LayerNorm; attention is block-causal over frames
    (token ``i`` sees token ``j`` iff ``frame[j] <= frame[i]``; conditioning tokens have frame -1)."""

    def __init__(self, d: int, heads: int, layers: int, d_ff: int, dropout: float):
        super().__init__()
        self.blocks = nn.ModuleList(Block(d, heads, d_ff, dropout) for _ in range(layers))
        self.norm = nn.LayerNorm(d)

    def forward(self, x: Tensor, frames: Tensor, cache: KVCache | None = None) -> Tensor:
        """``x`` ``(N, L, d)`` new tokens with frame indices ``frames`` ``(L,)`` (a CPU tensor); with
        ``cache`` they attend to the cached tokens too, and their keys / values are appended to it."""
        past_frames = cache.frames if cache is not None else None
        keys = frames if past_frames is None else torch.cat([past_frames, frames])
        allowed = keys[None, :] <= frames[:, None]          # frame indices live on the CPU: no sync
        mask = None if bool(allowed.all()) else allowed.to(x.device, non_blocking=True)
        past = 0 if past_frames is None else int(past_frames.numel())
        for i, blk in enumerate(self.blocks):
            x = blk(x, mask, cache, i, past)
        if cache is not None:
            cache.frames = keys
        return self.norm(x)


class TokenEmbedding(nn.Module):
    """Latent patch tokens -> ``d_model`` (linear + learned patch embedding + sinusoidal frame
    encoding), and the conditioning tokens (linear maps of the one-hot codes + a type embedding;
    with ``cfg.conditioning``, the shared conditioning encoder's tokens through this network's own
    ``Dense(d, d)`` plus a learned per-token type embedding)."""

    def __init__(self, cfg: LOPRConfig):
        super().__init__()
        d = cfg.d_model
        self.d = d
        self.proj = Dense(cfg.token_dim, d)
        self.patch = nn.Parameter(torch.randn(cfg.num_patches, d) * 0.02)
        self.use_location, self.use_augmentation = cfg.use_location, cfg.use_augmentation
        self.cond_type = nn.Parameter(torch.randn(max(cfg.num_code_tokens, 1), d) * 0.02)
        self.location = Dense(cfg.num_locations, d, bias=False) if cfg.use_location else None
        self.augmentation = Dense(cfg.num_augmentations, d, bias=False) if cfg.use_augmentation else None
        self.register_buffer("pe", sinusoidal_encoding(torch.arange(cfg.max_frames), d), persistent=False)
        if cfg.conditioning is not None:           # created last: the unconditioned init is unchanged
            self.cond_proj = Dense(d, d)
            self.cond_embed = nn.Parameter(torch.randn(cfg.conditioning.num_tokens, d) * 0.02)
        else:
            self.cond_proj = self.cond_embed = None

    def frames(self, tokens: Tensor, first_frame: int, extra: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``tokens`` ``(N, F, k, token_dim)`` of frames ``first_frame ..`` -> ``((N, F * k, d), frame
        index of each token (F * k,))``; ``extra`` ``(N, F, k, d)`` is added before the encodings."""
        n, f, k, _ = tokens.shape
        h = self.proj(tokens)
        if extra is not None:
            h = h + extra
        if first_frame + f > self.pe.shape[0]:
            raise ValueError(f"frame index {first_frame + f - 1} is past the window of {self.pe.shape[0]} frames")
        pe = self.pe[first_frame:first_frame + f].to(h.dtype)
        h = h + self.patch[None, None] + pe[None, :, None]
        idx = torch.arange(first_frame, first_frame + f).repeat_interleave(k)      # CPU
        return h.reshape(n, f * k, self.d), idx

    def cond(self, location: Tensor | None, augmentation: Tensor | None, n: int, device,
             tokens: Tensor | None = None) -> tuple[Tensor, Tensor] | None:
        """The frame -1 tokens: location, augmentation, then ``tokens`` ``(n, M, d)`` (the
        conditioning encoder's output, projected by this network's ``cond_proj``)."""
        toks = []
        if self.location is not None:
            toks.append(self.location(location))
        if self.augmentation is not None:
            toks.append(self.augmentation(augmentation))
        parts = [torch.stack(toks, dim=1) + self.cond_type[None, :len(toks)]] if toks else []
        if tokens is not None and self.cond_proj is not None:
            parts.append(self.cond_proj(tokens.to(self.cond_embed.dtype)) + self.cond_embed[None])
        if not parts:
            return None
        h = torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]
        return h, torch.full((h.shape[1],), -1, dtype=torch.long)     # CPU, like the frame indices


def count_parameters(module: nn.Module | None) -> int:
    return 0 if module is None else int(sum(p.numel() for p in module.parameters()))
