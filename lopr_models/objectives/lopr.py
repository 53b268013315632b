"""The LOPR objective: the ELBO of the stochastic latent transformer, and its KL annealing.

For a window of normalised latents ``z_0 .. z_{T-1}`` the model predicts ``z_t`` for ``t >= 1``
from ``z_<t`` and ``s_<=t`` (``s_t`` drawn from the posterior ``q(s_t | z_<=t)`` in training). The
negative ELBO, per frame, with a Gaussian likelihood of fixed variance, is::

    recon_t = sum_j (z_t[j] - zhat_t[j])^2 / D               (D = C * S * S latent numbers;
                                                              |z_t[j] - zhat_t[j]| with recon="l1")
    kl_t    = sum_i KL(q(s_t[i]) || p(s_t[i])) / D            (p: the learned prior p(s_t | z_<t))
    loss    = mean_t recon_t + beta * mean_t kl_t             (t over the ``frames`` selection)
              [+ decoded_weight * decoded]

i.e. both terms are "per latent number", so ``beta`` is the weight of the KL against a squared
error of the same scale (``beta = 2 sigma^2`` of a Gaussian likelihood with per-number variance
sigma^2 in normalised latent units gives the exact ELBO). The deterministic model has no KL.

``decoded`` (off by default: ``decoded_weight = 0``) is a term in the space that the metric scores:
the binary cross-entropy, per cell, between the frozen VAE-GAN decoder's map of ``decoded_frames``
randomly chosen predicted future frames per window and the true L-OGMs of those frames
(:func:`decoded_bce`; gradients flow through the frozen decoder into the predictor). A latent L2 loss
under uncertainty predicts the conditional mean latent, which decodes to a blurred map; this term
charges the blur where IS sees it (docs/lopr.md, "Why the learned dynamics lose to copying").

KL annealing (LOPR paper): ``beta = beta_start`` (2e-6) during the first ``warmup_epochs`` (10)
epochs, then linear to ``beta_end`` (0.2) over ``anneal_steps`` (50 000) optimisation steps, then
constant. An epoch is one pass over the training windows (``steps_per_epoch = ceil(windows /
batch_size)``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["LOPRLossConfig", "KLSchedule", "gaussian_kl", "lopr_loss", "decoded_bce", "pick_decoded_frames", "FRAME_CHOICES", "RECON_CHOICES"]

FRAME_CHOICES = ("all", "future")
RECON_CHOICES = ("l2", "l1")


@dataclass(frozen=True)
class LOPRLossConfig:
    """Settings of :func:`lopr_loss` and :class:`KLSchedule` (the ``"loss"`` section of a config)."""

    beta_start: float = 2e-6
    beta_end: float = 0.2
    warmup_epochs: float = 10.0
    anneal_steps: int = 50_000
    #: frames whose prediction is scored: ``all`` (every frame after the first, teacher forcing) or
    #: ``future`` (only frames after the observed ones).
    frames: str = "all"
    #: nats of KL per frame and latent number below which the KL is not penalised (0: off).
    free_bits: float = 0.0
    #: reconstruction term: ``l2`` (squared error, Gaussian likelihood: the paper) or ``l1`` (absolute
    #: error, Laplace likelihood: a per-number median, which keeps uncertain latent numbers at their
    #: last value instead of shrinking every number towards the mean).
    recon: str = "l2"
    #: weight of the decoded-space term (0: off, the paper's objective); see the module docstring.
    decoded_weight: float = 0.0
    #: predicted future frames per window decoded for that term at each step (drawn at random).
    decoded_frames: int = 2

    def __post_init__(self):
        if self.frames not in FRAME_CHOICES:
            raise ValueError(f"frames must be one of {FRAME_CHOICES}, got {self.frames!r}")
        if self.recon not in RECON_CHOICES:
            raise ValueError(f"recon must be one of {RECON_CHOICES}, got {self.recon!r}")
        if self.beta_start < 0 or self.beta_end < 0 or self.warmup_epochs < 0 or self.anneal_steps < 0:
            raise ValueError("beta_start, beta_end, warmup_epochs and anneal_steps must be >= 0")
        if self.free_bits < 0:
            raise ValueError("free_bits must be >= 0")
        if self.decoded_weight < 0 or self.decoded_frames < 1:
            raise ValueError("decoded_weight must be >= 0 and decoded_frames >= 1")


class KLSchedule:
    """``beta`` as a function of the optimisation step (see the module docstring)."""

    def __init__(self, cfg: LOPRLossConfig, steps_per_epoch: int):
        if steps_per_epoch < 1:
            raise ValueError("steps_per_epoch must be >= 1")
        self.cfg = cfg
        self.steps_per_epoch = int(steps_per_epoch)
        self.warmup_steps = int(math.ceil(cfg.warmup_epochs * self.steps_per_epoch))

    def __call__(self, step: int) -> float:
        """``beta`` used at the 0-based step ``step``."""
        c = self.cfg
        if step < self.warmup_steps:
            return float(c.beta_start)
        if c.anneal_steps <= 0:
            return float(c.beta_end)
        frac = min(1.0, (step - self.warmup_steps) / c.anneal_steps)
        return float(c.beta_start + (c.beta_end - c.beta_start) * frac)


def first_future(observed: int) -> int:
    """Index in ``pred`` (``pred[:, i]`` is frame ``i + 1``) of the first frame after the ``observed`` ones."""
    return max(observed - 1, 0)


def gaussian_kl(q_mean: Tensor, q_std: Tensor, p_mean: Tensor, p_std: Tensor) -> Tensor:
    """Elementwise ``KL(N(q_mean, q_std^2) || N(p_mean, p_std^2))`` (float32)."""
    qm, qs, pm, ps = (t.float() for t in (q_mean, q_std, p_mean, p_std))
    return torch.log(ps / qs) + (qs.pow(2) + (qm - pm).pow(2)) / (2 * ps.pow(2)) - 0.5


def lopr_loss(out: dict, beta: float, cfg: LOPRLossConfig = LOPRLossConfig(), observed: int = 5) -> dict:
    """Negative ELBO of :meth:`LOPR.forward_train`'s output ``out``.

    Returns ``total``, ``recon``, and for the stochastic model ``kl`` (unweighted, after free bits)
    and ``kl_raw``, ``kl_weighted`` (tensors; ``total`` has the graph). ``observed``: frames of the
    window that are context (with ``frames="future"`` only predictions of later frames count).
    """
    pred, target = out["pred"].float(), out["target"].float()
    first = first_future(observed) if cfg.frames == "future" else 0
    pred, target = pred[:, first:], target[:, first:]
    if pred.shape[1] == 0:
        raise ValueError(f"no frame to score: the window has {out['pred'].shape[1] + 1} frames and "
                         f"{observed} are observed")
    d = pred[0, 0].numel()
    err = (pred - target).abs() if cfg.recon == "l1" else (pred - target).pow(2)
    recon = err.flatten(2).sum(-1).mean() / d
    terms = {"recon": recon}
    total = recon
    if "q_mean" in out:
        kl_el = gaussian_kl(out["q_mean"], out["q_std"], out["p_mean"], out["p_std"])[:, first:]
        kl_frame = kl_el.flatten(2).sum(-1) / d                 # (B, frames) nats per latent number
        kl_raw = kl_frame.mean()
        kl = kl_frame.clamp_min(cfg.free_bits).mean() if cfg.free_bits > 0 else kl_raw
        total = recon + beta * kl
        terms.update(kl=kl, kl_raw=kl_raw, kl_weighted=beta * kl)
    terms["total"] = total
    return terms


def pick_decoded_frames(batch: int, n_pred: int, observed: int, count: int,
                        generator: torch.Generator | None = None, device=None) -> Tensor:
    """``(batch, count)`` indices into ``pred`` (``pred[:, i]`` is frame ``i + 1``) of distinct
    future frames per window, drawn uniformly (all future frames when ``count`` exceeds them)."""
    first = first_future(observed)
    n_future = n_pred - first
    if n_future < 1:
        raise ValueError(f"no future frame to decode: {n_pred + 1} frames, {observed} observed")
    count = min(count, n_future)
    keys = torch.rand((batch, n_future), generator=generator, device=device)
    return keys.argsort(dim=1)[:, :count] + first


def decoded_bce(pred: Tensor, ogm: Tensor, frames: Tensor, decode_logits) -> Tensor:
    """Mean binary cross-entropy per cell between ``decode_logits`` of the predicted latents
    ``pred[b, frames[b, j]]`` (VAE-GAN latents, ``(B, T - 1, C, S, S)``, not normalised) and the true
    OGMs ``ogm[b, frames[b, j] + 1]`` (``(B, T, H, W)`` probabilities in [0, 1])."""
    b = torch.arange(pred.shape[0], device=pred.device)[:, None].expand_as(frames)
    z = pred[b, frames].flatten(0, 1)                               # (B * count, C, S, S)
    target = ogm[b, frames + 1].flatten(0, 1).float()               # (B * count, H, W)
    logits = decode_logits(z)[:, 0].float()
    return torch.nn.functional.binary_cross_entropy_with_logits(logits, target.clamp(0, 1))
