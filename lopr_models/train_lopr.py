"""Training LOPR (``lopr train lopr``): the transformer predictor on the latents of a frozen VAE-GAN.

    summary = train_lopr("data.zarr", "LATENTS.zarr", "runs/vaegan", "runs/lopr", "configs/lopr_tiny.json")

Inputs: the L-OGM store (window index, locations, ground truth for the image grids), the latent
store ``lopr encode`` wrote from it, and the VAE-GAN checkpoint (or run directory) that wrote those
latents. A fresh run checks that the latents are that VAE-GAN's (it re-encodes two frames and
compares), copies the VAE-GAN's encoder and decoder into the LOPR model (so a LOPR checkpoint alone
rebuilds the whole OGM -> OGM predictor), and sets the model's per-channel latent normalisation
from the training scenes' latents.

Run directory, resume, logs and progress are those of the VAE-GAN trainer
(:class:`lopr_models.train.RunDir`, :class:`~lopr_models.train.CSVLogger`,
:class:`~lopr_models.train.Progress`, :func:`~lopr_models.train.capture_rng_state`): ``run.json``,
``log.csv`` (one row per step), ``events.log``, ``images/step_*.png`` (truth and sampled futures of
one window), ``checkpoints/step_*/`` (registry checkpoints with a ``training_state.pt``) and
``checkpoints/latest``. Resuming is exact: the window order is a function of (seed, epoch) plus a
cursor, augmentation codes of (seed, epoch, window), and the posterior noise generator and torch's
global RNG (dropout) are checkpointed, so N steps + resume + N steps gives the weights of 2 N steps
(bitwise on CPU).

A config file is a JSON object with sections ``"model"`` (fields of
:class:`~lopr_models.models.lopr.LOPRConfig` but ``vaegan``, which comes from the VAE-GAN
checkpoint; ``"stochastic": false`` trains ``lopr_deterministic``), ``"loss"``
(:class:`~lopr_models.objectives.lopr.LOPRLossConfig`) and ``"train"`` (:class:`LOPRTrainConfig`);
keys starting with ``_`` are comments.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from . import registry as R
from .objectives.lopr import KLSchedule, LOPRLossConfig, decoded_bce, lopr_loss, pick_decoded_frames
from .train import (ConfigMismatch, CSVLogger, MixedPrecision, Progress, RunDir, capture_rng_state, resolve_device,
                    restore_rng_state, run_loop, save_image_grid, seed_everything)

__all__ = ["LOPRTrainConfig", "load_lopr_config", "LOPRTrainer", "train_lopr", "check_latents_match",
           "LR_SCHEDULES"]

LR_SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class LOPRTrainConfig:
    """Optimisation, data and bookkeeping settings of :func:`train_lopr` (the ``"train"`` section)."""

    steps: int = 200_000
    batch_size: int = 16
    lr: float = 1e-4               #: AdamW learning rate
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.01
    warmup_steps: int = 1000       #: linear learning-rate warm-up
    lr_schedule: str = "constant"  #: constant | cosine (to min_lr_ratio * lr at the last step)
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0         #: max gradient norm (0: off)
    #: none | reverse (time reversal, exact on stored latents) | online (all grid symmetries on the
    #: OGMs, encoded on the fly by the VAE-GAN: slow at paper size)
    augment: str = "reverse"
    rate_hz: float = 10.0          #: window frame rate (stride 2 on 20 Hz nuScenes stores)
    window_step: int | None = None  #: store frames between window starts (default: the stride)
    #: train on z ~ N(mu, exp(logvar)) instead of mu (the stored posterior; not in "online" mode).
    sample_latents: bool = False
    #: per-channel normalisation of the latents from the training scenes (else identity).
    normalize_latents: bool = True
    seed: int = 0
    amp: bool = True               #: mixed precision (CUDA only)
    deterministic: bool = False    #: torch.use_deterministic_algorithms during training
    log_every: int = 10
    image_every: int = 1000        #: image grid interval (0: never)
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3      #: newest checkpoints kept (0: all)
    #: fresh runs of a conditioned model: a LOPR checkpoint (same conditioning config) whose
    #: conditioning encoder initialises this one (the paper trains the camera module on a short
    #: deterministic task first); None: random init.
    init_conditioning: str | None = None
    #: keep the conditioning encoder fixed (no gradients) during this run.
    freeze_conditioning: bool = False
    #: fresh runs: a LOPR checkpoint with the same model config whose weights (latent normalisation
    #: included) initialise this one, e.g. to fine-tune with another objective; None: random init.
    init_weights: str | None = None

    def __post_init__(self):
        from .latents import AUGMENT_MODES

        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        if self.augment not in AUGMENT_MODES:
            raise ValueError(f"augment must be one of {AUGMENT_MODES}, got {self.augment!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.steps < 0 or self.batch_size < 1 or self.checkpoint_every < 1 or self.log_every < 1:
            raise ValueError("steps >= 0, batch_size >= 1, checkpoint_every >= 1 and log_every >= 1 needed")
        if self.lr <= 0 or len(self.betas) != 2 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError("lr must be > 0, betas a pair and min_lr_ratio in [0, 1]")
        if self.sample_latents and self.augment == "online":
            raise ValueError("sample_latents needs stored latents (augment 'none' or 'reverse')")


#: train fields that may change when resuming (bookkeeping only).
_RESUME_MUTABLE = {"steps", "log_every", "image_every", "checkpoint_every", "keep_checkpoints"}


def _strip(d: Mapping | None) -> dict:
    return {k: v for k, v in (d or {}).items() if not k.startswith("_")}


def load_lopr_config(path: str | os.PathLike | None = None, **train_overrides: Any
                     ) -> tuple[dict, LOPRLossConfig, LOPRTrainConfig]:
    """Read a LOPR config file (see the module docstring); ``None`` gives the defaults (paper size).

    Returns ``(model_fields, LOPRLossConfig, LOPRTrainConfig)``; ``model_fields`` is a dict of
    :class:`~lopr_models.models.lopr.LOPRConfig` fields (validated), to be completed with the
    VAE-GAN config.
    """
    from .models.lopr import LOPRConfig

    data: dict = {}
    if path is not None:
        data = json.loads(Path(path).read_text())
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a config file is a JSON object")
    data = _strip(data)
    unknown = set(data) - {"model", "loss", "train"}
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {sorted(unknown)}; sections are model, loss, train")
    model = _strip(data.get("model"))
    if "vaegan" in model:
        raise ValueError(f"{path}: model.vaegan is not set in a config file: it comes from --vaegan")
    names = {f.name for f in dataclasses.fields(LOPRConfig)} - {"vaegan"}
    bad = sorted(set(model) - names)
    if bad:
        raise ValueError(f"{path}: unknown model field(s) {bad}; fields are {sorted(names)}")
    LOPRConfig(**model)          # validate now (with the default VAE-GAN config)
    loss = R.config_from_dict(LOPRLossConfig, _strip(data.get("loss")))
    train = R.config_from_dict(LOPRTrainConfig, {**_strip(data.get("train")), **train_overrides})
    return model, loss, train


def _model_fields(cfg) -> dict:
    d = R.config_to_dict(cfg)
    d.pop("vaegan", None)
    return d


# --------------------------------------------------------------------------------------------------
# One optimisation step
# --------------------------------------------------------------------------------------------------

class LOPRTrainer:
    """Optimiser, schedules and one training step of a :class:`~lopr_models.models.lopr.LOPR`.

    Args:
        model: the LOPR model on its device (latent normalisation already set).
        train_cfg, loss_cfg: :class:`LOPRTrainConfig`, :class:`~lopr_models.objectives.lopr.LOPRLossConfig`.
        steps_per_epoch: for the KL schedule's warm-up epochs.
        noise_generator: source of the posterior samples (made from ``train_cfg.seed`` if omitted).
    """

    def __init__(self, model, train_cfg: LOPRTrainConfig, loss_cfg: LOPRLossConfig, steps_per_epoch: int,
                 noise_generator: torch.Generator | None = None):
        self.model, self.cfg, self.loss_cfg = model, train_cfg, loss_cfg
        self.device = model.device
        self.mp = MixedPrecision(self.device, train_cfg.amp)
        self.params = model.predictor_parameters()
        self.opt = torch.optim.AdamW(self.params, lr=train_cfg.lr, betas=train_cfg.betas,
                                     weight_decay=train_cfg.weight_decay)
        self.scaler = self.mp.make_scaler()
        self.kl = KLSchedule(loss_cfg, steps_per_epoch)
        if noise_generator is None:
            noise_generator = torch.Generator(device=self.device)
            noise_generator.manual_seed(train_cfg.seed + 1)
        self.noise = noise_generator

    def lr_at(self, step: int) -> float:
        c = self.cfg
        f = min(1.0, (step + 1) / c.warmup_steps) if c.warmup_steps > 0 else 1.0
        if c.lr_schedule == "cosine" and c.steps > c.warmup_steps:
            prog = min(1.0, max(0.0, (step - c.warmup_steps) / max(c.steps - c.warmup_steps, 1)))
            f *= c.min_lr_ratio + (1 - c.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * prog))
        return c.lr * f

    @torch.no_grad()
    def latents_of(self, batch: Mapping) -> torch.Tensor:
        """The batch's normalised latents ``(B, T, C, S, S)`` on the device (encoding the OGMs in
        ``online`` mode, sampling the stored posterior with ``sample_latents``)."""
        m = self.model
        if "latent" in batch:
            z = batch["latent"].to(self.device, torch.float32, non_blocking=True)
            if self.cfg.sample_latents:
                lv = batch["logvar"].to(self.device, torch.float32)
                eps = torch.randn(z.shape, generator=self.noise, device=self.device)
                z = z + torch.exp(0.5 * lv) * eps
        else:
            z = m.encode_observed(batch["ogm"].to(self.device, torch.float32))
        return m.normalize(z)

    def step(self, batch: Mapping, step: int) -> dict[str, float]:
        """One optimisation step at 0-based step ``step``; returns the logged values (floats)."""
        model = self.model
        model.train()
        lr = self.lr_at(step)
        for g in self.opt.param_groups:
            g["lr"] = lr
        beta = self.kl(step)
        z = self.latents_of(batch)
        loc = batch["location"].to(self.device, torch.float32)
        aug = batch["augmentation"].to(self.device, torch.float32)
        self.opt.zero_grad(set_to_none=True)
        with self.mp.autocast():
            out = model.forward_train(z, loc, aug, generator=self.noise,
                                      **model.training_conditioning(batch, self.cfg.seed, step))
        terms = lopr_loss(out, beta, self.loss_cfg, model.config.observed)
        if self.loss_cfg.decoded_weight > 0:
            if "ogm" not in batch:
                raise ValueError("loss.decoded_weight needs the windows' OGMs in the batch")
            frames = pick_decoded_frames(z.shape[0], out["pred"].shape[1], model.config.observed,
                                         self.loss_cfg.decoded_frames, self.noise, self.device)
            with self.mp.autocast():
                dec = decoded_bce(model.denormalize(out["pred"]), batch["ogm"].to(self.device), frames,
                                  model.vaegan.decode_logits)
            terms["decoded"] = dec
            terms["total"] = terms["total"] + self.loss_cfg.decoded_weight * dec
        norm = self.mp.step(terms["total"], self.opt, self.scaler, self.params, self.cfg.grad_clip)
        logs = {"lr": lr, "beta": beta}
        for k in ("total", "recon", "kl", "kl_raw", "kl_weighted", "decoded"):
            if k in terms:
                logs[k] = float(terms[k].detach())
        if norm is not None:
            logs["grad_norm"] = norm
        return logs

    def state_dict(self) -> dict:
        return {"optimizer": self.opt.state_dict(),
                "scaler": self.scaler.state_dict() if self.scaler is not None else None}

    def load_state_dict(self, state: Mapping) -> None:
        self.opt.load_state_dict(state["optimizer"])
        if self.scaler is not None and state.get("scaler") is not None:
            self.scaler.load_state_dict(state["scaler"])


CSV_FIELDS = ["step", "epoch", "lr", "beta", "total", "recon", "kl", "kl_raw", "kl_weighted", "decoded",
              "grad_norm", "sec"]
_PROGRESS_KEYS = ("total", "recon", "kl", "beta")


# --------------------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------------------

@torch.no_grad()
def check_latents_match(vaegan, ds, tol: float = 5e-3) -> None:
    """Re-encode the first and last frame of the dataset's first scene with ``vaegan`` and compare
    with the stored ``mu`` (relative to its scale); ``ValueError`` when they differ."""
    from ogmkit.store import SceneReader, open_store

    name = ds.scene_names[0]
    r = SceneReader(open_store(ds.store), name)
    idx = sorted({0, r.n_frames - 1})
    stored = ds.scene_latents(name)[idx]
    x = torch.from_numpy(np.stack([r.ogm(slice(i, i + 1))[0] for i in idx]))[:, None]
    dev = next(vaegan.parameters()).device
    mu = vaegan.encode(x.to(dev))[0].float().cpu().numpy()
    scale = max(float(np.abs(mu).max()), 1e-3)
    err = float(np.abs(mu - stored).max()) / scale
    if not err <= tol:
        raise ValueError(f"the latents in {ds.latents} were not written by this VAE-GAN (relative difference "
                         f"{err:.3g} on scene {name}); run `lopr encode` with it, or pass the VAE-GAN that "
                         "wrote them")


# --------------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------------

def _ensure_registered() -> None:
    from .models import lopr, vaegan  # noqa: F401  (register "lopr", "lopr_deterministic", "vaegan")


def train_lopr(data: str | os.PathLike, latents: str | os.PathLike | None, vaegan: str | os.PathLike | None,
               out: str | os.PathLike, config: str | os.PathLike | None = None, *,
               model_config: Mapping | None = None, loss_config: LOPRLossConfig | None = None,
               train_config: LOPRTrainConfig | None = None, device: str | torch.device = "auto",
               steps: int | None = None, resume: bool = True, split: str | None = None,
               scenes: Sequence[str] | None = None, progress: bool = True,
               log: Callable[[str], None] | None = None, stop_after: int | None = None) -> dict:
    """Train (or resume training) LOPR on the latents of ``data``.

    Args:
        data: the L-OGM store.
        latents: its latent store (``lopr encode``); may be None with ``train.augment="online"``.
        vaegan: the VAE-GAN checkpoint or run directory that wrote the latents (needed for a fresh
            run; ignored when resuming: the checkpoint embeds it).
        out: the run directory.
        config: a JSON config file (:func:`load_lopr_config`); or ``model_config`` (dict of LOPRConfig
            fields), ``loss_config``, ``train_config``. Neither: paper defaults.
        device, steps, resume, split, scenes, progress, log, stop_after: as for
            :func:`lopr_models.train.train_vaegan`.

    Returns:
        ``step``, ``checkpoint``, ``run_dir``, ``seconds``, ``sec_per_step`` (median), ``last`` (the
        last step's values), ``first`` (the first step's values of this session), ``model`` (name),
        ``parameters``.
    """
    _ensure_registered()
    from .latents import LatentWindowDataset, WindowSampler, collate, latent_stats
    from .models.lopr import LOPRConfig

    dev = resolve_device(device)
    run = RunDir(out)
    store = str(Path(data).resolve())
    lat_path = str(Path(latents).resolve()) if latents is not None else None

    def note(msg: str) -> None:
        run.note(msg)
        if log is not None:
            log(msg)
        elif progress:
            print(msg, file=sys.stderr, flush=True)

    given = None
    if config is not None or model_config is not None or loss_config is not None or train_config is not None:
        m_f, l_c, t_c = load_lopr_config(config)
        if model_config is not None:
            m_f = {**m_f, **dict(model_config)}
        given = (m_f, loss_config or l_c, train_config or t_c)

    ckpt = run.latest_checkpoint() if resume else None
    if not resume and run.has_state():
        note(f"--no-resume: clearing the previous run in {run.path}")
        run.reset()
    run.create()

    vaegan_model = None
    if ckpt is not None:
        state = R.load_training_state(ckpt, device="cpu")
        if state is None or state.get("kind") != "lopr":
            raise ValueError(f"{ckpt} has no LOPR training state; cannot resume (use --no-resume or another --out)")
        meta = R.read_checkpoint_config(ckpt)
        name = meta["model"]
        m_cfg = R.config_from_dict(LOPRConfig, meta["config"])
        l_cfg = R.config_from_dict(LOPRLossConfig, state["loss_config"])
        t_cfg = R.config_from_dict(LOPRTrainConfig, state["train_config"])
        if given is not None:
            g_m, g_l, g_t = given
            from .train import _diff
            diffs = _diff(_model_fields(m_cfg), _model_fields(LOPRConfig(**g_m, vaegan=m_cfg.vaegan)), "model.")
            diffs += _diff(R.config_to_dict(l_cfg), R.config_to_dict(g_l), "loss.")
            tc, tg = R.config_to_dict(t_cfg), R.config_to_dict(g_t)
            diffs += _diff({k: v for k, v in tc.items() if k not in _RESUME_MUTABLE},
                           {k: v for k, v in tg.items() if k not in _RESUME_MUTABLE}, "train.")
            if diffs:
                raise ConfigMismatch(f"{run.path} was trained with another configuration; to resume, give the "
                                     "same config (or none); otherwise use --no-resume or another --out. "
                                     "Differences (checkpoint -> given): " + "; ".join(diffs))
            t_cfg = dataclasses.replace(t_cfg, **{k: getattr(g_t, k) for k in _RESUME_MUTABLE})
        if state["data"]["store"] != store or state["data"]["latents"] != lat_path:
            note(f"warning: resuming with data {store} / {lat_path}, the run was trained on "
                 f"{state['data']['store']} / {state['data']['latents']}")
    else:
        state = None
        if vaegan is None:
            raise ValueError("a fresh LOPR run needs the VAE-GAN checkpoint (--vaegan)")
        from .encode import load_vaegan
        vaegan_model, vaegan_ckpt = load_vaegan(vaegan, device="cpu")
        m_f, l_cfg, t_cfg = given if given is not None else load_lopr_config(None)
        m_cfg = LOPRConfig(**m_f, vaegan=vaegan_model.config)
        name = "lopr" if m_cfg.stochastic else "lopr_deterministic"
        note(f"VAE-GAN {vaegan_ckpt} (latent {m_cfg.latent_shape}) embedded in the {name} model")
        if m_cfg.d_model < m_cfg.token_dim:
            note(f"warning: tokens of {m_cfg.token_dim} numbers are projected to d_model {m_cfg.d_model}: the "
                 f"residual head can change each token only within a {m_cfg.d_model}-dimensional subspace, "
                 "which cannot express a content-dependent shift of the map (use d_model >= token size, "
                 "fewer latent channels or a finer patch_grid; docs/lopr.md)")
    if steps is not None:
        t_cfg = dataclasses.replace(t_cfg, steps=int(steps))
    total = t_cfg.steps

    # ---- data
    ds = LatentWindowDataset(lat_path, store, split=split, scenes=scenes, observed=m_cfg.observed,
                             future=m_cfg.future, rate_hz=t_cfg.rate_hz, window_step=t_cfg.window_step,
                             augment=t_cfg.augment, seed=t_cfg.seed, logvar=t_cfg.sample_latents,
                             ogm=l_cfg.decoded_weight > 0, **m_cfg.data_flags)
    if ds.latent_shape is not None and tuple(ds.latent_shape) != tuple(m_cfg.latent_shape):
        raise ValueError(f"the latents are {tuple(ds.latent_shape)}, the model's VAE-GAN gives {m_cfg.latent_shape}")
    img = m_cfg.vaegan.image_size
    if tuple(ds.grid.shape) != (img, img):
        raise ValueError(f"the store's grids are {tuple(ds.grid.shape)}, the VAE-GAN takes {img} x {img}")
    sampler = WindowSampler(len(ds), t_cfg.batch_size, seed=t_cfg.seed)

    prev_det = torch.are_deterministic_algorithms_enabled()
    if t_cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        if ckpt is None:
            if lat_path is not None:
                check_latents_match(vaegan_model, ds)
            seed_everything(t_cfg.seed)
            model = R.create_model(name, config=m_cfg, device="cpu")
            model.load_vaegan_weights(vaegan_model)
            if model.load_camera_weights():           # fresh runs only: a checkpoint embeds the backbone
                note(f"DINOv2 weights loaded from {m_cfg.conditioning.camera_weights}")
            if t_cfg.init_conditioning:
                n = model.load_conditioning_weights(t_cfg.init_conditioning)
                note(f"conditioning encoder initialised from {t_cfg.init_conditioning} ({n} tensors)")
            if t_cfg.init_weights:
                _init_from(model, m_cfg, t_cfg.init_weights)
                note(f"weights and latent normalisation initialised from {t_cfg.init_weights}")
            elif t_cfg.normalize_latents:
                if lat_path is not None:
                    shift, scale = latent_stats(ds)
                else:
                    shift, scale = _online_stats(model, ds)
                model.set_latent_stats(shift, scale)
                note(f"latent normalisation: mean |shift| {float(shift.abs().mean()):.4g}, mean scale "
                     f"{float(scale.mean()):.4g} over {len(ds.scene_names)} scenes")
            model = model.to(dev).train()
            del vaegan_model
        else:
            model = R.load_checkpoint(ckpt, device=dev).train()
        if t_cfg.freeze_conditioning:
            if model.conditioning is None:
                raise ValueError("train.freeze_conditioning: the model has no conditioning")
            for p in model.conditioning.parameters():
                p.requires_grad_(False)
        trainer = LOPRTrainer(model, t_cfg, l_cfg, sampler.steps_per_epoch)
        gens = {"noise": trainer.noise}
        step = 0
        if state is not None:
            trainer.load_state_dict(state)
            restore_rng_state(state["rng"], gens)
            sampler.load_state_dict(state["data"]["sampler"])
            step = int(state["step"])
            note(f"resumed from {ckpt} at step {step}")

        counts = model.parameter_counts()
        info = run.read_run_info() or {}
        sessions = list(info.get("sessions", [])) + [{"started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                                      "from_step": step, "device": str(dev),
                                                      "torch": torch.__version__}]
        run.write_run_info({
            "model": name, "model_config": R.config_to_dict(m_cfg), "loss_config": R.config_to_dict(l_cfg),
            "train_config": R.config_to_dict(t_cfg),
            "data": {"store": store, "latents": lat_path, "split": split,
                     "scenes": list(scenes) if scenes else None, "windows": len(ds),
                     "steps_per_epoch": sampler.steps_per_epoch},
            "parameters": counts, "sessions": sessions,
        })
        logger = CSVLogger(run.log_csv, CSV_FIELDS, resume_step=step if state is not None else None)
        bar = Progress(total, start=step, every=t_cfg.log_every, enabled=progress)

        def save(step_now: int) -> Path:
            ts = {
                "kind": "lopr", "version": 1, "step": step_now, **trainer.state_dict(),
                "rng": capture_rng_state(gens),
                "data": {"store": store, "latents": lat_path, "split": split,
                         "scenes": list(scenes) if scenes else None, "sampler": sampler.state_dict()},
                "train_config": R.config_to_dict(t_cfg), "loss_config": R.config_to_dict(l_cfg),
            }
            path = R.save_checkpoint(model, run.checkpoint_path(step_now), training_state=ts)
            run.mark_latest(path)
            run.prune(t_cfg.keep_checkpoints)
            logger.flush()
            return path

        def next_batch(_step: int):
            picks = sampler.next_batch()
            return picks[0][1], collate([ds.get(i, epoch=e) for i, e in picks])

        loop = run_loop(step, total, next_batch, trainer.step, save, logger, bar, dev, note,
                        checkpoint_every=t_cfg.checkpoint_every, image_every=t_cfg.image_every,
                        write_images=lambda n, _b: _write_images(model, ds, run.images / f"step_{n:08d}.png",
                                                                 t_cfg.seed),
                        progress_keys=_PROGRESS_KEYS, stop_after=stop_after, last_checkpoint=ckpt)
        return {"step": loop.step, "checkpoint": str(loop.checkpoint), "run_dir": str(run.path),
                "seconds": loop.seconds, "sec_per_step": loop.sec_per_step, "last": loop.last,
                "first": loop.first, "model": name, "parameters": counts}
    finally:
        torch.use_deterministic_algorithms(prev_det)


def _init_from(model, m_cfg, source: str) -> None:
    """Copy every weight and buffer of the LOPR checkpoint ``source`` into ``model`` (same config)."""
    from .train import _diff

    meta = R.read_checkpoint_config(source)
    if meta.get("model") not in ("lopr", "lopr_deterministic"):
        raise ValueError(f"train.init_weights: {source} is a {meta.get('model')!r} checkpoint, not LOPR")
    diffs = _diff(meta["config"], R.config_to_dict(m_cfg), "model.")
    if diffs:
        raise ValueError(f"train.init_weights: {source} has another model configuration: " + "; ".join(diffs))
    src = R.load_checkpoint(source, device="cpu")
    model.load_state_dict(src.state_dict(), strict=True)


@torch.no_grad()
def _online_stats(model, ds, max_windows: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """Latent statistics from encoding (identity-augmented) windows when there is no latent store."""
    idx = np.unique(np.linspace(0, len(ds) - 1, min(max_windows, len(ds))).round().astype(int))
    zs = [model.encode_observed(ds.get(int(i), augmentation=0, ogm=True)["ogm"][None]) for i in idx]
    z = torch.cat(zs, 1)[0].double()                    # (frames, C, S, S)
    mean = z.mean(dim=(0, 2, 3))
    std = z.std(dim=(0, 2, 3)).clamp_min(1e-6)
    return mean.float(), std.float()


@torch.no_grad()
def _write_images(model, ds, path: Path, seed: int, samples: int = 2) -> None:
    """Truth (observed frames, then the future) and ``samples`` forecasts of the first window."""
    was = model.training
    model.eval()
    try:
        item = ds.get(0, augmentation=0, ogm=True)
        ogm = item["ogm"]
        t_o, t_f = ds.observed, ds.future
        g = torch.Generator(device=model.device).manual_seed(seed)
        pred = model.predict(ogm[None, :t_o].to(model.device), t_f, samples,
                             conditioning={"location": item["location"][None].to(model.device)},
                             generator=g)[0].float().cpu().numpy()
    finally:
        model.train(was)
    obs = np.concatenate([ogm[:t_o].numpy(), np.full((max(t_f - t_o, 0),) + ogm.shape[1:], 0.5, np.float32)])[:t_f]
    rows = [obs, ogm[t_o:].numpy()] + [pred[k] for k in range(pred.shape[0])]
    labels = ["observed", "truth"] + [f"sample {k + 1}" for k in range(pred.shape[0])]
    save_image_grid(path, rows, labels=labels)
