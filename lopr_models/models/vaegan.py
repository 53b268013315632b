"""The VAE-GAN that gives LOPR its latent space (registered as ``"vaegan"``).

One L-OGM frame ``(B, 1, 128, 128)`` of occupancy probabilities is encoded to a diagonal Gaussian
posterior ``q(z | x) = N(mu, exp(logvar))`` over a spatial latent ``(B, 64, 4, 4)`` (configurable),
decoded back to probabilities with a sigmoid, and judged by a multi-scale PatchGAN discriminator::

    model = create_model("vaegan")                 # the default (paper-size) configuration
    mu, logvar = model.encode(x)                  # x: (B, 1, H, W) or (B, H, W) in [0, 1]
    p = model.decode(mu)                          # (B, 1, H, W) probabilities in [0, 1]
    out = model(x, sample=True, generator=g)      # dict: mu, logvar, z, logits, recon
    scales = model.discriminate(p)                # [(patch logits, [features...]), ...] per scale

The module holds three networks: ``encoder``, ``decoder`` and ``discriminator`` (the latter only when
the loss configuration needs it: an adversarial term or the feature-matching perceptual term). The
model is *not* a :class:`~lopr_models.models.base.Predictor`: it forecasts nothing; predictors run in
its latent space (``lopr encode`` stores the latents of a whole store).

The loss settings live in the nested :class:`VAEGANLossConfig` so that a checkpoint's
``config.json`` says which variant of the paper's Table 1 it is and which perceptual term it was
trained with. The losses themselves are in :mod:`lopr_models.objectives.vaegan`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..registry import register_model

__all__ = [
    "VAEGANConfig", "VAEGANLossConfig", "VAEGAN", "Encoder", "Decoder", "MultiScaleDiscriminator",
    "PatchDiscriminator", "ResBlock", "VARIANTS", "PERCEPTUAL_CHOICES", "ADV_LOSSES",
]

#: Table 1 of the paper: the four loss variants, as (use_kl, use_adversarial).
VARIANTS = {
    "recon": (False, False),
    "recon_kl": (True, False),
    "recon_adv": (False, True),
    "recon_kl_adv": (True, True),
}
PERCEPTUAL_CHOICES = ("auto", "lpips", "feature_matching", "none")
ADV_LOSSES = ("non_saturating", "hinge")


@dataclass(frozen=True)
class VAEGANLossConfig:
    """What the VAE-GAN is trained with (see ``docs/vaegan.md``).

    Generator loss = ``0.5 * (perceptual + mse)`` (just ``mse`` with ``perceptual="none"``)
    ``+ beta * kl`` (if ``use_kl``) ``+ adv_weight * adversarial`` (if ``use_adversarial`` and the step
    is at least ``adv_start``).
    """

    use_kl: bool = True
    use_adversarial: bool = True
    #: weight of the KL term; the KL is in nats per pixel (summed over the latent, divided by H * W),
    #: so ``beta = 2 sigma^2`` of a Gaussian likelihood with per-pixel variance sigma^2 gives the ELBO.
    beta: float = 0.01
    #: "auto" = LPIPS when ``lpips_weights`` names an existing file, else discriminator feature
    #: matching; the trainer stores the resolved choice in the checkpoint.
    perceptual: str = "auto"
    lpips_weights: str | None = None
    adv_loss: str = "non_saturating"
    adv_weight: float = 0.05
    #: first step with adversarial updates (the discriminator is idle before).
    adv_start: int = 0
    #: R1 penalty weight gamma (gamma / 2 * E ||grad_x D(x)||^2 on real frames) and the lazy interval.
    r1_gamma: float = 10.0
    r1_every: int = 16

    def __post_init__(self):
        if self.perceptual not in PERCEPTUAL_CHOICES:
            raise ValueError(f"perceptual must be one of {PERCEPTUAL_CHOICES}, got {self.perceptual!r}")
        if self.adv_loss not in ADV_LOSSES:
            raise ValueError(f"adv_loss must be one of {ADV_LOSSES}, got {self.adv_loss!r}")
        if self.beta < 0 or self.adv_weight < 0 or self.r1_gamma < 0:
            raise ValueError("beta, adv_weight and r1_gamma must be >= 0")
        if self.r1_every < 1 or self.adv_start < 0:
            raise ValueError("r1_every must be >= 1 and adv_start >= 0")

    @property
    def variant(self) -> str:
        """The Table 1 name of this configuration (``recon``, ``recon_kl``, ``recon_adv``, ``recon_kl_adv``)."""
        for name, flags in VARIANTS.items():
            if flags == (self.use_kl, self.use_adversarial):
                return name
        raise AssertionError("unreachable")

    @property
    def needs_discriminator(self) -> bool:
        return self.use_adversarial or self.perceptual in ("auto", "feature_matching")


@dataclass(frozen=True)
class VAEGANConfig:
    """Architecture (and, nested, the loss settings) of the VAE-GAN.

    The encoder halves the resolution ``len(channel_mult)`` times, so
    ``image_size / 2 ** len(channel_mult)`` must equal ``latent_size``; level ``i`` (resolution
    ``image_size / 2 ** i``) has ``base_channels * channel_mult[i]`` channels and the latent level the
    last of them. The decoder mirrors the encoder.
    """

    image_size: int = 128
    in_channels: int = 1
    latent_channels: int = 64
    latent_size: int = 4
    base_channels: int = 64
    channel_mult: tuple[int, ...] = (1, 2, 4, 8, 8)
    blocks_per_level: int = 1
    #: GroupNorm groups in the residual blocks (0: no normalisation).
    norm_groups: int = 16
    dropout: float = 0.0
    #: the encoder's log-variance is clamped to this range (numerical safety).
    logvar_min: float = -30.0
    logvar_max: float = 20.0
    # Discriminator: one PatchGAN per scale (input average-pooled by 2 ** scale).
    disc_channels: int = 64
    disc_max_channels: int = 256
    disc_layers: int = 3
    disc_scales: int = 3
    loss: VAEGANLossConfig = field(default_factory=VAEGANLossConfig)

    def __post_init__(self):
        if isinstance(self.loss, dict):  # convenience: VAEGANConfig(loss={...})
            object.__setattr__(self, "loss", VAEGANLossConfig(**self.loss))
        if not isinstance(self.loss, VAEGANLossConfig):
            raise TypeError(f"loss must be a VAEGANLossConfig, got {type(self.loss).__name__}")
        object.__setattr__(self, "channel_mult", tuple(int(m) for m in self.channel_mult))
        n_down = len(self.channel_mult)
        if n_down < 1 or min(self.channel_mult) < 1:
            raise ValueError("channel_mult needs at least one positive entry")
        if self.image_size % (2 ** n_down) or self.image_size // (2 ** n_down) != self.latent_size:
            ok = self.image_size / self.latent_size
            raise ValueError(
                f"image_size {self.image_size} / 2 ** len(channel_mult) = "
                f"{self.image_size / 2 ** n_down:g} must equal latent_size {self.latent_size}; "
                + (f"use {int(math.log2(ok))} entries in channel_mult" if ok >= 2 and ok == 2 ** int(math.log2(ok))
                   else "latent_size must be image_size / a power of two"))
        if self.base_channels < 1 or self.latent_channels < 1 or self.in_channels < 1:
            raise ValueError("base_channels, latent_channels and in_channels must be >= 1")
        if self.blocks_per_level < 0 or self.norm_groups < 0 or not 0 <= self.dropout < 1:
            raise ValueError("blocks_per_level and norm_groups must be >= 0, dropout in [0, 1)")
        if self.disc_scales < 1 or self.disc_layers < 1:
            raise ValueError("disc_scales and disc_layers must be >= 1")
        if self.image_size // (2 ** (self.disc_scales - 1 + self.disc_layers)) < 1:
            raise ValueError(f"disc_scales {self.disc_scales} + disc_layers {self.disc_layers} halve "
                             f"{self.image_size} below one cell")

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        return (self.latent_channels, self.latent_size, self.latent_size)

    def channels(self) -> list[int]:
        """Channels per encoder level, finest first, then the latent level."""
        ch = [self.base_channels * m for m in self.channel_mult]
        return ch + [ch[-1]]


# --------------------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------------------

def _norm(channels: int, groups: int) -> nn.Module:
    if groups <= 0:
        return nn.Identity()
    return nn.GroupNorm(math.gcd(groups, channels), channels, eps=1e-6)


class ResBlock(nn.Module):
    """Pre-activation residual block: (norm, SiLU, conv3x3) x 2 with dropout, plus a 1x1 skip
    when the channel count changes."""

    def __init__(self, c_in: int, c_out: int, groups: int, dropout: float = 0.0):
        super().__init__()
        self.norm1 = _norm(c_in, groups)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2 = _norm(c_out, groups)
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(self.dropout(F.silu(self.norm2(h))))
        return self.skip(x) + h


class Encoder(nn.Module):
    """``(B, C_in, S, S)`` probabilities -> ``(mu, logvar)``, each ``(B, latent_channels, s, s)``."""

    def __init__(self, cfg: VAEGANConfig):
        super().__init__()
        ch = cfg.channels()
        g, p = cfg.norm_groups, cfg.dropout
        self.conv_in = nn.Conv2d(cfg.in_channels, ch[0], 3, padding=1)
        levels = []
        for i in range(len(cfg.channel_mult)):
            blocks = [ResBlock(ch[i], ch[i], g, p) for _ in range(cfg.blocks_per_level)]
            blocks.append(nn.Conv2d(ch[i], ch[i + 1], 3, stride=2, padding=1))  # downsample
            levels.append(nn.Sequential(*blocks))
        self.levels = nn.Sequential(*levels)
        self.mid = ResBlock(ch[-1], ch[-1], g, p)
        self.norm_out = _norm(ch[-1], g)
        self.conv_out = nn.Conv2d(ch[-1], 2 * cfg.latent_channels, 3, padding=1)
        self.logvar_range = (cfg.logvar_min, cfg.logvar_max)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        h = self.conv_in(x * 2.0 - 1.0)
        h = self.mid(self.levels(h))
        mu, logvar = self.conv_out(F.silu(self.norm_out(h))).chunk(2, dim=1)
        return mu, logvar.clamp(*self.logvar_range)


class Decoder(nn.Module):
    """``(B, latent_channels, s, s)`` -> occupancy logits ``(B, C_in, S, S)`` (sigmoid: probabilities)."""

    def __init__(self, cfg: VAEGANConfig):
        super().__init__()
        ch = cfg.channels()
        g, p = cfg.norm_groups, cfg.dropout
        self.conv_in = nn.Conv2d(cfg.latent_channels, ch[-1], 3, padding=1)
        self.mid = ResBlock(ch[-1], ch[-1], g, p)
        levels = []
        for i in reversed(range(len(cfg.channel_mult))):
            blocks = [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(ch[i + 1], ch[i], 3, padding=1)]
            blocks += [ResBlock(ch[i], ch[i], g, p) for _ in range(cfg.blocks_per_level)]
            levels.append(nn.Sequential(*blocks))
        self.levels = nn.Sequential(*levels)
        self.norm_out = _norm(ch[0], g)
        self.conv_out = nn.Conv2d(ch[0], cfg.in_channels, 3, padding=1)

    def forward(self, z: Tensor) -> Tensor:
        h = self.levels(self.mid(self.conv_in(z)))
        return self.conv_out(F.silu(self.norm_out(h)))


class PatchDiscriminator(nn.Module):
    """A PatchGAN: stride-2 4x4 convolutions with LeakyReLU, then a 3x3 feature conv and a 3x3 head
    giving one real/fake logit per patch. No normalisation (R1 regularises it)."""

    def __init__(self, c_in: int, channels: int, max_channels: int, n_layers: int):
        super().__init__()
        layers, c = [], c_in
        for j in range(n_layers):
            c_next = min(channels * 2 ** j, max_channels)
            layers.append(nn.Conv2d(c, c_next, 4, stride=2, padding=1))
            c = c_next
        layers.append(nn.Conv2d(c, c, 3, padding=1))
        self.body = nn.ModuleList(layers)
        self.head = nn.Conv2d(c, 1, 3, padding=1)

    def forward(self, x: Tensor) -> tuple[Tensor, list[Tensor]]:
        feats = []
        h = x
        for conv in self.body:
            h = F.leaky_relu(conv(h), 0.2)
            feats.append(h)
        return self.head(h), feats


class MultiScaleDiscriminator(nn.Module):
    """One :class:`PatchDiscriminator` per scale; scale ``s`` sees the frame average-pooled by
    ``2 ** s``, so its patches cover ``2 ** s`` times more of the map."""

    def __init__(self, cfg: VAEGANConfig):
        super().__init__()
        self.scales = nn.ModuleList(
            PatchDiscriminator(cfg.in_channels, cfg.disc_channels, cfg.disc_max_channels, cfg.disc_layers)
            for _ in range(cfg.disc_scales))

    def forward(self, x: Tensor) -> list[tuple[Tensor, list[Tensor]]]:
        h = x * 2.0 - 1.0
        out = []
        for s, d in enumerate(self.scales):
            if s:
                h = F.avg_pool2d(h, 2)
            out.append(d(h))
        return out


# --------------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------------

#: ``vaegan_tiny``: configs/vaegan_tiny.json's model (16 x 4 x 4 latent, about 0.2 M parameters) for
#: tests and smoke runs; feature matching, since no LPIPS weights ship.
TINY_FIELDS = dict(latent_channels=16, latent_size=4, base_channels=8, channel_mult=(1, 2, 2, 4, 4), blocks_per_level=1,
                   norm_groups=4, disc_channels=8, disc_max_channels=32, disc_layers=2, disc_scales=2,
                   loss=VAEGANLossConfig(beta=0.01, perceptual="feature_matching", adv_weight=0.05, r1_gamma=10.0,
                                         r1_every=4))


@register_model("vaegan_tiny", config=VAEGANConfig, **TINY_FIELDS)
@register_model("vaegan", config=VAEGANConfig)
class VAEGAN(nn.Module):
    """Encoder + decoder (+ discriminator) of one L-OGM frame; see the module docstring."""

    config: VAEGANConfig
    registry_name: str | None = None

    def __init__(self, config: VAEGANConfig):
        super().__init__()
        if not isinstance(config, VAEGANConfig):
            raise TypeError(f"VAEGAN takes a VAEGANConfig, got {type(config).__name__}")
        self.config = config
        self.encoder = Encoder(config)
        self.decoder = Decoder(config)
        self.discriminator = MultiScaleDiscriminator(config) if config.loss.needs_discriminator else None
        self.register_buffer("_device_anchor", torch.empty(0), persistent=False)

    @property
    def device(self) -> torch.device:
        return self._device_anchor.device

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        return self.config.latent_shape

    def generator_parameters(self) -> list[nn.Parameter]:
        """Encoder then decoder parameters (the generator side of the GAN)."""
        return list(self.encoder.parameters()) + list(self.decoder.parameters())

    def discriminator_parameters(self) -> list[nn.Parameter]:
        return [] if self.discriminator is None else list(self.discriminator.parameters())

    # ---------------------------------------------------------------------------------------------
    def _as_image(self, x: Tensor) -> Tensor:
        if x.ndim == 3:
            x = x[:, None]
        c, s = self.config.in_channels, self.config.image_size
        if x.ndim != 4 or x.shape[1] != c or x.shape[2:] != (s, s):
            raise ValueError(f"expected frames of shape (B, {c}, {s}, {s})"
                             + (f" or (B, {s}, {s})" if c == 1 else "") + f", got {tuple(x.shape)}")
        return x

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Posterior parameters ``(mu, logvar)``, each ``(B, *latent_shape)``."""
        return self.encoder(self._as_image(x))

    @staticmethod
    def reparameterize(mu: Tensor, logvar: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``z = mu + exp(logvar / 2) * eps`` with ``eps ~ N(0, I)`` drawn from ``generator``."""
        eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        return mu + torch.exp(0.5 * logvar) * eps

    def decode_logits(self, z: Tensor) -> Tensor:
        return self.decoder(z)

    def decode(self, z: Tensor) -> Tensor:
        """Occupancy probabilities ``(B, C_in, S, S)`` in ``[0, 1]`` of latents ``(B, *latent_shape)``."""
        return torch.sigmoid(self.decoder(z))

    def forward(self, x: Tensor, sample: bool = True, generator: torch.Generator | None = None) -> dict:
        """Encode, (sample,) decode. Returns ``mu``, ``logvar``, ``z``, ``logits`` and ``recon``
        (probabilities); ``sample=False`` decodes the posterior mean."""
        mu, logvar = self.encode(x)
        z = self.reparameterize(mu, logvar, generator) if sample else mu
        logits = self.decoder(z)
        return {"mu": mu, "logvar": logvar, "z": z, "logits": logits, "recon": torch.sigmoid(logits)}

    @torch.no_grad()
    def reconstruct(self, x: Tensor) -> Tensor:
        """Probabilities decoded from the posterior mean (no gradient), shaped like ``x``."""
        squeeze = x.ndim == 3
        out = self.decode(self.encode(x)[0])
        return out[:, 0] if squeeze else out

    def discriminate(self, x: Tensor) -> list[tuple[Tensor, list[Tensor]]]:
        if self.discriminator is None:
            raise RuntimeError("this VAEGAN has no discriminator (adversarial term off and no "
                               "feature-matching perceptual term)")
        return self.discriminator(self._as_image(x))

    def extra_repr(self) -> str:
        return repr(self.config)
