"""Losses of the VAE-GAN (the representation-learning stage of LOPR).

Generator (encoder + decoder) loss for a batch ``x`` and its reconstruction ``x_hat``::

    recon = 0.5 * (perceptual(x_hat, x) + mse(x_hat, x))      # just mse with perceptual = "none"
    total = recon + beta * kl                                  # if use_kl
                  + adv_weight * g_adv(D(x_hat))               # if use_adversarial and step >= adv_start

Discriminator loss (only when the adversarial term is on)::

    d = d_adv(D(x), D(x_hat.detach()))                         # non-saturating (logistic) or hinge
    every r1_every steps:  r1_every * r1_gamma / 2 * E mean_patches ||grad_x D(x)||^2   (lazy R1)

``D`` is the multi-scale PatchGAN of :class:`~lopr_models.models.vaegan.VAEGAN`: every term is the
mean over scales of the mean over patches.

The perceptual term is LPIPS when the user gives a local weight file (:class:`LPIPS`, a VGG16
feature stack + linear heads; nothing is ever downloaded), else feature matching: the mean L1
distance between the discriminator's intermediate features of ``x_hat`` and of ``x``
(:func:`feature_matching_loss`). :func:`resolve_perceptual` makes and explains the choice.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "kl_per_pixel", "mse_loss", "feature_matching_loss", "d_adversarial_loss", "g_adversarial_loss",
    "r1_penalty", "LPIPS", "load_lpips", "resolve_perceptual", "VAEGANLoss",
]

Scales = list  # list of (patch logits, [features]) per discriminator scale


# --------------------------------------------------------------------------------------------------
# Terms
# --------------------------------------------------------------------------------------------------

def kl_per_pixel(mu: Tensor, logvar: Tensor, num_pixels: int) -> Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)) summed over the latent, averaged over the batch, divided by
    ``num_pixels`` (nats per pixel)."""
    mu, logvar = mu.float(), logvar.float()
    kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar)
    return kl.flatten(1).sum(1).mean() / float(num_pixels)


def mse_loss(recon: Tensor, target: Tensor) -> Tensor:
    """Mean squared error of probabilities."""
    return F.mse_loss(recon.float(), target.float())


def feature_matching_loss(fake: Scales, real: Scales) -> Tensor:
    """Mean over scales and layers of the mean L1 distance between discriminator features of the
    reconstruction (gradient flows) and of the input (treated as constants)."""
    terms = []
    for (_, f_fake), (_, f_real) in zip(fake, real):
        for a, b in zip(f_fake, f_real):
            terms.append(F.l1_loss(a.float(), b.detach().float()))
    return torch.stack(terms).mean()


def d_adversarial_loss(real: Scales, fake: Scales, kind: str = "non_saturating") -> tuple[Tensor, Tensor, Tensor]:
    """Discriminator loss (mean over scales) and the mean real / fake logits (for the log).

    ``non_saturating``: ``softplus(-D(x)) + softplus(D(x_hat))`` (the logistic GAN loss);
    ``hinge``: ``relu(1 - D(x)) + relu(1 + D(x_hat))``.
    """
    losses, r_mean, f_mean = [], [], []
    for (lr, _), (lf, _) in zip(real, fake):
        lr, lf = lr.float(), lf.float()
        if kind == "hinge":
            losses.append(F.relu(1.0 - lr).mean() + F.relu(1.0 + lf).mean())
        else:
            losses.append(F.softplus(-lr).mean() + F.softplus(lf).mean())
        r_mean.append(lr.detach().mean())
        f_mean.append(lf.detach().mean())
    return torch.stack(losses).mean(), torch.stack(r_mean).mean(), torch.stack(f_mean).mean()


def g_adversarial_loss(fake: Scales, kind: str = "non_saturating") -> Tensor:
    """Generator adversarial loss (mean over scales): ``softplus(-D(x_hat))`` or, for hinge, ``-D(x_hat)``."""
    losses = []
    for lf, _ in fake:
        lf = lf.float()
        losses.append(-lf.mean() if kind == "hinge" else F.softplus(-lf).mean())
    return torch.stack(losses).mean()


def r1_penalty(discriminate, x_real: Tensor) -> Tensor:
    """R1 on real frames, per patch: ``E_x mean_p ||grad_x D_{s,p}(x)||^2`` averaged over the scales
    ``s``, computed as ``||grad_x sum_p D_{s,p}(x)||^2 / P_s`` (exact when patches' receptive
    fields do not overlap, otherwise an approximation). Per patch, like the discriminator loss (a
    mean over patches), so that ``r1_gamma`` means what it means for a one-logit StyleGAN
    discriminator. Float32, with a graph for back-propagation into the discriminator."""
    x = x_real.detach().float().requires_grad_(True)
    scales = discriminate(x)
    penalties = []
    for logits, _ in scales:
        (grad,) = torch.autograd.grad(logits.float().sum(), x, create_graph=True)
        patches = logits[0].numel()
        penalties.append(grad.pow(2).flatten(1).sum(1).mean() / patches)
    return torch.stack(penalties).mean()


# --------------------------------------------------------------------------------------------------
# LPIPS from a local weight file
# --------------------------------------------------------------------------------------------------

# torchvision's VGG16 ``features`` stack up to relu5_3: ("C", in, out) conv3x3 + ReLU, "M" max-pool.
# Indices (and therefore state-dict keys ``features.<i>.weight``) match torchvision's, so weights
# converted from it load as they are.
_VGG16 = [("C", 3, 64), ("C", 64, 64), "M", ("C", 64, 128), ("C", 128, 128), "M",
          ("C", 128, 256), ("C", 256, 256), ("C", 256, 256), "M",
          ("C", 256, 512), ("C", 512, 512), ("C", 512, 512), "M",
          ("C", 512, 512), ("C", 512, 512), ("C", 512, 512)]
_TAP_CHANNELS = (64, 128, 256, 512, 512)
# LPIPS input normalisation (the constants of Zhang et al.'s ScalingLayer).
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)


class _Lin(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.model = nn.Sequential(nn.Dropout(), nn.Conv2d(c, 1, 1, bias=False))


class LPIPS(nn.Module):
    """LPIPS distance (Zhang et al. 2018) with a VGG16 backbone: unit-normalised features at relu1_2,
    relu2_2, relu3_3, relu4_3 and relu5_3, squared differences weighted by non-negative 1x1 linear
    heads, averaged over space and summed over layers. Occupancy probabilities ``(B, 1, H, W)`` are
    mapped to grey RGB in ``[-1, 1]``.

    State-dict keys: ``features.<i>.weight/bias`` (torchvision ``vgg16().features`` indices) and
    ``lin<k>.model.1.weight`` (the ``lpips`` package's names). It is built with random weights:
    without the user's weight file (:func:`load_lpips`) it is *not* a perceptual metric.
    """

    def __init__(self):
        super().__init__()
        layers: list[nn.Module] = []
        self._taps = []
        for item in _VGG16:
            if item == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                _, c_in, c_out = item
                layers += [nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(inplace=False)]
            if item != "M" and len(layers) - 1 in (3, 8, 15, 22, 29):
                self._taps.append(len(layers) - 1)
        self.features = nn.Sequential(*layers)
        for k, c in enumerate(_TAP_CHANNELS):
            setattr(self, f"lin{k}", _Lin(c))
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1), persistent=False)

    def _feats(self, x: Tensor) -> list[Tensor]:
        h = ((x * 2.0 - 1.0).expand(-1, 3, -1, -1) - self.shift) / self.scale
        out = []
        for i, layer in enumerate(self.features):
            h = layer(h)
            if i in self._taps:
                out.append(h)
        return out

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """Per-sample distance ``(B,)`` between probability grids ``x`` and ``y`` (``(B, 1, H, W)``)."""
        total = 0.0
        for k, (a, b) in enumerate(zip(self._feats(x.float()), self._feats(y.float()))):
            a = a / (a.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            b = b / (b.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            d = getattr(self, f"lin{k}").model((a - b).pow(2))
            total = total + d.mean((2, 3))[:, 0]
        return total


def _remap_lpips_keys(state: dict) -> dict:
    """Accept the key names of a ``torch.save(lpips.LPIPS(net="vgg").state_dict())`` as well:
    ``net.slice<n>.<i>.*`` -> ``features.<i>.*`` (the slices keep torchvision's indices), drop the
    ``scaling_layer.*`` constants; strip a ``module.`` prefix."""
    out = {}
    for k, v in state.items():
        if k.startswith("module."):
            k = k[len("module."):]
        if k.startswith("scaling_layer."):
            continue
        if k.startswith("net.slice"):
            parts = k.split(".")          # net, slice<n>, <i>, weight|bias
            k = ".".join(["features"] + parts[2:])
        out[k] = v
    return out


def load_lpips(path: str | os.PathLike, device: Any = "cpu") -> LPIPS:
    """An :class:`LPIPS` network with the weights of a local file (``.safetensors``, or a
    ``torch.save``'d state dict read with ``weights_only=True``), frozen, in eval mode.

    Key names: those of :class:`LPIPS`, or those of the ``lpips`` package's ``LPIPS(net="vgg")``
    module (``net.slice<n>.<i>.*``, ``lin<k>.model.1.weight``; see :func:`_remap_lpips_keys`); a
    ``module.`` prefix is stripped. A missing, unexpected or mis-shaped key raises, naming them.
    Nothing is downloaded.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"LPIPS weight file {p} does not exist")
    if p.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(p))
    else:
        state = torch.load(p, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
            state = state["state_dict"]
    if not isinstance(state, dict):
        raise ValueError(f"{p}: expected a state dict, got {type(state).__name__}")
    state = _remap_lpips_keys(state)
    net = LPIPS()
    want = net.state_dict()
    missing = [k for k in want if k not in state]
    unexpected = [k for k in state if k not in want]
    shapes = [f"{k}: {tuple(state[k].shape)} != {tuple(v.shape)}" for k, v in want.items()
              if k in state and tuple(state[k].shape) != tuple(v.shape)]
    if missing or unexpected or shapes:
        short = lambda v: f"{v[:6]}{' ...' if len(v) > 6 else ''}"  # noqa: E731
        raise ValueError(f"{p} does not fit the LPIPS network (see docs/vaegan.md for the layout): "
                         f"missing keys {short(missing)}, unexpected keys {short(unexpected)}, "
                         f"wrong shapes {short(shapes)}")
    net.load_state_dict(state, strict=True)
    net.requires_grad_(False)
    return net.to(device).eval()


def resolve_perceptual(loss_cfg) -> tuple[str, str]:
    """The perceptual term a :class:`~lopr_models.models.vaegan.VAEGANLossConfig` asks for, and a
    one-line explanation for the log.

    ``auto``: LPIPS when ``lpips_weights`` names an existing file, else feature matching (if the
    model has a discriminator). ``lpips`` without an existing file raises ``FileNotFoundError``.
    """
    choice, path = loss_cfg.perceptual, loss_cfg.lpips_weights
    if choice == "lpips":
        if not path or not Path(path).is_file():
            raise FileNotFoundError(f"perceptual='lpips' needs lpips_weights pointing to a local file "
                                    f"(got {path!r}); see docs/vaegan.md, or use perceptual='auto'")
        return "lpips", f"perceptual term: LPIPS with weights {path}"
    if choice == "auto":
        if path and Path(path).is_file():
            return "lpips", f"perceptual term: LPIPS with weights {path}"
        why = f"LPIPS weight file {path} not found" if path else "no LPIPS weights given"
        return "feature_matching", f"perceptual term: discriminator feature matching ({why})"
    if choice == "feature_matching":
        return "feature_matching", "perceptual term: discriminator feature matching"
    return "none", "perceptual term: none (reconstruction = MSE only)"


# --------------------------------------------------------------------------------------------------
# The objective
# --------------------------------------------------------------------------------------------------

class VAEGANLoss:
    """Computes the generator and discriminator losses of a :class:`VAEGAN` from its
    ``config.loss`` (whose ``perceptual`` must already be resolved: not ``"auto"``).

    Args:
        loss_cfg: the model's :class:`VAEGANLossConfig`.
        lpips: the LPIPS network when ``perceptual == "lpips"`` (see :func:`load_lpips`).
    """

    def __init__(self, loss_cfg, lpips: LPIPS | None = None):
        if loss_cfg.perceptual == "auto":
            raise ValueError("resolve perceptual='auto' first (resolve_perceptual)")
        if loss_cfg.perceptual == "lpips" and lpips is None:
            raise ValueError("perceptual='lpips' needs the LPIPS network (load_lpips)")
        self.cfg = loss_cfg
        self.lpips = lpips

    def adversarial_active(self, step: int) -> bool:
        return bool(self.cfg.use_adversarial and step >= self.cfg.adv_start)

    def generator(self, model, x: Tensor, out: dict, step: int) -> dict[str, Tensor]:
        """Loss terms of the encoder/decoder; ``"total"`` is the one to back-propagate. The
        discriminator must not require gradients here (the trainer freezes it)."""
        cfg = self.cfg
        recon = out["recon"]
        terms: dict[str, Tensor] = {}
        terms["mse"] = mse_loss(recon, x)
        kl = kl_per_pixel(out["mu"], out["logvar"], x.shape[-1] * x.shape[-2])
        terms["kl"] = kl
        adv_on = self.adversarial_active(step)
        fake_scales = model.discriminate(recon) if (adv_on or cfg.perceptual == "feature_matching") else None
        if cfg.perceptual == "lpips":
            terms["perceptual"] = self.lpips(recon, x).mean()
        elif cfg.perceptual == "feature_matching":
            with torch.no_grad():
                real_scales = model.discriminate(x)
            terms["perceptual"] = feature_matching_loss(fake_scales, real_scales)
        if "perceptual" in terms:
            terms["recon"] = 0.5 * (terms["perceptual"] + terms["mse"])
        else:
            terms["recon"] = terms["mse"]
        total = terms["recon"]
        if cfg.use_kl:
            terms["kl_weighted"] = cfg.beta * kl
            total = total + terms["kl_weighted"]
        if adv_on:
            terms["g_adv"] = g_adversarial_loss(fake_scales, cfg.adv_loss)
            total = total + cfg.adv_weight * terms["g_adv"]
        terms["total"] = total
        return terms

    def discriminator(self, model, x: Tensor, fake: Tensor) -> dict[str, Tensor]:
        """Discriminator loss on real frames ``x`` and reconstructions ``fake`` (detached here)."""
        real_s = model.discriminate(x)
        fake_s = model.discriminate(fake.detach())
        d, r, f = d_adversarial_loss(real_s, fake_s, self.cfg.adv_loss)
        return {"d_loss": d, "d_real": r, "d_fake": f}

    def r1(self, model, x: Tensor) -> dict[str, Tensor]:
        """Lazy R1: the penalty and the weighted loss to back-propagate (``r1_every`` compensates
        for applying it every ``r1_every`` steps)."""
        pen = r1_penalty(model.discriminate, x)
        return {"r1": pen, "r1_loss": 0.5 * self.cfg.r1_gamma * self.cfg.r1_every * pen}


def describe(loss_cfg) -> dict:
    """The loss configuration as a plain dict with the Table 1 variant name (for logs)."""
    d = dataclasses.asdict(loss_cfg)
    d["variant"] = loss_cfg.variant
    return d
