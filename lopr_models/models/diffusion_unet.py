"""A small pseudo-3D UNet denoiser for L-OGM windows, assembled from diffusers' video blocks.

``DenoiserUNet3D(sample (B, C_in, F, H, W), timestep (B,) or scalar) -> (B, C_out, F, H, W)``

It is ``diffusers.UNet3DConditionModel`` without the text conditioning: the same ``conv_in`` ->
``DownBlock3D`` x n -> mid -> ``UpBlock3D`` x n -> ``conv_out`` layout, each block a 2D ResNet per frame
(``ResnetBlock2D``, time-embedding injected) followed by a temporal convolution across frames
(``TemporalConvLayer``, zero-initialised residual, so the net starts as a per-frame 2D UNet).
``UNet3DConditionModel`` itself cannot be used here: its mid block is always
``UNetMidBlock3DCrossAttn`` and its ``forward`` requires ``encoder_hidden_states``, so it would carry
cross-attention layers on a dummy text embedding and a temporal transformer that this decoder does not
need (the conditioning enters as extra input channels instead). Here the mid block is two
ResNet + temporal-conv pairs.

Two choices for speed, neither changing what the network computes:

* diffusers' temporal convolutions are ``Conv3d`` with a ``(3, 1, 1)`` kernel, which PyTorch's CPU
  backend runs through its slow generic 3D path (about half the forward time, measured). They are
  swapped for :class:`TimeConv3d`, the same module and parameters, whose forward is the equivalent
  ``(3, 1)`` 2D convolution over ``(time, pixels)``.
* ``patch_size`` p > 1 folds p x p cells into channels before ``conv_in`` and unfolds them after
  ``conv_out`` (``pixel_unshuffle`` / ``pixel_shuffle``, as pixel-space diffusion models do to cut the
  cost of the full-resolution levels): the UNet runs at ``H / p``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from diffusers.models.resnet import ResnetBlock2D, TemporalConvLayer
from diffusers.models.unets.unet_3d_blocks import DownBlock3D, UpBlock3D

__all__ = ["DenoiserUNet3D", "TimeConv3d"]


class TimeConv3d(nn.Conv3d):
    """A ``Conv3d`` whose kernel is ``(k, 1, 1)`` (a convolution over time only), run as the equivalent
    2D convolution on ``(B, C, T, H * W)``: the same parameters and result, on the fast 2D kernels."""

    @classmethod
    def like(cls, conv: nn.Conv3d) -> "TimeConv3d":
        if conv.kernel_size[1:] != (1, 1) or conv.stride != (1, 1, 1) or conv.padding[1:] != (0, 0) \
                or conv.dilation != (1, 1, 1) or conv.groups != 1 or conv.padding_mode != "zeros":
            raise ValueError(f"{conv} is not a plain temporal convolution")
        new = cls(conv.in_channels, conv.out_channels, conv.kernel_size, padding=conv.padding,
                  bias=conv.bias is not None, device=conv.weight.device, dtype=conv.weight.dtype)
        new.load_state_dict(conv.state_dict())
        return new

    def forward(self, x: Tensor) -> Tensor:
        b, c, t, h, w = x.shape
        y = F.conv2d(x.reshape(b, c, t, h * w), self.weight[..., 0], self.bias, padding=(self.padding[0], 0))
        return y.reshape(b, -1, y.shape[2], h, w)


class DenoiserUNet3D(nn.Module):
    """Pseudo-3D UNet (see the module docstring); ``H`` and ``W`` must be divisible by
    ``2 ** (len(block_out_channels) - 1)``."""

    def __init__(self, in_channels: int = 3, out_channels: int = 1,
                 block_out_channels: tuple[int, ...] = (64, 128, 256, 256), layers_per_block: int = 2,
                 norm_num_groups: int = 32, temporal_dropout: float = 0.1, norm_eps: float = 1e-5,
                 patch_size: int = 1):
        super().__init__()
        if patch_size < 1:
            raise ValueError(f"patch_size must be >= 1, got {patch_size}")
        self.patch_size = int(patch_size)
        in_channels, out_channels = in_channels * patch_size ** 2, out_channels * patch_size ** 2
        if not block_out_channels or any(c % norm_num_groups for c in block_out_channels):
            raise ValueError(f"every width of {block_out_channels} must be a multiple of norm_num_groups "
                             f"({norm_num_groups})")
        widths = tuple(int(c) for c in block_out_channels)
        self.num_levels = len(widths)
        c0 = widths[0]
        temb = 4 * c0
        self.time_proj = Timesteps(c0, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_embedding = TimestepEmbedding(c0, temb, act_fn="silu")
        self.conv_in = nn.Conv2d(in_channels, c0, kernel_size=3, padding=1)
        common = dict(temb_channels=temb, resnet_eps=norm_eps, resnet_act_fn="silu", resnet_groups=norm_num_groups)

        self.down_blocks = nn.ModuleList()
        prev = c0
        for i, c in enumerate(widths):
            self.down_blocks.append(DownBlock3D(in_channels=prev, out_channels=c, num_layers=layers_per_block,
                                                add_downsample=i < len(widths) - 1, downsample_padding=1, **common))
            prev = c

        cm = widths[-1]
        self.mid_resnets = nn.ModuleList([
            ResnetBlock2D(in_channels=cm, out_channels=cm, temb_channels=temb, eps=norm_eps, groups=norm_num_groups,
                          non_linearity="silu") for _ in range(2)])
        self.mid_temp_convs = nn.ModuleList([
            TemporalConvLayer(cm, cm, dropout=0.1, norm_num_groups=norm_num_groups) for _ in range(2)])

        self.up_blocks = nn.ModuleList()
        rev = list(reversed(widths))
        out_c = rev[0]
        for i in range(len(widths)):
            prev_out, out_c = out_c, rev[i]
            in_c = rev[min(i + 1, len(widths) - 1)]
            self.up_blocks.append(UpBlock3D(in_channels=in_c, prev_output_channel=prev_out, out_channels=out_c,
                                            num_layers=layers_per_block + 1, add_upsample=i < len(widths) - 1,
                                            resolution_idx=i, **common))

        self.conv_norm_out = nn.GroupNorm(norm_num_groups, c0, eps=norm_eps)
        self.conv_act = nn.SiLU()
        self.conv_out = nn.Conv2d(c0, out_channels, kernel_size=3, padding=1)
        # diffusers hard-codes p=0.1 in the blocks' temporal convs: make it a config choice.
        for m in self.modules():
            if isinstance(m, nn.Dropout) and m.p == 0.1:
                m.p = float(temporal_dropout)
        for m in list(self.modules()):
            for name, child in list(m.named_children()):
                if type(child) is nn.Conv3d:
                    setattr(m, name, TimeConv3d.like(child))

    def forward(self, sample: Tensor, timestep: Tensor | int) -> Tensor:
        b, _, f, h, w = sample.shape
        factor = self.patch_size * 2 ** (self.num_levels - 1)
        if h % factor or w % factor:
            raise ValueError(f"frames of {h} x {w} must be divisible by {factor} for this UNet")
        t = torch.as_tensor(timestep, device=sample.device)
        t = t.reshape(-1).expand(b) if t.numel() == 1 else t.reshape(b)
        emb = self.time_embedding(self.time_proj(t).to(sample.dtype))
        emb = emb.repeat_interleave(f, dim=0)                                  # (B * F, temb)

        x = sample.permute(0, 2, 1, 3, 4).reshape(b * f, -1, h, w)           # frames of a window are adjacent
        if self.patch_size > 1:
            x = F.pixel_unshuffle(x, self.patch_size)
        x = self.conv_in(x)
        skips: tuple[Tensor, ...] = (x,)
        for block in self.down_blocks:
            x, res = block(hidden_states=x, temb=emb, num_frames=f)
            skips += res
        for resnet, tconv in zip(self.mid_resnets, self.mid_temp_convs):
            x = tconv(resnet(x, emb), num_frames=f)
        for block in self.up_blocks:
            n = len(block.resnets)
            res, skips = skips[-n:], skips[:-n]
            x = block(hidden_states=x, res_hidden_states_tuple=res, temb=emb, num_frames=f)
        x = self.conv_out(self.conv_act(self.conv_norm_out(x)))
        if self.patch_size > 1:
            x = F.pixel_shuffle(x, self.patch_size)
        return x.reshape(b, f, -1, h, w).permute(0, 2, 1, 3, 4)
