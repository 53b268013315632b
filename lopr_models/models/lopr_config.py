"""The configuration of LOPR (:class:`LOPRConfig`), its registered conditioned variants and the
``decode=`` spec option's parser: what a checkpoint's ``config.json`` holds, apart from the network.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

from ..spec_fields import MAX_TEMPERATURE, number_field, option_fields
from .conditioning import ConditioningConfig
from .vaegan import VAEGANConfig

__all__ = ["LOPRConfig", "EGO_FRAMES", "DECODES", "PREDICTION_FIELDS", "COND_INPUT_KEYS", "CONDITIONED_VARIANTS",
           "parse_decode_option"]

EGO_FRAMES = ("none", "constant_velocity", "planned")
DECODES = ("full", "residual")
#: the ``LOPRConfig`` fields that change how a trained LOPR predicts, not its weights (``LOPR.with_prediction``)
PREDICTION_FIELDS = ("decode", "change_threshold", "sample_temperature")

#: keys of ``conditioning`` dicts (``predict``, ``rollout``, ``forward_train``) read by the
#: map / trajectory / camera conditioning (:mod:`lopr_models.models.conditioning`).
COND_INPUT_KEYS = ("map", "trajectory", "pose", "camera", "cameras", "map_present", "trajectory_present",
                   "cameras_present", "camera_present")


@dataclass(frozen=True)
class LOPRConfig:
    """Architecture of LOPR (paper defaults). The latent shape comes from the nested VAE-GAN config."""

    #: False: the deterministic variant (no ``s_t``, no prior / posterior networks).
    stochastic: bool = True
    #: training window: ``observed`` context frames + ``future`` predicted frames (10 Hz). A window
    #: never exceeds ``observed + future`` frames at prediction time (see sliding windows).
    observed: int = 5
    future: int = 15
    #: frames carried into the next window when extrapolating; 0: ``observed``.
    extrapolation_context: int = 0
    #: patches per side: ``k = patch_grid ** 2`` tokens per latent frame.
    patch_grid: int = 2
    d_model: int = 264
    n_heads: int = 6
    n_layers: int = 6              #: layers of the decoder P_theta
    n_layers_prior: int = 6        #: layers of the learned prior Q_gamma
    n_layers_posterior: int = 6    #: layers of the posterior Q_phi
    d_ff: int = 1056
    dropout: float = 0.1
    #: size of ``s_t`` per patch token (``k * s_dim`` numbers per frame).
    s_dim: int = 64
    #: std = softplus(raw) + min_std for the prior and posterior Gaussians.
    min_std: float = 1e-4
    #: the decoder predicts ``z_t - z_{t-1}`` (head initialised to zero) instead of ``z_t``.
    residual: bool = True
    use_location: bool = True
    use_augmentation: bool = True
    num_locations: int = 12
    num_augmentations: int = 16
    #: frames per VAE-GAN decoder call at prediction time.
    decode_batch: int = 64
    #: the embedded VAE-GAN (encoder + decoder weights are part of the LOPR checkpoint).
    vaegan: VAEGANConfig = field(default_factory=VAEGANConfig)
    #: the frame LOPR forecasts in. ``none``: each frame's own ego frame (the paper). ``constant_velocity``
    #: / ``planned``: the last observed ego frame (observed frames moved into it with their poses, so the
    #: static world stands still), the forecast then moved to the future ego frames by constant velocity
    #: or the planned trajectory (:mod:`lopr_models.ego_frame`; needs ``conditioning["pose"]``). Training
    #: moves each whole window into its last observed frame with the true poses (``train.augment="online"``).
    ego_frame: str = "none"
    #: how forecast latents become frames. ``full``: each decoded on its own (the paper). ``residual``
    #: (needs an ``ego_frame``): the last observed frame plus the decoded change since it,
    #: ``clamp(x_last + D(z_t) - D(z_last), 0, 1)``. In the last observed ego frame the static world
    #: stands still, so what the forecast leaves unchanged keeps the observed frame's sharpness and the
    #: VAE-GAN's reconstruction error cancels; only what the model moves comes from the decoder. A
    #: prediction-time choice: the training objective is the same (``lopr eval`` spec ``RUN::decode=residual``).
    decode: str = "full"
    #: with ``decode="residual"``: decoded changes smaller than this (in probability) are dropped, since
    #: the VAE-GAN's reconstruction noise makes small changes everywhere; 0 keeps every change.
    change_threshold: float = 0.0
    #: at prediction time the prior's standard deviation is multiplied by this before ``s_t`` is
    #: sampled (training is unaffected); above 1 the K samples spread further, which a best-of-K
    #: score can reward. Spec ``RUN::temperature=TAU``.
    sample_temperature: float = 1.0
    #: map / planned trajectory / camera conditioning (:mod:`lopr_models.models.conditioning`);
    #: None: off. A dict is converted; its missing ``d_model``, ``observed``, ``future`` and
    #: ``ogm_embed_dim`` are taken from this config (``token_dim`` for the last).
    conditioning: ConditioningConfig | None = None

    def __post_init__(self):
        if isinstance(self.vaegan, dict):
            from ..registry import config_from_dict
            object.__setattr__(self, "vaegan", config_from_dict(VAEGANConfig, self.vaegan))
        if not isinstance(self.vaegan, VAEGANConfig):
            raise TypeError(f"vaegan must be a VAEGANConfig, got {type(self.vaegan).__name__}")
        for name in ("observed", "future", "patch_grid", "d_model", "n_heads", "n_layers", "d_ff", "s_dim",
                     "decode_batch"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.stochastic and (self.n_layers_prior < 1 or self.n_layers_posterior < 1):
            raise ValueError("the stochastic model needs n_layers_prior >= 1 and n_layers_posterior >= 1")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} must be divisible by n_heads {self.n_heads} "
                             "(tokens are projected to d_model; e.g. 264 or 384 for 6 heads)")
        if self.latent_size % self.patch_grid:
            raise ValueError(f"the latent size {self.latent_size} must be divisible by patch_grid {self.patch_grid}")
        ctx = self.context_frames
        if not 1 <= ctx < self.max_frames:
            raise ValueError(f"extrapolation_context {ctx} must be in 1..{self.max_frames - 1}")
        if not 0 <= self.dropout < 1 or self.min_std <= 0:
            raise ValueError("dropout must be in [0, 1) and min_std > 0")
        if self.num_locations < 1 or self.num_augmentations < 1:
            raise ValueError("num_locations and num_augmentations must be >= 1")
        if self.ego_frame not in EGO_FRAMES:
            raise ValueError(f"ego_frame must be one of {', '.join(EGO_FRAMES)}, got {self.ego_frame!r}")
        if self.decode not in DECODES:
            raise ValueError(f"decode must be one of {', '.join(DECODES)}, got {self.decode!r}")
        if not 0 <= self.change_threshold < 1:
            raise ValueError(f"change_threshold must be in [0, 1), got {self.change_threshold!r}")
        if not 0 < self.sample_temperature <= MAX_TEMPERATURE:
            raise ValueError(f"sample_temperature must be in (0, {MAX_TEMPERATURE:g}], got {self.sample_temperature!r}")
        if self.decode == "residual" and self.ego_frame == "none":
            raise ValueError("decode='residual' adds the decoded change to the last observed frame, which only "
                             "stands still in the last observed ego frame: set ego_frame too")
        c = self.conditioning
        if isinstance(c, Mapping):
            from ..registry import config_from_dict
            c = {"d_model": self.d_model, "observed": self.observed, "future": self.future,
                 "ogm_embed_dim": self.token_dim, **{k: v for k, v in c.items() if not str(k).startswith("_")}}
            c = config_from_dict(ConditioningConfig, c)
            object.__setattr__(self, "conditioning", c)
        if c is not None:
            if not isinstance(c, ConditioningConfig):
                raise TypeError(f"conditioning must be a ConditioningConfig, a dict or None, got {type(c).__name__}")
            bad = [f"{k} {getattr(c, k)} != {getattr(self, k)}" for k in ("d_model", "observed", "future")
                   if getattr(c, k) != getattr(self, k)]
            if bad:
                raise ValueError("conditioning must match the model: " + ", ".join(bad))
            if not c.modalities:
                raise ValueError("conditioning switches every modality off; use conditioning=None")
            if c.use_cameras and c.ogm_embed_dim != self.token_dim:
                raise ValueError(f"conditioning.ogm_embed_dim {c.ogm_embed_dim} must be the token size "
                                 f"{self.token_dim} (the camera module reads the latent patch tokens)")

    @property
    def latent_channels(self) -> int:
        return self.vaegan.latent_channels

    @property
    def latent_size(self) -> int:
        return self.vaegan.latent_size

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        return self.vaegan.latent_shape

    @property
    def num_patches(self) -> int:
        return self.patch_grid ** 2

    @property
    def token_dim(self) -> int:
        return self.latent_channels * (self.latent_size // self.patch_grid) ** 2

    @property
    def max_frames(self) -> int:
        return self.observed + self.future

    @property
    def context_frames(self) -> int:
        return self.extrapolation_context or self.observed

    @property
    def num_code_tokens(self) -> int:
        """The location and augmentation tokens."""
        return int(self.use_location) + int(self.use_augmentation)

    @property
    def num_cond_tokens(self) -> int:
        """Every token of frame index -1: location, augmentation, then the map / trajectory /
        camera tokens of ``conditioning``."""
        return self.num_code_tokens + (self.conditioning.num_tokens if self.conditioning is not None else 0)

    @property
    def data_flags(self) -> dict[str, bool]:
        """The dataset modalities the conditioning needs (``OGMSequenceDataset`` / ``LatentWindowDataset``
        keyword arguments ``maps``, ``trajectory``, ``cameras``)."""
        c = self.conditioning
        return {"maps": bool(c and c.use_map), "trajectory": bool(c and c.use_trajectory) or self.ego_frame != "none",
                "cameras": bool(c and c.use_cameras)}


#: Registered conditioned variants: ``lopr_<modalities>`` with the modalities in token order (map,
#: traj, cam); each is ``lopr`` with ``conditioning`` switching those on (paper-size encoders; a
#: given config or a ``conditioning`` override replaces the variant's).
CONDITIONED_VARIANTS: dict[str, dict[str, bool]] = {
    "lopr_" + "_".join(tag for tag, on in zip(("map", "traj", "cam"), flags) if on):
        {"use_map": flags[0], "use_trajectory": flags[1], "use_cameras": flags[2]}
    for flags in ((1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (1, 1, 1))
}
CONDITIONED_VARIANTS = {k: {m: bool(v) for m, v in d.items()} for k, d in CONDITIONED_VARIANTS.items()}


def parse_decode_option(options: str) -> dict:
    """``"decode=residual[&threshold=T]"`` or ``"decode=full"`` (a model spec's options) -> the
    ``LOPRConfig`` fields they set; one-line errors."""

    expected = "decode=residual[&threshold=T] or decode=full"
    raw = option_fields(options, ("decode", "threshold"), expected)
    if raw.get("decode") not in DECODES:
        raise ValueError(f"model option {options!r}: expected {expected}")
    fields: dict = {"decode": raw["decode"]}
    if "threshold" in raw:
        fields["change_threshold"] = number_field(options, raw["threshold"], expected + " (T a number)")
    return fields
