"""LOPR: the stochastic latent transformer predictor (Lange et al., "LOPR: Latent Occupancy
PRediction using Generative Models"; "Self-supervised Multi-future Occupancy Forecasting for
Autonomous Driving").

Registered as ``"lopr"`` (stochastic) and ``"lopr_deterministic"`` (no ``s_t``). Both are full
:class:`~lopr_models.models.base.Predictor` s: OGM observations in, ``K`` OGM futures out::

    model = create_model("lopr")                      # paper size (embeds a paper-size VAE-GAN)
    out = model.predict(observed, horizon=15, num_samples=10, generator=g,
                        conditioning={"location": one_hot})     # (B, K, 15, H, W)

Pipeline of one forecast:

1. the observed frames are encoded by the *embedded* VAE-GAN encoder, keeping the posterior mean
   ``mu`` (``(C, S, S)`` = 64 x 4 x 4 at paper size), normalised per channel with the buffers
   ``latent_shift`` / ``latent_scale`` (set by the trainer from the training latents);
2. each latent is cut into ``k = patch_grid ** 2`` (4) spatial patches of ``C x S/2 x S/2`` and
   flattened into tokens of ``C * S * S / k`` (256) numbers, projected to ``d_model``, plus a learned
   patch embedding and a sinusoidal encoding of the frame index;
3. two conditioning tokens (a one-hot location code and a one-hot augmentation code, each through
   a linear map, plus a learned type embedding) are prepended to every sequence;
4. three causal transformers (pre-LayerNorm, block-causal over frames: the ``k`` tokens of a frame
   see each other and every earlier frame):

   * the posterior ``Q_phi``: reads ``z_<=t``, outputs mean and std of ``s_t`` (one ``s_dim`` vector
     per patch token);
   * the learned prior ``Q_gamma``: reads ``z_<t``, outputs mean and std of ``s_t``;
   * the deterministic decoder ``P_theta``: its input for step ``t`` is the token of ``z_{t-1}``
     plus a linear map of ``s_t`` (same patch), so with causal attention it predicts ``z_t`` from
     ``z_<t`` and ``s_<=t``; the output head gives the change ``z_t - z_{t-1}`` (``residual``, zero-
     initialised: an untrained model repeats the last latent, i.e. starts as the fixed-frame
     baseline in latent space) or ``z_t`` itself;

5. roll-out: on the observed frames ``s_t`` is sampled from the posterior (which can see them), on
   future frames from the prior; each prediction is fed back to the prior and to ``P_theta``. The
   ``K`` samples run as one batch of ``B * K`` sequences. A key/value cache keeps every layer's
   keys and values, so a new step runs only the new frame's ``k`` tokens (``kv_cache=False``
   recomputes the whole sequence at every step: same numbers, for checks and the benchmark);
6. sliding-window extrapolation: a window holds at most ``observed + future`` frames (the training
   length, the largest frame index the positional encoding saw). When the horizon needs more, the
   last ``extrapolation_context`` frames (default ``observed``) - predictions by then - become the
   observations of a new window (caches rebuilt), and so on: 5 -> 30 with a model trained on
   5 -> 15 is two windows of 15 predicted frames;
7. the predicted latents are de-normalised and decoded frame by frame with the VAE-GAN decoder.

Model width: the paper's tokens have 256 numbers and its transformers 6 layers and 6 heads; 256 is
not divisible by 6, so tokens are *projected* to ``d_model = 264`` (6 heads of 44) and back. With
``d_ff = 4 * d_model`` the three transformers (6 layers each) and the projections hold about 15.5 M
parameters (``parameter_counts``; the VAE-GAN's encoder and decoder, 44.9 M at paper size, come on
top and are frozen). The deterministic variant has only ``P_theta`` (5.2 M).

Conditioning: ``conditioning["location"]`` ``(B, n_locations)`` one-hot over
:data:`lopr_models.data.LOCATIONS` (missing: a zero vector, "unknown"), and
``conditioning["augmentation"]`` ``(B, 16)`` one-hot augmentation code (missing: identity). The
evaluation harness passes ``location`` because the model lists it in ``conditioning_keys``.

Map / planned-trajectory / camera conditioning (``LOPRConfig.conditioning``, registered variants
``lopr_map``, ... ``lopr_map_traj_cam``): :mod:`lopr_models.models.lopr_conditioned`.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..registry import register_model
from .base import Predictor
from .conditioning import ConditioningEncoder
from .lopr_conditioned import ConditionedTokens
from .lopr_config import COND_INPUT_KEYS, CONDITIONED_VARIANTS, PREDICTION_FIELDS, LOPRConfig, parse_decode_option
from .lopr_transformer import CausalTransformer, Dense, KVCache, TokenEmbedding, count_parameters, sinusoidal_encoding
from .vaegan import TINY_FIELDS as _VAEGAN_TINY, VAEGAN, VAEGANConfig

# LOPRConfig and the transformer are defined in lopr_config.py and lopr_transformer.py and re-exported:
# ``from lopr_models.models.lopr import LOPRConfig`` is the public path.
__all__ = ["LOPRConfig", "LOPR", "KVCache", "CausalTransformer", "TokenEmbedding", "Dense", "sinusoidal_encoding",
           "count_parameters", "COND_INPUT_KEYS", "CONDITIONED_VARIANTS", "parse_decode_option"]


def _register_variants(cls):
    for name, flags in CONDITIONED_VARIANTS.items():
        register_model(name, config=LOPRConfig, conditioning=dict(flags))(cls)
    return cls


#: ``lopr_tiny``: configs/lopr_tiny.json's model on the ``vaegan_tiny`` latent space (tests, smoke runs).
TINY_FIELDS = dict(d_model=48, n_heads=6, n_layers=2, n_layers_prior=2, n_layers_posterior=2, d_ff=96, dropout=0.0,
                   s_dim=8, vaegan=VAEGANConfig(**_VAEGAN_TINY))


@_register_variants
@register_model("lopr_tiny", config=LOPRConfig, **TINY_FIELDS)
@register_model("lopr_deterministic", config=LOPRConfig, stochastic=False)
@register_model("lopr", config=LOPRConfig)
class LOPR(ConditionedTokens, Predictor):
    """LOPR predictor; see the module docstring. ``kv_cache`` (default True) selects the cached
    roll-out; ``False`` recomputes the whole sequence at every step (identical outputs)."""

    config: LOPRConfig

    def __init__(self, config: LOPRConfig):
        super().__init__(config)
        if not isinstance(config, LOPRConfig):
            raise TypeError(f"LOPR takes a LOPRConfig, got {type(config).__name__}")
        cfg = config
        self.kv_cache = True
        from ..ego_frame import STORE_RESOLUTION_M
        #: (cell size m, ego offset m) of the grids an ego-frame LOPR moves; the build's default until
        #: :meth:`adopt_grid` (``use_grid``) gives the store's
        self.ego_geometry: tuple = (STORE_RESOLUTION_M, (0.0, 0.0))
        self.conditioning_keys = ("location",) if cfg.use_location else ()
        cc = cfg.conditioning
        if cc is not None:           # what the evaluation harness must load and pass
            self.conditioning_keys += (("map",) if cc.use_map else ()) + \
                (("trajectory", "pose") if cc.use_trajectory else ()) + (("camera",) if cc.use_cameras else ())
        if cfg.ego_frame != "none" and "pose" not in self.conditioning_keys:
            self.conditioning_keys += ("pose",)
        d = cfg.d_model

        def stack(layers: int) -> CausalTransformer:
            return CausalTransformer(d, cfg.n_heads, layers, cfg.d_ff, cfg.dropout)

        self.decoder_embed = TokenEmbedding(cfg)
        self.decoder = stack(cfg.n_layers)
        self.out_head = Dense(d, cfg.token_dim)
        if cfg.residual:
            nn.init.zeros_(self.out_head.weight)
            nn.init.zeros_(self.out_head.bias)
        if cfg.stochastic:
            self.s_proj = Dense(cfg.s_dim, d)
            self.prior_embed = TokenEmbedding(cfg)
            self.prior = stack(cfg.n_layers_prior)
            self.prior_head = Dense(d, 2 * cfg.s_dim)
            self.posterior_embed = TokenEmbedding(cfg)
            self.posterior = stack(cfg.n_layers_posterior)
            self.posterior_head = Dense(d, 2 * cfg.s_dim)
        else:
            self.s_proj = self.prior_embed = self.prior = self.prior_head = None
            self.posterior_embed = self.posterior = self.posterior_head = None
        c = cfg.latent_channels
        self.register_buffer("latent_shift", torch.zeros(c))
        self.register_buffer("latent_scale", torch.ones(c))
        # The embedded VAE-GAN: encoder and decoder only (its discriminator is a training tool).
        self.vaegan = VAEGAN(cfg.vaegan)
        self.vaegan.discriminator = None
        self.vaegan.requires_grad_(False)
        # The map / trajectory / camera conditioning, shared by the three networks (each has its own
        # projection in its TokenEmbedding). Never reads camera_weights: a checkpoint holds the
        # backbone weights; see load_camera_weights. Built last: the unconditioned init is unchanged.
        if cc is not None:
            self.conditioning = ConditioningEncoder(cc, load_weights=False)
            self.register_buffer("camera_pretrained", torch.zeros((), dtype=torch.bool))
        else:
            self.conditioning = None

    # ---------------------------------------------------------------------------------------------
    @property
    def is_stochastic(self) -> bool:
        return self.config.stochastic

    def predictor_parameters(self) -> list[nn.Parameter]:
        """The trainable parameters (everything but the frozen VAE-GAN and a frozen camera backbone)."""
        return [p for n, p in self.named_parameters() if not n.startswith("vaegan.")
                and not (n.startswith("conditioning.") and not p.requires_grad)]

    def parameter_counts(self) -> dict[str, int]:
        out = {"decoder": count_parameters(self.decoder) + count_parameters(self.decoder_embed)
               + count_parameters(self.out_head),
               "prior": count_parameters(self.prior) + count_parameters(self.prior_embed)
               + count_parameters(self.prior_head),
               "posterior": count_parameters(self.posterior) + count_parameters(self.posterior_embed)
               + count_parameters(self.posterior_head) + count_parameters(self.s_proj),
               "vaegan_encoder": count_parameters(self.vaegan.encoder),
               "vaegan_decoder": count_parameters(self.vaegan.decoder)}
        out["predictor"] = out["decoder"] + out["prior"] + out["posterior"]
        if self.conditioning is not None:      # (the per-network projections count in decoder / prior / posterior)
            c = self.conditioning.parameter_counts()
            frozen = 0 if self.config.conditioning.camera_backbone_trainable else c["camera_backbone"]
            out["conditioning"] = c["total"] - frozen
            out["camera_backbone_frozen"] = frozen
            out["predictor"] += out["conditioning"]
        return out

    def train(self, mode: bool = True):
        super().train(mode)
        self.vaegan.eval()          # frozen: always in eval mode
        return self

    @torch.no_grad()
    def load_vaegan_weights(self, vaegan: nn.Module) -> None:
        """Copy the encoder and decoder weights of a trained VAE-GAN (same config) into the model."""
        if getattr(vaegan, "config", None) is not None:
            a = dataclasses.replace(vaegan.config, loss=self.config.vaegan.loss)
            if a != self.config.vaegan:
                raise ValueError("the VAE-GAN's architecture differs from config.vaegan")
        self.vaegan.encoder.load_state_dict(vaegan.encoder.state_dict())
        self.vaegan.decoder.load_state_dict(vaegan.decoder.state_dict())

    @torch.no_grad()
    def set_latent_stats(self, shift: Tensor, scale: Tensor) -> None:
        """Per-channel normalisation of the latents: ``(mu - shift) / scale``."""
        self.latent_shift.copy_(torch.as_tensor(shift, dtype=torch.float32).reshape(-1))
        self.latent_scale.copy_(torch.as_tensor(scale, dtype=torch.float32).reshape(-1).clamp_min(1e-6))

    def normalize(self, z: Tensor) -> Tensor:
        """``(..., C, S, S)`` VAE-GAN latents -> model units."""
        return (z - self.latent_shift[:, None, None].to(z.dtype)) / self.latent_scale[:, None, None].to(z.dtype)

    def denormalize(self, z: Tensor) -> Tensor:
        return z * self.latent_scale[:, None, None].to(z.dtype) + self.latent_shift[:, None, None].to(z.dtype)

    # ---------------------------------------------------------------------------------------------
    def patchify(self, z: Tensor) -> Tensor:
        """``(..., C, S, S)`` -> ``(..., k, C * p * p)`` with ``p = S / patch_grid``, patches row-major."""
        g, c, s = self.config.patch_grid, self.config.latent_channels, self.config.latent_size
        p = s // g
        lead = z.shape[:-3]
        z = z.reshape(-1, c, g, p, g, p).permute(0, 2, 4, 1, 3, 5)
        return z.reshape(*lead, g * g, c * p * p)

    def unpatchify(self, t: Tensor) -> Tensor:
        g, c, s = self.config.patch_grid, self.config.latent_channels, self.config.latent_size
        p = s // g
        lead = t.shape[:-2]
        t = t.reshape(-1, g, g, c, p, p).permute(0, 3, 1, 4, 2, 5)
        return t.reshape(*lead, c, s, s)

    def _cond_inputs(self, n: int, location: Tensor | None, augmentation: Tensor | None, device, dtype):
        cfg = self.config
        if location is None:
            location = torch.zeros(n, cfg.num_locations, device=device, dtype=dtype)
        if augmentation is None:
            augmentation = torch.zeros(n, cfg.num_augmentations, device=device, dtype=dtype)
            augmentation[:, 0] = 1
        location = location.to(device=device, dtype=dtype).reshape(-1, location.shape[-1])
        augmentation = augmentation.to(device=device, dtype=dtype).reshape(-1, augmentation.shape[-1])
        if location.shape != (n, cfg.num_locations) or augmentation.shape != (n, cfg.num_augmentations):
            raise ValueError(f"conditioning: location must be ({n}, {cfg.num_locations}) and augmentation "
                             f"({n}, {cfg.num_augmentations}); got {tuple(location.shape)} and "
                             f"{tuple(augmentation.shape)}")
        return location, augmentation

    def _gaussian(self, head: nn.Module, h: Tensor) -> tuple[Tensor, Tensor]:
        mean, raw = head(h).chunk(2, dim=-1)
        return mean, F.softplus(raw) + self.config.min_std

    @staticmethod
    def _sample(mean: Tensor, std: Tensor, generator: torch.Generator | None) -> Tensor:
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return mean + std * eps

    def _with_cond(self, embed: TokenEmbedding, h: Tensor, fr: Tensor, cond) -> tuple[Tensor, Tensor]:
        c = embed.cond(cond[0], cond[1], h.shape[0], h.device, cond[2] if len(cond) > 2 else None) \
            if cond is not None else None
        if c is None:
            return h, fr
        return torch.cat([c[0], h], dim=1), torch.cat([c[1], fr])

    def _run(self, embed: TokenEmbedding, net: CausalTransformer, tokens: Tensor, first_frame: int,
             cond, cache: KVCache | None, extra: Tensor | None = None) -> Tensor:
        """Embed frames ``first_frame ..`` (prepending the conditioning tokens when ``cond`` is given),
        run ``net``; returns the outputs of the frame tokens ``(N, F, k, d)``."""
        n, f, k, _ = tokens.shape
        h, fr = embed.frames(tokens, first_frame, extra)
        if cond is not None:
            h, fr = self._with_cond(embed, h, fr, cond)
        y = net(h, fr, cache)
        return y[:, y.shape[1] - f * k:].reshape(n, f, k, -1)

    # ---------------------------------------------------------------------------------------------
    def forward_train(self, z: Tensor, location: Tensor | None = None, augmentation: Tensor | None = None,
                      generator: torch.Generator | None = None, conditioning: Mapping | None = None,
                      cond_generator: torch.Generator | None = None,
                      cond_drop: Mapping | None = None) -> dict[str, Tensor]:
        """Teacher-forced pass over normalised latents ``z`` ``(B, T, C, S, S)``.

        With ``config.conditioning``: ``conditioning`` holds the window's map / trajectory / pose /
        camera inputs (see :meth:`conditioning_batch`; the window's current frame is ``observed - 1``),
        ``cond_generator`` draws the modality dropout (training mode), ``cond_drop`` forces it
        (``{"cameras": True}``). Missing inputs give the absent tokens.

        Returns ``pred`` and ``target`` ``(B, T - 1, C, S, S)`` (frames 1 .. T-1), and for the
        stochastic model ``q_mean``, ``q_std`` (posterior of ``s_1 .. s_{T-1}``), ``p_mean``,
        ``p_std`` (prior), each ``(B, T - 1, k, s_dim)``, and the sample ``s``.
        """
        cfg = self.config
        b, t = z.shape[:2]
        if t < 2:
            raise ValueError("need at least 2 frames")
        if t > cfg.max_frames:
            raise ValueError(f"{t} frames exceed the window of {cfg.max_frames} (observed + future)")
        tok = self.patchify(z)                                         # (B, T, k, D)
        cond = self._cond_inputs(b, location, augmentation, z.device, z.dtype) if cfg.num_cond_tokens else None
        if self.conditioning is not None:
            t_o = min(t, cfg.observed)
            ext = self.condition_tokens(conditioning, t_o - 1, 0, tok[:, :t_o], 1, cond_generator, cond_drop)
            cond = (*cond, ext)
        out: dict[str, Tensor] = {"target": z[:, 1:]}
        extra = None
        if cfg.stochastic:
            q = self._run(self.posterior_embed, self.posterior, tok, 0, cond, None)[:, 1:]
            q_mean, q_std = self._gaussian(self.posterior_head, q)
            p = self._run(self.prior_embed, self.prior, tok[:, :-1], 0, cond, None)
            p_mean, p_std = self._gaussian(self.prior_head, p)
            s = self._sample(q_mean, q_std, generator)
            out.update(q_mean=q_mean, q_std=q_std, p_mean=p_mean, p_std=p_std, s=s)
            extra = self.s_proj(s)
        y = self._run(self.decoder_embed, self.decoder, tok[:, :-1], 0, cond, None, extra)
        delta = self.out_head(y)
        pred_tok = tok[:, :-1] + delta if cfg.residual else delta
        out["pred"] = self.unpatchify(pred_tok)
        return out

    # ---------------------------------------------------------------------------------------------
    def _window(self, tok: Tensor, n_steps: int, cond, generator, use_cache: bool) -> list[Tensor]:
        """Predict ``n_steps`` frames after the context tokens ``tok`` ``(N, F0, k, D)`` (frames
        ``0 .. F0-1`` of a window). Returns the predicted tokens, one ``(N, k, D)`` per step."""
        cfg = self.config
        n, f0 = tok.shape[:2]
        temperature = 1.0 if self.training else cfg.sample_temperature
        frames = list(tok.unbind(1))
        s_list: list[Tensor] = []           # s_1, s_2, ... as (N, k, s_dim)
        if cfg.stochastic and f0 > 1:       # posterior on the context frames (they are known)
            q = self._run(self.posterior_embed, self.posterior, tok, 0, cond, None)[:, 1:]
            qm, qs = self._gaussian(self.posterior_head, q)
            s_list = list(self._sample(qm, qs, generator).unbind(1))
        preds: list[Tensor] = []
        if use_cache:
            cap = (cfg.num_cond_tokens + cfg.max_frames * cfg.num_patches)
            c_prior, c_dec = KVCache(cap), KVCache(cap)
            p_last = None
            if cfg.stochastic:
                p_last = self._run(self.prior_embed, self.prior, tok, 0, cond, c_prior)[:, -1]
            if f0 > 1:       # decoder inputs of frames 0 .. F0-2 (they predict known frames)
                extra = self.s_proj(torch.stack(s_list[:f0 - 1], 1)) if cfg.stochastic else None
                self._run(self.decoder_embed, self.decoder, tok[:, :f0 - 1], 0, cond, c_dec, extra)
            for i in range(n_steps):
                t = f0 + i                   # the frame being predicted
                extra = None
                if cfg.stochastic:
                    pm, ps = self._gaussian(self.prior_head, p_last)
                    s_t = self._sample(pm, ps * temperature, generator)
                    s_list.append(s_t)
                    extra = self.s_proj(s_t)[:, None]
                first = cond if (f0 == 1 and i == 0) else None   # the cond tokens are cached otherwise
                y = self._run(self.decoder_embed, self.decoder, frames[t - 1][:, None], t - 1, first, c_dec,
                              extra)[:, 0]
                delta = self.out_head(y)
                z_t = frames[t - 1] + delta if cfg.residual else delta
                frames.append(z_t)
                preds.append(z_t)
                if cfg.stochastic and i + 1 < n_steps:
                    p_last = self._run(self.prior_embed, self.prior, z_t[:, None], t, None, c_prior)[:, 0]
        else:
            for i in range(n_steps):
                t = f0 + i
                ctx = torch.stack(frames, 1)                        # frames 0 .. t-1
                extra = None
                if cfg.stochastic:
                    p_last = self._run(self.prior_embed, self.prior, ctx, 0, cond, None)[:, -1]
                    pm, ps = self._gaussian(self.prior_head, p_last)
                    s_list.append(self._sample(pm, ps * temperature, generator))
                    extra = self.s_proj(torch.stack(s_list[:t], 1))
                y = self._run(self.decoder_embed, self.decoder, ctx, 0, cond, None, extra)[:, -1]
                delta = self.out_head(y)
                z_t = frames[t - 1] + delta if cfg.residual else delta
                frames.append(z_t)
                preds.append(z_t)
        return preds

    def rollout(self, z: Tensor, horizon: int, location: Tensor | None = None, augmentation: Tensor | None = None,
                generator: torch.Generator | None = None, use_cache: bool | None = None,
                return_info: bool = False, conditioning: Mapping | None = None, repeats: int = 1):
        """Autoregressive roll-out in latent space: normalised ``z`` ``(N, T_O, C, S, S)`` ->
        ``(N, horizon, C, S, S)``. Windows of at most ``observed + future`` frames; beyond, the last
        ``context_frames`` frames start a new window. ``return_info``: also a dict with the window
        plan ``windows`` = [(context frames, predicted frames), ...].

        ``conditioning`` (with ``config.conditioning``): the map / trajectory / pose / camera inputs
        of the ``B = N / repeats`` sequences (the ``N`` sequences are ``repeats`` consecutive copies of
        each, as :meth:`predict_latents` makes them); the tokens are computed once per window
        (:meth:`conditioning_batch` says what later windows use)."""
        cfg = self.config
        use_cache = self.kv_cache if use_cache is None else bool(use_cache)
        n = z.shape[0]
        cond = self._cond_inputs(n, location, augmentation, z.device, z.dtype) if cfg.num_cond_tokens else None
        tok = self.patchify(z)
        current = tok.shape[1] - 1                      # the caller's index of the current frame
        if tok.shape[1] > cfg.max_frames - 1:          # keep the most recent frames that fit a window
            tok = tok[:, -(cfg.max_frames - 1):]
        preds: list[Tensor] = []
        plan = []
        ctx = tok
        while len(preds) < horizon:
            steps = min(horizon - len(preds), cfg.max_frames - ctx.shape[1])
            w_cond = cond
            if self.conditioning is not None:
                ext = self.condition_tokens(conditioning, current + len(preds), len(plan), ctx, repeats)
                w_cond = (*cond, ext)
            plan.append((int(ctx.shape[1]), int(steps)))
            new = self._window(ctx, steps, w_cond, generator, use_cache)
            preds += new
            allf = torch.cat([ctx, torch.stack(new, 1)], 1)
            ctx = allf[:, -cfg.context_frames:]
        out = self.unpatchify(torch.stack(preds, 1))
        return (out, {"windows": plan}) if return_info else out

    # ---------------------------------------------------------------------------------------------
    def encode_observed(self, observed: Tensor) -> Tensor:
        """``(B, T, H, W)`` probabilities -> VAE-GAN posterior means ``(B, T, C, S, S)`` (not normalised)."""
        b, t, h, w = observed.shape
        mu, _ = self.vaegan.encode(observed.reshape(b * t, 1, h, w).to(self.device))
        return mu.reshape(b, t, *mu.shape[1:])

    def decode_latents(self, z: Tensor) -> Tensor:
        """``(..., C, S, S)`` VAE-GAN latents -> ``(..., H, W)`` probabilities, ``decode_batch`` frames per call."""
        lead = z.shape[:-3]
        flat = z.reshape(-1, *z.shape[-3:])
        outs = [self.vaegan.decode(flat[i:i + self.config.decode_batch])[:, 0]
                for i in range(0, flat.shape[0], self.config.decode_batch)]
        out = torch.cat(outs) if outs else flat.new_zeros((0, self.config.vaegan.image_size, self.config.vaegan.image_size))
        return out.reshape(*lead, *out.shape[-2:])

    def predict_latents(self, z_obs: Tensor, horizon: int, num_samples: int = 1, conditioning: dict | None = None,
                        generator: torch.Generator | None = None, use_cache: bool | None = None) -> Tensor:
        """VAE-GAN latents ``(B, T_O, C, S, S)`` -> ``(B, K, horizon, C, S, S)`` (not normalised)."""
        cond = conditioning or {}
        b = z_obs.shape[0]
        k_run = num_samples if self.config.stochastic else 1
        z = self.normalize(z_obs)
        loc, aug = cond.get("location"), cond.get("augmentation")
        if k_run > 1:
            z = z.repeat_interleave(k_run, 0)
            loc = loc.repeat_interleave(k_run, 0) if isinstance(loc, Tensor) else loc
            aug = aug.repeat_interleave(k_run, 0) if isinstance(aug, Tensor) else aug
        extra = {"conditioning": cond, "repeats": k_run} if self.conditioning is not None else {}
        pred = self.denormalize(self.rollout(z, horizon, loc, aug, generator, use_cache, **extra))
        pred = pred.reshape(b, k_run, *pred.shape[1:])
        if k_run != num_samples:
            pred = pred.expand(b, num_samples, *pred.shape[2:])
        return pred

    def _predict(self, observed: Tensor, horizon: int, num_samples: int, conditioning: dict,
                 generator: torch.Generator | None) -> Tensor:
        img = self.config.vaegan.image_size
        if observed.shape[-2:] != (img, img):
            raise ValueError(f"LOPR's VAE-GAN takes {img} x {img} grids, got {tuple(observed.shape[-2:])}")
        dev = observed.device
        x = observed.to(self.device, torch.float32)
        cond = {k: (v.to(self.device) if isinstance(v, Tensor) else v) for k, v in conditioning.items()}
        pose = self._window_pose(cond) if self.config.ego_frame != "none" else None
        if pose is not None:
            x = self.to_ego_frame(x, pose[:, :x.shape[1]])
        z_obs = self.encode_observed(x)
        b = x.shape[0]
        k_run = num_samples if self.config.stochastic else 1
        zp = self.predict_latents(z_obs, horizon, k_run, cond, generator)       # (B, k_run, H, C, S, S)
        out = self.decode_latents(zp).clamp(0, 1)
        if self.config.decode == "residual":     # the last observed frame plus the decoded change since it
            change = out - self.decode_latents(z_obs[:, -1])[:, None, None]             # (B, K, F, H, W)
            if self.config.change_threshold > 0:
                change = torch.where(change.abs() >= self.config.change_threshold, change, torch.zeros_like(change))
            out = (x[:, -1, None, None] + change).clamp(0, 1)
        if pose is not None:
            out = self._to_future_frames(out, pose, x.shape[1])
        if k_run != num_samples:
            out = out.expand(b, num_samples, *out.shape[2:]).clone()
        return out.to(dev)

    def with_prediction(self, **fields) -> "LOPR":
        """This model (same weights) predicting with other prediction-time settings: ``decode``,
        ``change_threshold`` (``LOPRConfig.decode``) and ``sample_temperature``; a field the weights
        depend on is refused. ``decode`` alone resets ``change_threshold`` to 0 (a threshold belongs
        to the decode it was chosen with)."""
        from dataclasses import replace

        bad = sorted(set(fields) - set(PREDICTION_FIELDS))
        if bad:
            raise ValueError(f"with_prediction sets {', '.join(PREDICTION_FIELDS)}; {', '.join(bad)} change the model")
        if "decode" in fields:
            fields.setdefault("change_threshold", 0.0)
        self.config = replace(self.config, **fields)
        return self

    # ------------------------------------------------------------------------------ ego frame
    def adopt_grid(self, grid) -> None:
        """Move grids with the store's cell size and ego offset (:func:`~lopr_models.models.base.use_grid`)."""
        from ..ego_frame import grid_geometry

        self.ego_geometry = grid_geometry(grid)

    def _window_pose(self, cond: dict) -> Tensor:
        from ..ego_frame import window_pose

        return window_pose(cond, f"a LOPR with ego_frame={self.config.ego_frame!r}", self.device,
                           why="it forecasts in the last observed ego frame")

    def to_ego_frame(self, frames: Tensor, pose: Tensor) -> Tensor:
        """``frames`` ``(B, T, H, W)`` seen from the last observed ego frame, given their poses in it
        ``(B, T, 4, 4)`` (the training windows, observed and future frames, are moved the same way)."""
        from ..ego_frame import to_last_observed

        return to_last_observed(frames, pose, *self.ego_geometry)

    def _to_future_frames(self, out: Tensor, pose: Tensor, t_obs: int) -> Tensor:
        """Forecasts ``(B, K, F, H, W)`` in the last observed frame -> each in its future ego frame."""
        from ..ego_frame import to_future_frames

        return to_future_frames(out, pose, t_obs, self.config.ego_frame, *self.ego_geometry)
