"""Any predictor's forecast refined by the diffusion batch decoder (the paper's "+ Diff. Dec." rows).

    model = load_model("runs/lopr::diffusion=runs/diffusion&sampler=ddim&steps=10")
    lopr eval --models "runs/lopr,runs/lopr::diffusion=runs/diffusion&sampler=ddim&steps=10" ...

The wrapped predictor forecasts as usual (LOPR: latents decoded frame by frame by its VAE-GAN's
single-step decoder); :meth:`DiffusionDecoder.refine_sequence` then refines the ``K`` forecasts of
each window ``Delta`` frames at a time, the first window conditioned on the last observed frame and
later ones on the previous window's refined last frame, as the paper does at test time. The
sampler (``ddpm``: the full chain, or ``steps`` of it; ``ddim``: ``steps`` deterministic steps) and
the step count are run-time options of the spec, not of the trained decoder.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .base import Predictor

__all__ = ["RefinedConfig", "DiffusionRefined", "parse_refinement"]

OPTIONS = ("diffusion", "sampler", "steps", "eta")


@dataclass(frozen=True)
class RefinedConfig:
    decoder: str                    #: the diffusion decoder's checkpoint or run directory
    sampler: str = "ddim"           #: ddpm | ddim
    steps: int | None = 10          #: denoising steps (None: every train timestep; ddpm only)
    eta: float = 0.0                #: DDIM's noise scale (0: deterministic given the initial noise)

    def __post_init__(self):
        if self.sampler not in ("ddpm", "ddim"):
            raise ValueError(f"sampler must be ddpm or ddim, got {self.sampler!r}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if self.steps is None and self.sampler == "ddim":
            raise ValueError("the ddim sampler needs steps=N")


def parse_refinement(options: str) -> RefinedConfig:
    """``"diffusion=PATH&sampler=ddim&steps=10"`` -> :class:`RefinedConfig` (one-line errors). ``&``
    separates the options because ``lopr eval --models`` separates models with commas."""
    from ..spec_fields import option_fields

    fields = option_fields(options, OPTIONS, f"one of {', '.join(k + '=...' for k in OPTIONS)}")
    if "diffusion" not in fields:
        raise ValueError(f"model options {options!r} need diffusion=DECODER_RUN")
    steps = fields.get("steps", "10")
    return RefinedConfig(decoder=fields["diffusion"], sampler=fields.get("sampler", "ddim"),
                         steps=None if steps in ("all", "full") else int(steps), eta=float(fields.get("eta", 0.0)))


class DiffusionRefined(Predictor):
    """``inner``'s forecast refined by ``decoder`` (module docstring); stochastic when either is."""

    def __init__(self, inner: Predictor, decoder: torch.nn.Module, config: RefinedConfig):
        super().__init__(config)
        self.inner, self.decoder = inner, decoder

    @property
    def is_stochastic(self) -> bool:
        return True                 # the refinement samples noise even for a deterministic inner model

    @property
    def conditioning_keys(self):
        return getattr(self.inner, "conditioning_keys", ())

    def _predict(self, observed: Tensor, horizon: int, num_samples: int, conditioning: dict,
                 generator: torch.Generator | None) -> Tensor:
        x_hat = self.inner.predict(observed, horizon, num_samples, conditioning, generator)   # (B, K, T, H, W)
        b, k = x_hat.shape[:2]
        last = observed[:, -1].to(x_hat.dtype)[:, None].expand(b, k, *observed.shape[-2:]).reshape(b * k, *observed.shape[-2:])
        cfg = self.config
        out = self.decoder.refine_sequence(x_hat.reshape(b * k, *x_hat.shape[2:]), last, steps=cfg.steps,
                                           sampler=cfg.sampler, generator=generator, eta=cfg.eta)
        return out.reshape(x_hat.shape).clamp(0, 1)


def refined_label(base_label: str, cfg: RefinedConfig) -> str:
    return f"{base_label}+diffusion:{cfg.sampler}-{cfg.steps or 'all'}"
