"""LOPR's diffusion batch decoder: refines the single-frame VAE-GAN decodings of a window of
``Delta`` predicted frames jointly, with a video diffusion model.

The denoiser (:class:`~lopr_models.models.diffusion_unet.DenoiserUNet3D`) sees, per window, three
channels over ``Delta`` frames, all scaled from probabilities in ``[0, 1]`` to ``[-1, 1]``:

0. the noisy frames ``x_k`` (during training: the true frames ``x[t-Delta:t]`` noised to step ``k``);
1. the single-frame decoder's frames ``x_hat[t-Delta:t]``;
2. the frame before the window, ``x[t-Delta-1]``, repeated over the ``Delta`` frames,

plus the diffusion timestep ``k``. Training (:meth:`DiffusionDecoder.training_loss`) is the DDPM
objective: MSE between the UNet output and the noise (``prediction_type="epsilon"``) or the velocity
(``"v_prediction"``), with diffusers' ``DDPMScheduler.add_noise``.

Sampling (:meth:`DiffusionDecoder.refine`), the scheduler a run-time choice:

* ``sampler="ddpm"``: diffusers' ``DDPMScheduler``, ancestral sampling. ``steps=None`` (or the number
  of train timesteps) is the full DDPM chain; fewer steps run the strided ancestral sampler on a subset
  of timesteps (the same scheduler; with the full count it *is* DDPM, bit for bit).
* ``sampler="ddim"``: diffusers' ``DDIMScheduler`` with ``eta`` (default 0: deterministic given the
  initial noise), ``steps`` typically 5-20. With ``eta=1`` and the full step count it is the DDPM
  sampler up to float rounding (same posterior mean and variance, same noise draws).

All noise comes from ``generator`` (initial noise, then each ancestral step), so a fixed generator
state gives the same refinement. :meth:`DiffusionDecoder.refine_sequence` runs horizons longer than
``Delta`` window by window: the first window's preceding frame is the last real observation, later
windows use the previous window's refined last frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from diffusers import DDIMScheduler, DDPMScheduler

from ..registry import register_model
from .base import check_frozen_dataclass
from .diffusion_unet import DenoiserUNet3D

__all__ = ["DiffusionDecoderConfig", "DiffusionDecoder", "TINY_FIELDS"]

_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
_PREDICTIONS = ("epsilon", "v_prediction")
_SPACINGS = ("leading", "trailing", "linspace")


@dataclass(frozen=True)
class DiffusionDecoderConfig:
    """Settings of the diffusion batch decoder."""

    delta: int = 15                                         #: frames per refined window (Delta)
    block_out_channels: tuple[int, ...] = (64, 128, 256, 256)  #: UNet widths per level (/2 spatially per level)
    layers_per_block: int = 2                               #: ResNet + temporal conv pairs per down level
    norm_num_groups: int = 32
    patch_size: int = 1                                     #: p x p cells folded into channels (UNet at H / p)
    temporal_dropout: float = 0.1                           #: dropout in diffusers' temporal convs
    num_train_timesteps: int = 1000
    beta_schedule: str = "linear"                           #: "linear", "scaled_linear", "squaredcos_cap_v2"
    beta_start: float = 1e-4
    beta_end: float = 0.02
    prediction_type: str = "epsilon"                        #: "epsilon" or "v_prediction"
    clip_sample: bool = True                                #: clip the predicted clean frames to [-1, 1]
    timestep_spacing: str = "trailing"                      #: few-step grid; "trailing" starts at the last step

    def __post_init__(self):
        object.__setattr__(self, "block_out_channels", tuple(int(c) for c in self.block_out_channels))
        if self.delta < 1 or self.layers_per_block < 1 or self.num_train_timesteps < 2 or self.patch_size < 1:
            raise ValueError("delta >= 1, layers_per_block >= 1, num_train_timesteps >= 2 and patch_size >= 1 needed")
        if not self.block_out_channels or any(c < 1 or c % self.norm_num_groups for c in self.block_out_channels):
            raise ValueError(f"block_out_channels {self.block_out_channels} must be positive multiples of "
                             f"norm_num_groups ({self.norm_num_groups})")
        if self.beta_schedule not in _SCHEDULES:
            raise ValueError(f"beta_schedule must be one of {_SCHEDULES}, got {self.beta_schedule!r}")
        if self.prediction_type not in _PREDICTIONS:
            raise ValueError(f"prediction_type must be one of {_PREDICTIONS}, got {self.prediction_type!r}")
        if self.timestep_spacing not in _SPACINGS:
            raise ValueError(f"timestep_spacing must be one of {_SPACINGS}, got {self.timestep_spacing!r}")
        if not 0 <= self.temporal_dropout < 1 or not 0 < self.beta_start < self.beta_end < 1:
            raise ValueError("0 <= temporal_dropout < 1 and 0 < beta_start < beta_end < 1 needed")

    @classmethod
    def paper(cls) -> "DiffusionDecoderConfig":
        """The full-size decoder: 15-frame windows of 128 x 128 grids, 1000 DDPM steps."""
        return cls()

    @classmethod
    def tiny(cls) -> "DiffusionDecoderConfig":
        """A test-size decoder (any delta; frames divisible by 2)."""
        return cls(**TINY_FIELDS)


#: ``diffusion_decoder_tiny``: :meth:`DiffusionDecoderConfig.tiny`'s fields.
TINY_FIELDS = dict(delta=4, block_out_channels=(8, 16), layers_per_block=1, norm_num_groups=4, temporal_dropout=0.0,
                   num_train_timesteps=50, beta_end=0.2)


# Registered so that the checkpoint module saves and loads it like every model (config.json + safetensors).
# It is not a Predictor: it is registered when this module is imported (diffusers is an optional extra, so
# lopr_models.models does not import it), like the VAE-GAN it is a component, not a forecaster.
@register_model("diffusion_decoder_tiny", config=DiffusionDecoderConfig, **TINY_FIELDS)
@register_model("diffusion_decoder", config=DiffusionDecoderConfig)
class DiffusionDecoder(nn.Module):
    """Diffusion batch decoder (module docstring). Inputs and outputs are probabilities in ``[0, 1]``."""

    def __init__(self, config: DiffusionDecoderConfig | None = None):
        super().__init__()
        config = DiffusionDecoderConfig() if config is None else config
        check_frozen_dataclass(config)
        self.config = config
        self.unet = DenoiserUNet3D(in_channels=3, out_channels=1, block_out_channels=config.block_out_channels,
                                   layers_per_block=config.layers_per_block, norm_num_groups=config.norm_num_groups,
                                   temporal_dropout=config.temporal_dropout, patch_size=config.patch_size)
        self.noise_scheduler = self.make_scheduler("ddpm")

    # ---------------------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def make_scheduler(self, sampler: str = "ddpm"):
        """A fresh diffusers scheduler for this config (``"ddpm"`` or ``"ddim"``)."""
        c = self.config
        common = dict(num_train_timesteps=c.num_train_timesteps, beta_start=c.beta_start, beta_end=c.beta_end,
                      beta_schedule=c.beta_schedule, prediction_type=c.prediction_type, clip_sample=c.clip_sample,
                      clip_sample_range=1.0, timestep_spacing=c.timestep_spacing)
        if sampler == "ddpm":
            return DDPMScheduler(variance_type="fixed_small", **common)
        if sampler == "ddim":
            return DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **common)
        raise ValueError(f"sampler must be 'ddpm' or 'ddim', got {sampler!r}")

    @staticmethod
    def _scale(x: Tensor) -> Tensor:
        return x * 2 - 1

    def _condition(self, x_hat: Tensor, x_prev: Tensor) -> Tensor:
        """``(B, Delta, H, W)`` and ``(B, H, W)`` probabilities -> the 2 conditioning channels ``(B, 2, Delta, H, W)``."""
        if x_hat.ndim != 4 or x_prev.ndim != 3 or x_prev.shape != (x_hat.shape[0], *x_hat.shape[2:]):
            raise ValueError(f"need x_hat (B, Delta, H, W) and x_prev (B, H, W), got {tuple(x_hat.shape)} and "
                             f"{tuple(x_prev.shape)}")
        if x_hat.shape[1] != self.config.delta:
            raise ValueError(f"windows have {self.config.delta} frames, got {x_hat.shape[1]}")
        x_hat = self._scale(x_hat.to(self.device, torch.float32))
        x_prev = self._scale(x_prev.to(self.device, torch.float32))
        return torch.stack([x_hat, x_prev[:, None].expand_as(x_hat)], 1)

    def denoise(self, x_noisy: Tensor, timestep: Tensor | int, cond: Tensor) -> Tensor:
        """UNet output ``(B, Delta, H, W)`` for the scaled noisy frames ``(B, Delta, H, W)`` and ``cond``."""
        return self.unet(torch.cat([x_noisy[:, None], cond], 1), timestep)[:, 0]

    def _randn(self, shape, generator: torch.Generator | None) -> Tensor:
        dev = generator.device if generator is not None else self.device
        return torch.randn(shape, generator=generator, device=dev).to(self.device)

    # ---------------------------------------------------------------------------------------------
    def training_loss(self, x_true: Tensor, x_hat: Tensor, x_prev: Tensor,
                      generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """DDPM loss on one batch of windows: ``{"loss": MSE of the noise (or v) prediction}``.

        ``x_true`` and ``x_hat`` are ``(B, Delta, H, W)``, ``x_prev`` ``(B, H, W)`` (the true frame before
        the window); timesteps and noise are drawn from ``generator``."""
        cond = self._condition(x_hat, x_prev)
        if x_true.shape != x_hat.shape:
            raise ValueError(f"x_true {tuple(x_true.shape)} and x_hat {tuple(x_hat.shape)} must match")
        x0 = self._scale(x_true.to(self.device, torch.float32))
        b = x0.shape[0]
        gdev = generator.device if generator is not None else self.device
        t = torch.randint(0, self.config.num_train_timesteps, (b,), generator=generator, device=gdev).to(self.device)
        noise = self._randn(x0.shape, generator)
        x_noisy = self.noise_scheduler.add_noise(x0, noise, t)
        target = noise if self.config.prediction_type == "epsilon" else self.noise_scheduler.get_velocity(x0, noise, t)
        pred = self.denoise(x_noisy, t, cond)
        return {"loss": F.mse_loss(pred.float(), target.float())}

    @torch.no_grad()
    def refine(self, x_hat: Tensor, x_prev: Tensor, steps: int | None = None, sampler: str = "ddpm",
               generator: torch.Generator | None = None, eta: float = 0.0, return_timesteps: bool = False,
               max_steps: int | None = None):
        """Sample refined frames ``(B, Delta, H, W)`` in ``[0, 1]`` given the single-frame decodings
        ``x_hat`` ``(B, Delta, H, W)`` and the preceding frame ``x_prev`` ``(B, H, W)``.

        ``steps``: denoising steps (``None``: all train timesteps); ``sampler``: ``"ddpm"`` (ancestral;
        a subset of timesteps when ``steps`` is smaller) or ``"ddim"`` (``eta``: 0 deterministic, 1 the
        DDPM variance). Runs in eval mode (no dropout) and restores the training flag. With
        ``return_timesteps`` also returns the list of timesteps visited. ``max_steps`` stops after the
        first ``max_steps`` timesteps of that schedule and returns the partly denoised frames: the
        benchmark times the first steps of a chain too long to run to the end."""
        cond = self._condition(x_hat, x_prev)
        n = self.config.num_train_timesteps if steps is None else int(steps)
        if not 1 <= n <= self.config.num_train_timesteps:
            raise ValueError(f"steps must be in [1, {self.config.num_train_timesteps}], got {steps!r}")
        if sampler != "ddim" and eta != 0.0:
            raise ValueError("eta applies to the DDIM sampler only")
        scheduler = self.make_scheduler(sampler)
        scheduler.set_timesteps(n, device=self.device)
        was_training = self.training
        self.eval()
        try:
            x = self._randn(x_hat.shape, generator)            # init_noise_sigma is 1 for both schedulers
            visited = []
            for t in scheduler.timesteps[:max_steps]:
                out = self.denoise(x, t, cond)
                kw = dict(eta=eta, use_clipped_model_output=True) if sampler == "ddim" else {}
                x = scheduler.step(out, t, x, generator=generator, **kw).prev_sample
                visited.append(int(t))
        finally:
            self.train(was_training)
        probs = ((x + 1) / 2).clamp(0, 1)
        return (probs, visited) if return_timesteps else probs

    def refine_sequence(self, x_hat: Tensor, last_observed: Tensor, steps: int | None = None, sampler: str = "ddpm",
                        generator: torch.Generator | None = None, eta: float = 0.0) -> Tensor:
        """Refine ``(B, T, H, W)`` decodings window by window (``Delta`` frames each) -> ``(B, T, H, W)``.

        The first window conditions on ``last_observed`` ``(B, H, W)`` (the last real frame), each later
        window on the previous window's refined last frame. A last window shorter than ``Delta`` is
        padded by repeating its last decoded frame, and the padding is dropped."""
        if x_hat.ndim != 4:
            raise ValueError(f"x_hat must be (B, T, H, W), got {tuple(x_hat.shape)}")
        d = self.config.delta
        prev = last_observed
        outs = []
        for s in range(0, x_hat.shape[1], d):
            win = x_hat[:, s:s + d]
            k = win.shape[1]
            if k < d:
                win = torch.cat([win, win[:, -1:].expand(-1, d - k, -1, -1)], 1)
            ref = self.refine(win, prev, steps=steps, sampler=sampler, generator=generator, eta=eta)[:, :k]
            outs.append(ref)
            prev = ref[:, -1]
        if not outs:
            return x_hat.new_zeros(x_hat.shape)
        return torch.cat(outs, 1).to(x_hat.device)
