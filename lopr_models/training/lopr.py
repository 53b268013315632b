"""Training LOPR (``lopr train lopr``): the transformer predictor on the latents of a frozen VAE-GAN,
as a family plug-in of the engine.

    summary = train_lopr("data.zarr", "LATENTS.zarr", "runs/vaegan", "runs/lopr", "configs/lopr_tiny.json")

Inputs: the L-OGM store (window index, locations, ground truth for the image grids), the latent
store ``lopr encode`` wrote from it, and the VAE-GAN (a checkpoint, a run directory or a registered
name) that wrote those latents. A fresh run checks that the latents are that VAE-GAN's (it
re-encodes two frames and compares), copies the VAE-GAN's encoder and decoder into the LOPR model
(so a LOPR checkpoint alone rebuilds the whole OGM -> OGM predictor), and sets the model's
per-channel latent normalisation from the training scenes' latents.

A config file is a JSON object with sections ``"model"`` (fields of
:class:`~lopr_models.models.lopr.LOPRConfig` but ``vaegan``, which comes from the VAE-GAN;
``"stochastic": false`` trains ``lopr_deterministic``), ``"loss"``
(:class:`~lopr_models.objectives.lopr.LOPRLossConfig`) and ``"train"`` (:class:`LOPRTrainConfig`);
keys starting with ``_`` are comments.

Resume is exact: the window order is a function of (seed, epoch) and the step, augmentation codes of
(seed, epoch, window), modality dropout of (seed, step); the posterior noise generator and torch's
global RNG (dropout) are checkpointed.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from ..checkpoint import checkpoint_model_config, load_checkpoint
from ..models.base import use_grid
from ..objectives.lopr import KLSchedule, LOPRLossConfig, decoded_bce, lopr_loss, pick_decoded_frames
from ..registry import ConfigError, check_config, config_from_dict, config_to_dict
from .config import (RESUME_MUTABLE, ConfigMismatch, EngineConfig, apply_overrides, config_diff, read_config_file,
                     resume_diff, section, state_config)
from .config import train_config as build_train_config
from .engine import OptimizerSpec, Phase, Trainer, TrainTask
from .rng import seed_everything
from .vaegan import _checkpoint_config, _overrides, _rank_seed, _write_run_info

__all__ = ["LOPRTrainConfig", "load_lopr_config", "LOPRTask", "train_lopr", "check_latents_match"]


@dataclass(frozen=True)
class LOPRTrainConfig(EngineConfig):
    """The ``"train"`` section of a LOPR config: :class:`~lopr_models.training.config.EngineConfig`
    plus the fields below (and LOPR's defaults)."""

    steps: int = 200_000
    warmup_steps: int = 1000
    grad_clip: float = 1.0
    image_every: int = 1000
    #: none | reverse (time reversal, exact on stored latents) | online (all grid symmetries on the
    #: OGMs, encoded on the fly by the VAE-GAN: slow at paper size)
    augment: str = "reverse"
    rate_hz: float = 10.0          #: window frame rate (stride 2 on 20 Hz nuScenes stores)
    window_step: int | None = None  #: store frames between window starts (default: the stride)
    #: train on z ~ N(mu, exp(logvar)) instead of mu (the stored posterior; not in "online" mode).
    sample_latents: bool = False
    #: per-channel normalisation of the latents from the training scenes (else identity).
    normalize_latents: bool = True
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
        super().__post_init__()
        from ..data.latents import AUGMENT_MODES

        if self.augment not in AUGMENT_MODES:
            raise ValueError(f"augment must be one of {AUGMENT_MODES}, got {self.augment!r}")
        if self.sample_latents and self.augment == "online":
            raise ValueError("sample_latents needs stored latents (augment 'none' or 'reverse')")


def load_lopr_config(path: str | os.PathLike | None = None, *, vaegan=None, **train_overrides: Any
                     ) -> tuple[dict, LOPRLossConfig, LOPRTrainConfig]:
    """Read a LOPR config file (module docstring); ``None`` gives the defaults (paper size).

    Returns ``(model_fields, LOPRLossConfig, LOPRTrainConfig)``; ``model_fields`` is a dict of
    :class:`~lopr_models.models.lopr.LOPRConfig` fields, checked with ``vaegan`` (a VAEGANConfig;
    default: the registry's) and completed later with the VAE-GAN's config. ``train_overrides`` replace
    train fields (named ``--set KEY`` in errors). Raises :class:`~lopr_models.training.config.ConfigError`
    naming the file and the key (``FileNotFoundError`` when the file does not exist).
    """
    from ..models.lopr import LOPRConfig

    src = str(path) if path is not None else "the default config"
    data = read_config_file(path, ("model", "loss", "train"))
    model = section(data, "model", src)
    if "vaegan" in model:
        raise ConfigError(f"{src}: model.vaegan is not set in a config file: it comes from --vaegan", src)
    fields = check_config(LOPRConfig, model, source=src, path="model", comments=True)
    lopr_config(fields, vaegan, src)
    loss = config_from_dict(LOPRLossConfig, section(data, "loss", src), source=src, path="loss", comments=True)
    train = build_train_config(LOPRTrainConfig, section(data, "train", src), train_overrides, src)
    return fields, loss, train


def lopr_config(fields: Mapping[str, Any], vaegan, source: str):
    """``LOPRConfig(**fields, vaegan=vaegan)`` (``vaegan`` None: the default), a refused value named
    with its key and ``source``."""
    from ..models.lopr import LOPRConfig

    extra = {"vaegan": vaegan} if vaegan is not None else {}
    return config_from_dict(LOPRConfig, {**fields, **extra}, source=source, path="model", nested=False,
                            fixed=("vaegan",))


def _model_fields(cfg) -> dict:
    d = config_to_dict(cfg)
    d.pop("vaegan", None)
    return d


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


class LOPRTask(TrainTask):
    """The LOPR family (module docstring): one phase, the negative ELBO (plus the optional decoded term)."""

    kind = "lopr"
    csv_fields = ("beta", "total", "recon", "kl", "kl_raw", "kl_weighted", "decoded", "grad_norm")
    progress_keys = ("total", "recon", "kl", "beta")

    def __init__(self, model, config: LOPRTrainConfig, loss_config: LOPRLossConfig, dataset, rank: int = 0):
        from ..data.samplers import permutation_order

        self.model, self.config, self.loss_config, self.dataset = model, config, loss_config, dataset
        self._order = permutation_order(len(dataset), config.seed)
        self.kl = KLSchedule(loss_config, int(np.ceil(len(dataset) / config.batch_size)))
        self.noise = torch.Generator(device=model.device)
        self.noise.manual_seed(config.seed + 1 if rank == 0 else _rank_seed(config.seed, rank, 1))
        self._beta = 0.0

    def __len__(self) -> int:
        return len(self.dataset)

    def epoch_order(self, epoch: int) -> np.ndarray:
        return self._order(epoch)

    def fetcher(self):
        from ..data.latents import WindowBatches

        return WindowBatches(self.dataset)

    def to_device(self, batch: dict, step: int, micro: int, positions: np.ndarray) -> dict:
        return batch            # tensors move inside the loss (their dtypes differ per key)

    def optimizers(self) -> dict[str, OptimizerSpec]:
        return {"predictor": OptimizerSpec(self.model.predictor_parameters(), self.config.lr, clip=self.config.grad_clip)}

    def begin_step(self, step: int) -> dict[str, float]:
        self._beta = self.kl(step)
        return {"beta": self._beta}

    def phases(self, step: int) -> list[Phase]:
        return [Phase("", "predictor", lambda batch, ctx: self._loss(batch, step))]

    @torch.no_grad()
    def _latents(self, batch: Mapping) -> torch.Tensor:
        """The batch's normalised latents ``(B, T, C, S, S)`` on the device (encoding the OGMs in
        ``online`` mode, sampling the stored posterior with ``sample_latents``)."""
        m, dev = self.model, self.model.device
        if "latent" in batch:
            z = batch["latent"].to(dev, torch.float32, non_blocking=True)
            if self.config.sample_latents:
                lv = batch["logvar"].to(dev, torch.float32)
                eps = torch.randn(z.shape, generator=self.noise, device=dev)
                z = z + torch.exp(0.5 * lv) * eps
        else:
            z = m.encode_observed(self._window_frames(batch))
        return m.normalize(z)

    def _window_frames(self, batch: Mapping) -> torch.Tensor:
        """The batch's OGMs ``(B, T, H, W)`` on the device, moved into each window's last observed ego
        frame (with the true poses of all its frames) when the model forecasts there (``ego_frame``)."""
        m = self.model
        ogm = batch["ogm"].to(m.device, torch.float32)
        if m.config.ego_frame != "none":
            ogm = m.to_ego_frame(ogm, batch["pose"].to(m.device))
        return ogm

    def _loss(self, batch: Mapping, step: int) -> dict:
        model, dev, lc = self.model, self.model.device, self.loss_config
        z = self._latents(batch)
        loc = batch["location"].to(dev, torch.float32)
        aug = batch["augmentation"].to(dev, torch.float32)
        out = model.forward_train(z, loc, aug, generator=self.noise,
                                  **model.training_conditioning(batch, self.config.seed, step))
        terms = lopr_loss(out, self._beta, lc, model.config.observed)
        if lc.decoded_weight > 0:
            if "ogm" not in batch:
                raise ValueError("loss.decoded_weight needs the windows' OGMs in the batch")
            frames = pick_decoded_frames(z.shape[0], out["pred"].shape[1], model.config.observed,
                                         lc.decoded_frames, self.noise, dev)
            dec = decoded_bce(model.denormalize(out["pred"]), self._window_frames(batch), frames, model.vaegan.decode_logits)
            terms["decoded"] = dec
            terms["total"] = terms["total"] + lc.decoded_weight * dec
        logs = {k: terms[k] for k in ("total", "recon", "kl", "kl_raw", "kl_weighted", "decoded") if k in terms}
        return {"loss": terms["total"], **logs}

    def generators(self) -> dict[str, torch.Generator]:
        return {"noise": self.noise}

    def state_dict(self) -> dict:
        return {"loss_config": config_to_dict(self.loss_config)}

    @torch.no_grad()
    def write_images(self, step: int, batch) -> tuple:
        """Truth (observed frames, then the future) and two forecasts of the first window."""
        model, ds, samples = self.model, self.dataset, 2
        was = model.training
        model.eval()
        try:
            item = ds.get(0, augmentation=0, ogm=True)
            ogm = item["ogm"]
            t_o, t_f = ds.observed, ds.future
            g = torch.Generator(device=model.device).manual_seed(self.config.seed)
            cond = {k: item[k][None].to(model.device) for k in ("location", "pose") if k in item}
            pred = model.predict(ogm[None, :t_o].to(model.device), t_f, samples, conditioning=cond,
                                 generator=g)[0].float().cpu().numpy()
        finally:
            model.train(was)
        obs = np.concatenate([ogm[:t_o].numpy(), np.full((max(t_f - t_o, 0),) + ogm.shape[1:], 0.5, np.float32)])[:t_f]
        rows = [obs, ogm[t_o:].numpy()] + [pred[k] for k in range(pred.shape[0])]
        return rows, ["observed", "truth"] + [f"sample {k + 1}" for k in range(pred.shape[0])]


def _init_from(model, m_cfg, source: str) -> None:
    """Copy every weight and buffer of the LOPR checkpoint ``source`` into ``model`` (same config)."""
    from ..models.lopr import LOPR

    entry, cfg = checkpoint_model_config(source)
    if not issubclass(entry.model_cls, LOPR):
        raise ValueError(f"train.init_weights: {source} is a {entry.name!r} checkpoint, not LOPR")
    diffs = config_diff(config_to_dict(cfg), config_to_dict(m_cfg), "model.")
    if diffs:
        raise ValueError(f"train.init_weights: {source} has another model configuration: " + "; ".join(diffs))
    model.load_state_dict(load_checkpoint(source, device="cpu", weights="raw").state_dict(), strict=True)


@torch.no_grad()
def _online_stats(model, ds, max_windows: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """Latent statistics from encoding (identity-augmented) windows when there is no latent store."""
    idx = np.unique(np.linspace(0, len(ds) - 1, min(max_windows, len(ds))).round().astype(int))
    def frames(item):
        ogm = item["ogm"][None].to(model.device, torch.float32)
        return model.to_ego_frame(ogm, item["pose"][None].to(model.device)) if model.config.ego_frame != "none" else ogm

    zs = [model.encode_observed(frames(ds.get(int(i), augmentation=0, ogm=True))) for i in idx]
    z = torch.cat(zs, 1)[0].double()                    # (frames, C, S, S)
    return z.mean(dim=(0, 2, 3)).float(), z.std(dim=(0, 2, 3)).clamp_min(1e-6).float()


def _load_vaegan(spec):
    """The VAE-GAN as ``lopr encode`` loads it (EMA weights when the checkpoint has them)."""
    from ..encode import load_vaegan

    return load_vaegan(spec, device="cpu")


def _given_configs(config, model_config, loss_config, train_config, overrides: dict, named: dict, vaegan_cfg):
    """``(model_fields, loss, train)`` the caller gives (file / objects), or None; every config and
    ``--set`` error is raised here, before the run directory is touched."""
    given = None
    if config is not None or model_config is not None or loss_config is not None or train_config is not None:
        m_f, l_c, t_c = load_lopr_config(config, vaegan=vaegan_cfg)
        from ..models.lopr import LOPRConfig

        extra = check_config(LOPRConfig, dict(model_config or {}), source="model_config", path="model")
        if extra:
            m_f = {**m_f, **extra}
            lopr_config(m_f, vaegan_cfg, str(config or "model_config"))
        given = (m_f, loss_config or l_c, train_config or t_c)
    apply_overrides(given[2] if given is not None else load_lopr_config(None)[2], overrides, named)
    return given


def _resolve_configs(trainer: Trainer, ckpt, state, given, source: str):
    from ..models.lopr import LOPRConfig

    if state is None:
        return given if given is not None else load_lopr_config(None)
    m_cfg = _checkpoint_config(ckpt, LOPRConfig)
    l_cfg = state_config(LOPRLossConfig, state, "task.loss_config", ckpt)
    t_cfg = state_config(LOPRTrainConfig, state, "train_config", ckpt)
    if given is not None:
        g_m, g_l, g_t = given
        diffs = config_diff(_model_fields(m_cfg), _model_fields(lopr_config(g_m, m_cfg.vaegan, source)), "model.")
        diffs += config_diff(config_to_dict(l_cfg), config_to_dict(g_l), "loss.") + resume_diff(t_cfg, g_t)
        if diffs:
            raise ConfigMismatch(f"{trainer.run.path} was trained with another configuration; to resume, give the "
                                 "same config (or none); otherwise use --no-resume or another --out. "
                                 "Differences (checkpoint -> given): " + "; ".join(diffs))
        t_cfg = dataclasses.replace(t_cfg, **{k: getattr(g_t, k) for k in RESUME_MUTABLE if hasattr(g_t, k)})
    return m_cfg, l_cfg, t_cfg


def _fresh_model(trainer: Trainer, m_cfg, t_cfg, vaegan_model, ds, lat_path):
    """A new LOPR with the VAE-GAN's weights, the optional initialisations and the latent normalisation."""
    from ..data.latents import latent_stats
    from ..models import create_model

    name = "lopr" if m_cfg.stochastic else "lopr_deterministic"
    if lat_path is not None:
        check_latents_match(vaegan_model, ds)
    seed_everything(t_cfg.seed)
    model = create_model(name, config=m_cfg, device="cpu")
    model.load_vaegan_weights(vaegan_model)
    if model.load_camera_weights():           # fresh runs only: a checkpoint embeds the backbone
        trainer.note(f"DINOv2 weights loaded from {m_cfg.conditioning.camera_weights}")
    if t_cfg.init_conditioning:
        n = model.load_conditioning_weights(load_checkpoint(t_cfg.init_conditioning, weights="raw"))
        trainer.note(f"conditioning encoder initialised from {t_cfg.init_conditioning} ({n} tensors)")
    if t_cfg.init_weights:
        _init_from(model, m_cfg, t_cfg.init_weights)
        trainer.note(f"weights and latent normalisation initialised from {t_cfg.init_weights}")
    elif t_cfg.normalize_latents:
        shift, scale = latent_stats(ds) if lat_path is not None else _online_stats(model, ds)
        model.set_latent_stats(shift, scale)
        trainer.note(f"latent normalisation: mean |shift| {float(shift.abs().mean()):.4g}, mean scale "
                     f"{float(scale.mean()):.4g} over {len(ds.scene_names)} scenes")
    return model.to(trainer.device).train()


def _complete_config(trainer: Trainer, fields: dict, vaegan_model, where: str, source: str):
    """The LOPRConfig of a fresh run: the config's fields plus the VAE-GAN's (with a warning when the
    residual head is rank-limited)."""
    m_cfg = lopr_config(fields, vaegan_model.config, source)
    name = "lopr" if m_cfg.stochastic else "lopr_deterministic"
    trainer.note(f"VAE-GAN {where} (latent {m_cfg.latent_shape}) embedded in the {name} model")
    if m_cfg.d_model < m_cfg.token_dim:
        trainer.note(f"warning: tokens of {m_cfg.token_dim} numbers are projected to d_model {m_cfg.d_model}: "
                     f"the residual head can change each token only within a {m_cfg.d_model}-dimensional "
                     "subspace, which cannot express a content-dependent shift of the map (use d_model >= "
                     "token size, fewer latent channels or a finer patch_grid; docs/lopr.md)")
    return m_cfg


def _dataset(m_cfg, l_cfg, t_cfg, store: str, lat_path: str | None, split, scenes):
    """The training windows, checked against the model's latent and grid shapes."""
    from ..data.latents import LatentWindowDataset

    if m_cfg.ego_frame != "none" and t_cfg.augment != "online":
        raise ValueError(f"model.ego_frame={m_cfg.ego_frame!r} trains on windows moved into their last observed ego "
                         "frame, which stored latents (of ego-centric frames) cannot give: set train.augment='online'")
    ds = LatentWindowDataset(lat_path, store, split=split, scenes=scenes, observed=m_cfg.observed,
                             future=m_cfg.future, rate_hz=t_cfg.rate_hz, window_step=t_cfg.window_step,
                             augment=t_cfg.augment, seed=t_cfg.seed, logvar=t_cfg.sample_latents,
                             ogm=l_cfg.decoded_weight > 0, **m_cfg.data_flags)
    if ds.latent_shape is not None and tuple(ds.latent_shape) != tuple(m_cfg.latent_shape):
        raise ValueError(f"the latents are {tuple(ds.latent_shape)}, the model's VAE-GAN gives {m_cfg.latent_shape}")
    img = m_cfg.vaegan.image_size
    if tuple(ds.grid.shape) != (img, img):
        raise ValueError(f"the store's grids are {tuple(ds.grid.shape)}, the VAE-GAN takes {img} x {img}")
    return ds


def train_lopr(data: str | os.PathLike, latents: str | os.PathLike | None, vaegan: str | os.PathLike | None,
               out: str | os.PathLike, config: str | os.PathLike | None = None, *,
               model_config: Mapping | None = None, loss_config: LOPRLossConfig | None = None,
               train_config: LOPRTrainConfig | None = None, device: str | torch.device = "auto",
               steps: int | None = None, resume: bool = True, split: str | None = None,
               scenes: Sequence[str] | None = None, progress: bool = True,
               log: Callable[[str], None] | None = None, stop_after: int | None = None,
               train_overrides: Mapping[str, Any] | None = None) -> dict:
    """Train (or resume training) LOPR on the latents of ``data``.

    Args:
        data: the L-OGM store.
        latents: its latent store (``lopr encode``); may be None with ``train.augment="online"``.
        vaegan: the VAE-GAN (checkpoint, run directory or registered name) that wrote the latents
            (needed for a fresh run; ignored when resuming: the checkpoint embeds it).
        out: the run directory.
        config: a JSON config file (:func:`load_lopr_config`); or ``model_config`` (dict of LOPRConfig
            fields, merged over the file's), ``loss_config``, ``train_config``. Neither: paper defaults.
        device, steps, resume, split, scenes, progress, log, stop_after, train_overrides: as for
            :func:`lopr_models.training.vaegan.train_vaegan`.

    Returns:
        ``step``, ``checkpoint``, ``run_dir``, ``seconds``, ``sec_per_step`` (median),
        ``data_wait_fraction``, ``first`` / ``last`` (logged values of this session), ``model`` (name),
        ``parameters``.
    """
    from .device import resolve_device

    trainer = Trainer(out, resolve_device(device), progress=progress, log=log)
    try:
        store = str(Path(data).resolve())
        lat_path = str(Path(latents).resolve()) if latents is not None else None
        overrides, named = _overrides(train_overrides, steps)
        vaegan_model = where = None
        if not resume or trainer.run.latest_checkpoint() is None:     # a fresh run, most likely: check --vaegan now
            if vaegan is None:
                raise ValueError("a fresh LOPR run needs the VAE-GAN checkpoint (--vaegan)")
            vaegan_model, where = _load_vaegan(vaegan)
        source = str(config if config is not None else "model_config" if model_config else "the default config")
        given = _given_configs(config, model_config, loss_config, train_config, overrides, named,
                               vaegan_model.config if vaegan_model is not None else None)
        ckpt = trainer.prepare(resume)             # takes the run directory's lock; writes nothing yet
        state = trainer.load_state(ckpt, "lopr")
        if state is None and vaegan_model is None:     # the run directory changed meanwhile
            if vaegan is None:
                raise ValueError("a fresh LOPR run needs the VAE-GAN checkpoint (--vaegan)")
            vaegan_model, where = _load_vaegan(vaegan)
        m_cfg, l_cfg, t_cfg = _resolve_configs(trainer, ckpt, state, given, source)
        if state is None:
            m_cfg = _complete_config(trainer, m_cfg, vaegan_model, where, source)
        t_cfg = apply_overrides(t_cfg, overrides, named)
        if state is not None and (state["data"].get("store"), state["data"].get("latents")) != (store, lat_path):
            trainer.note(f"warning: resuming with data {store} / {lat_path}, the run was trained on "
                         f"{state['data'].get('store')} / {state['data'].get('latents')}")
        ds = _dataset(m_cfg, l_cfg, t_cfg, store, lat_path, split, scenes)
        model = use_grid(_build_model(trainer, ckpt, state, m_cfg, t_cfg, vaegan_model, ds, lat_path), ds.grid)
        del vaegan_model
        if trainer.dist.rank > 0:
            torch.manual_seed(_rank_seed(t_cfg.seed, trainer.dist.rank, 0))
        task = LOPRTask(model, t_cfg, l_cfg, ds, rank=trainer.dist.rank)
        task.data_info = {"store": store, "latents": lat_path, "split": split,
                          "scenes": list(scenes) if scenes else None, "windows": len(ds)}
        if state is not None:
            trainer.note(f"resumed from {ckpt} at step {int(state['step'])}")
        counts = model.parameter_counts()
        trainer.begin_writing(resume)              # every input is checked: the first write
        if trainer.dist.is_main:
            _write_run_info(trainer, model.registry_name, m_cfg, t_cfg, task.data_info, state,
                            {"loss_config": config_to_dict(l_cfg), "parameters": counts})
        res = trainer.fit(task, state, last_checkpoint=ckpt, stop_after=stop_after)
        return {"step": res.step, "checkpoint": str(res.checkpoint), "run_dir": str(res.run_dir),
                "seconds": res.seconds, "sec_per_step": res.sec_per_step,
                "data_wait_fraction": res.data_wait_fraction, "last": res.last, "first": res.first,
                "model": model.registry_name, "parameters": counts, "world_size": trainer.dist.world_size}
    finally:
        trainer.close()


def _build_model(trainer: Trainer, ckpt, state, m_cfg, t_cfg, vaegan_model, ds, lat_path):
    """The model to train: a fresh one (:func:`_fresh_model`) or the checkpoint's, conditioning frozen on request."""
    prev_det = torch.are_deterministic_algorithms_enabled()
    if t_cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        if state is None:
            model = _fresh_model(trainer, m_cfg, t_cfg, vaegan_model, ds, lat_path)
        else:
            model = load_checkpoint(ckpt, device=trainer.device, weights="raw").train()
    finally:
        torch.use_deterministic_algorithms(prev_det)
    if t_cfg.freeze_conditioning:
        if model.conditioning is None:
            raise ValueError("train.freeze_conditioning: the model has no conditioning")
        for p in model.conditioning.parameters():
            p.requires_grad_(False)
    return model
