"""Training the VAE-GAN (``lopr train vaegan``): the family plug-in of the engine.

    summary = train_vaegan("data.zarr", "runs/vaegan", "configs/vaegan_tiny.json", device="cpu")

A config file is a JSON object with optional sections ``"model"`` (fields of
:class:`~lopr_models.models.vaegan.VAEGANConfig`), ``"loss"`` (fields of
:class:`~lopr_models.models.vaegan.VAEGANLossConfig`, also accepted as ``model.loss``), ``"variant"``
(a Table 1 name: ``recon``, ``recon_kl``, ``recon_adv``, ``recon_kl_adv``; sets ``use_kl`` /
``use_adversarial``) and ``"train"`` (fields of :class:`VAEGANTrainConfig`). A key starting with ``_``
is a comment.

A step: the encoder/decoder phase (discriminator frozen), then, when the adversarial term is active,
the discriminator phase on the detached reconstruction and, every ``r1_every`` steps, the lazy R1
phase. Frames are augmented in the training process with draws made for the whole global batch, so
the samples and transforms of a step do not depend on the number of ranks.
"""
from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from ..checkpoint import checkpoint_model_config, load_checkpoint
from ..registry import ConfigError, check_config, config_from_dict, config_to_dict
from .config import (RESUME_MUTABLE, ConfigMismatch, EngineConfig, apply_overrides, config_diff, read_config_file,
                     resume_diff, section, state_config)
from .config import train_config as build_train_config
from .engine import OptimizerSpec, Phase, Trainer, TrainTask
from .rng import seed_everything

__all__ = ["VAEGANTrainConfig", "load_vaegan_config", "VAEGANTask", "train_vaegan"]


@dataclass(frozen=True)
class VAEGANTrainConfig(EngineConfig):
    """The ``"train"`` section of a VAE-GAN config: :class:`~lopr_models.training.config.EngineConfig`
    plus the fields below (and the VAE-GAN's defaults)."""

    steps: int = 100_000
    lr: float = 4e-4           #: AdamW learning rate of the encoder + decoder
    d_lr: float = 4e-4         #: AdamW learning rate of the discriminator
    betas: tuple[float, float] = (0.5, 0.99)
    augment: str = "mirror_rot90"   #: none | mirror | rot90 | mirror_rot90 (see lopr_models.data.frames)
    frame_stride: int = 1      #: train on every n-th store frame
    group_chunks: int = 8      #: time chunks shuffled together (see lopr_models.data.frames)
    num_images: int = 8        #: frames in the reconstruction grid

    def __post_init__(self):
        super().__post_init__()
        from ..data.frames import AUGMENT_MODES

        if self.augment not in AUGMENT_MODES:
            raise ValueError(f"augment must be one of {AUGMENT_MODES}, got {self.augment!r}")
        if self.d_lr <= 0:
            raise ValueError("d_lr must be > 0")


def load_vaegan_config(path: str | os.PathLike | None = None, **train_overrides: Any):
    """Read a VAE-GAN config file (module docstring); ``None`` gives the defaults (paper size).
    Returns ``(VAEGANConfig, VAEGANTrainConfig)``; ``train_overrides`` replace train fields (named
    ``--set KEY`` in errors). Raises :class:`~lopr_models.training.config.ConfigError` naming the file
    and the key (``FileNotFoundError`` when the file does not exist)."""
    from ..models.vaegan import VAEGANConfig, VAEGANLossConfig

    src = str(path) if path is not None else "the default config"
    data = read_config_file(path, ("model", "loss", "train", "variant"))
    model = section(data, "model", src)
    m_loss, loss = section(model, "loss", src, "model.loss"), section(data, "loss", src)
    model.pop("loss", None)
    variant = data.get("variant", loss.pop("variant", m_loss.pop("variant", None)))
    loss = {**check_config(VAEGANLossConfig, m_loss, source=src, path="model.loss", comments=True),
            **check_config(VAEGANLossConfig, loss, source=src, path="loss", comments=True)}
    if m_loss:
        config_from_dict(VAEGANLossConfig, m_loss, source=src, path="model.loss", comments=True)  # its own keys named
    if variant is not None:
        _apply_variant(variant, loss, src)
    loss_cfg = config_from_dict(VAEGANLossConfig, loss, source=src, path="loss")
    model_cfg = config_from_dict(VAEGANConfig, {**model, "loss": loss_cfg}, source=src, path="model", comments=True,
                                 fixed=("loss",))
    return model_cfg, build_train_config(VAEGANTrainConfig, section(data, "train", src), train_overrides, src)


def _apply_variant(variant: Any, loss: dict, src: str) -> None:
    """Set ``use_kl`` / ``use_adversarial`` of the loss section from a Table 1 variant name."""
    import difflib

    from ..models.vaegan import VARIANTS

    if not isinstance(variant, str) or variant not in VARIANTS:
        close = difflib.get_close_matches(str(variant), VARIANTS, 1)
        raise ConfigError(f"{src}: variant must be one of {', '.join(VARIANTS)}, got {variant!r}"
                          + (f" (did you mean '{close[0]}'?)" if close else ""), src)
    kl, adv = VARIANTS[variant]
    for k, v in (("use_kl", kl), ("use_adversarial", adv)):
        if k in loss and loss[k] != v:
            raise ConfigError(f"{src}: variant {variant!r} sets {k}={v}, but the loss section says {loss[k]}", src)
        loss[k] = v


def _rank_seed(seed: int, rank: int, stream: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(rank), int(stream)]).generate_state(1)[0])


class VAEGANTask(TrainTask):
    """The VAE-GAN family (module docstring)."""

    kind = "vaegan"
    csv_fields = ("g_total", "mse", "perceptual", "recon", "kl", "kl_weighted", "g_adv", "d_loss", "d_real",
                  "d_fake", "r1", "g_grad_norm")
    progress_keys = ("g_total", "mse", "kl", "g_adv", "d_loss")

    def __init__(self, model, config: VAEGANTrainConfig, dataset=None, lpips=None, rank: int = 0):
        """``dataset``: the :class:`~lopr_models.data.frames.FrameDataset` (None for
        :meth:`Trainer.step_batch` on batches you give)."""
        from ..data.frames import frame_order
        from ..objectives.vaegan import VAEGANLoss

        self.model, self.config, self.dataset = model, config, dataset
        self.loss = VAEGANLoss(model.config.loss, lpips)
        self._order = frame_order(dataset, config.seed, config.group_chunks) if dataset is not None else None
        if model.discriminator is not None:
            model.discriminator.requires_grad_(False)      # the generator phase must not train it
        self.noise = torch.Generator(device=model.device)
        self.noise.manual_seed(config.seed + 1 if rank == 0 else _rank_seed(config.seed, rank, 1))
        self.augment_gen = torch.Generator()               # the same on every rank: draws for the global batch
        self.augment_gen.manual_seed(config.seed + 2)
        self._step_draws: tuple[int, Any] | None = None

    def __len__(self) -> int:
        return len(self.dataset)

    def epoch_order(self, epoch: int) -> np.ndarray:
        return self._order(epoch)

    def fetcher(self):
        from ..data.frames import FrameBatches

        return FrameBatches(self.dataset)

    def to_device(self, batch: torch.Tensor, step: int, micro: int, positions: np.ndarray) -> torch.Tensor:
        from ..data.frames import apply_frame_augmentations, draw_frame_augmentations

        if self._step_draws is None or self._step_draws[0] != step:
            self._step_draws = (step, draw_frame_augmentations(self.config.batch_size, self.config.augment,
                                                               self.augment_gen))
        flip, rot = self._step_draws[1]
        at = torch.from_numpy(positions - step * self.config.batch_size)
        return apply_frame_augmentations(batch, flip[at], rot[at]).to(self.model.device, non_blocking=True)

    def optimizers(self) -> dict[str, OptimizerSpec]:
        m, c = self.model, self.config
        out = {"generator": OptimizerSpec(m.generator_parameters(), c.lr, clip=c.grad_clip)}
        if m.config.loss.use_adversarial:
            out["discriminator"] = OptimizerSpec(m.discriminator_parameters(), c.d_lr)
        return out

    def phases(self, step: int) -> list[Phase]:
        model, loss_cfg = self.model, self.model.config.loss
        out = [Phase("g", "generator", lambda x, ctx: self._generator_loss(x, ctx, step))]
        if self.loss.adversarial_active(step):
            on = lambda: model.discriminator.requires_grad_(True)    # noqa: E731
            off = lambda: model.discriminator.requires_grad_(False)  # noqa: E731
            out.append(Phase("d", "discriminator", self._discriminator_loss, on, off))
            if step % loss_cfg.r1_every == 0 and loss_cfg.r1_gamma > 0:
                out.append(Phase("r1", "discriminator", self._r1_loss, on, off, autocast=False))
        return out

    def _generator_loss(self, x, ctx: dict, step: int) -> dict:
        out = self.model(x, sample=self.model.config.loss.use_kl, generator=self.noise)
        terms = self.loss.generator(self.model, x, out, step)
        ctx["recon"] = out["recon"].detach()
        logs = {k: terms[k] for k in ("mse", "perceptual", "recon", "kl", "kl_weighted", "g_adv") if k in terms}
        return {"loss": terms["total"], "g_total": terms["total"], **logs}

    def _discriminator_loss(self, x, ctx: dict) -> dict:
        d = self.loss.discriminator(self.model, x, ctx["recon"])
        return {"loss": d["d_loss"], **d}

    def _r1_loss(self, x, ctx: dict) -> dict:
        r1 = self.loss.r1(self.model, x)         # float32, outside autocast
        return {"loss": r1["r1_loss"], "r1": r1["r1"]}

    def generators(self) -> dict[str, torch.Generator]:
        return {"noise": self.noise, "augment": self.augment_gen}

    @torch.no_grad()
    def write_images(self, step: int, batch) -> tuple | None:
        """Inputs (top) and reconstructions from the posterior mean (bottom). Eval mode, no RNG used."""
        m = self.model
        x = batch[: self.config.num_images].to(m.device)
        was = m.training
        m.eval()
        try:
            rec = m.decode(m.encode(x)[0])
        finally:
            m.train(was)
        return [x[:, 0].float().cpu().numpy(), rec[:, 0].float().cpu().numpy()], ["input", "reconstruction"]


def _count(module) -> int:
    return 0 if module is None else int(sum(p.numel() for p in module.parameters()))


def _with_lpips(cfg, path):
    path = str(Path(path).resolve())      # absolute: resumable elsewhere
    return dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, lpips_weights=path))


def _given_configs(config, model_config, train_config, lpips_weights, overrides: dict, named: dict):
    """The configuration the caller gives (file / objects), or None; every config and ``--set`` error is
    raised here, before the run directory is touched."""
    given = None
    if config is not None or model_config is not None or train_config is not None:
        m_cfg, t_cfg = load_vaegan_config(config)
        given = (model_config or m_cfg, train_config or t_cfg)
        if lpips_weights is not None:
            given = (_with_lpips(given[0], lpips_weights), given[1])
    apply_overrides(given[1] if given is not None else load_vaegan_config(None)[1], overrides, named)
    return given


def _resolve_configs(trainer: Trainer, ckpt, state, given, lpips_weights):
    """``(VAEGANConfig, VAEGANTrainConfig)`` of a fresh run (given or defaults) or of the resumed one
    (a given config must agree, bookkeeping fields aside)."""
    from ..models.vaegan import VAEGANConfig
    from ..objectives.vaegan import resolve_perceptual

    if state is None:
        m_cfg, t_cfg = given if given is not None else load_vaegan_config(None)
        if lpips_weights is not None or m_cfg.loss.lpips_weights:
            m_cfg = _with_lpips(m_cfg, lpips_weights or m_cfg.loss.lpips_weights)
        choice, why = resolve_perceptual(m_cfg.loss)
        trainer.note(why)
        return dataclasses.replace(m_cfg, loss=dataclasses.replace(m_cfg.loss, perceptual=choice)), t_cfg
    m_cfg = _checkpoint_config(ckpt, VAEGANConfig)
    t_cfg = state_config(VAEGANTrainConfig, state, "train_config", ckpt)
    if lpips_weights is not None:          # the weight file may have moved; the choice may not change
        if m_cfg.loss.perceptual != "lpips":
            raise ConfigMismatch(f"{trainer.run.path} was trained with perceptual={m_cfg.loss.perceptual!r}; "
                                 "--lpips-weights cannot change that on resume (use --no-resume)")
        m_cfg = _with_lpips(m_cfg, lpips_weights)
    if given is not None:
        g_m, g_t = given
        if g_m.loss.lpips_weights:
            g_m = _with_lpips(g_m, g_m.loss.lpips_weights)
        if g_m.loss.perceptual == "auto":
            g_m = dataclasses.replace(g_m, loss=dataclasses.replace(g_m.loss, perceptual=resolve_perceptual(g_m.loss)[0]))
        diffs = config_diff(config_to_dict(m_cfg), config_to_dict(g_m), "model.") + resume_diff(t_cfg, g_t)
        if diffs:
            raise ConfigMismatch(f"{trainer.run.path} was trained with another configuration; to resume, give the "
                                 "same config (or none); otherwise use --no-resume or another --out. "
                                 "Differences (checkpoint -> given): " + "; ".join(diffs))
        t_cfg = dataclasses.replace(t_cfg, **{k: getattr(g_t, k) for k in RESUME_MUTABLE if hasattr(g_t, k)})
    return m_cfg, t_cfg


def _checkpoint_config(ckpt, config_cls):
    """The model config of a run's checkpoint, which must be a ``config_cls``."""
    from ..checkpoint import CONFIG_FILE, CheckpointError

    entry, cfg = checkpoint_model_config(ckpt)
    if not isinstance(cfg, config_cls):
        raise CheckpointError(f"{ckpt / CONFIG_FILE}: a {entry.name!r} model, not the {config_cls.__name__} "
                              "of this run's training state")
    return cfg


def train_vaegan(data: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike,
                 config: str | os.PathLike | None = None, *, model_config=None, train_config=None,
                 device: str | torch.device = "auto", steps: int | None = None, resume: bool = True,
                 split: str | None = None, scenes: Sequence[str] | None = None,
                 lpips_weights: str | None = None, progress: bool = True,
                 log: Callable[[str], None] | None = None, stop_after: int | None = None,
                 train_overrides: Mapping[str, Any] | None = None) -> dict:
    """Train (or resume training) a VAE-GAN on the frames of one or more stores.

    Args:
        data: store path(s).
        out: the run directory (:class:`~lopr_models.training.run_dir.RunDir`).
        config: a JSON config file (:func:`load_vaegan_config`); or give ``model_config`` /
            ``train_config`` objects. Neither: the defaults (paper size).
        device: ``auto``, ``cpu``, ``cuda``, ``cuda:1``... (``cuda`` is ``cuda:LOCAL_RANK`` under torchrun).
        steps: total number of optimisation steps to reach (steps of earlier sessions count).
        resume: continue from the run directory's latest checkpoint when there is one (a given config
            must then match the checkpoint's, bookkeeping fields aside); ``False`` wipes the run
            directory and starts over.
        split, scenes: which scenes to train on (:class:`~lopr_models.data.index.StoreIndex`).
        lpips_weights: sets ``loss.lpips_weights`` (local LPIPS weight file).
        progress, log: the progress display and the receiver of the run's notes (rank 0).
        stop_after: stop after this many steps of this session, after a checkpoint.
        train_overrides: train fields replaced after reading the config (resume-mutable ones on resume).

    Returns:
        ``step``, ``checkpoint``, ``run_dir``, ``seconds``, ``sec_per_step`` (median of this session),
        ``data_wait_fraction``, ``first`` / ``last`` (logged values), ``perceptual``, ``variant``.
    """
    from ..data.frames import FrameDataset
    from ..models import create_model
    from ..objectives.vaegan import load_lpips
    from .device import resolve_device

    trainer = Trainer(out, resolve_device(device), progress=progress, log=log)
    try:
        stores = [str(Path(p).resolve()) for p in ([data] if isinstance(data, (str, os.PathLike)) else data)]
        overrides, named = _overrides(train_overrides, steps)
        given = _given_configs(config, model_config, train_config, lpips_weights, overrides, named)
        ckpt = trainer.prepare(resume)             # takes the run directory's lock; writes nothing yet
        state = trainer.load_state(ckpt, "vaegan")
        m_cfg, t_cfg = _resolve_configs(trainer, ckpt, state, given, lpips_weights)
        t_cfg = apply_overrides(t_cfg, overrides, named)
        if state is not None and state["data"].get("stores") not in (None, stores):
            trainer.note(f"warning: resuming with data {stores}, the run was trained on {state['data']['stores']}")
        ds = FrameDataset(stores, split=split, scenes=scenes, frame_stride=t_cfg.frame_stride,
                          cache_chunks=2 * t_cfg.group_chunks)
        hw = tuple(ds.grid["shape"])
        if hw != (m_cfg.image_size, m_cfg.image_size):
            raise ValueError(f"the stores' grids are {hw}, the model expects {m_cfg.image_size} x {m_cfg.image_size} "
                             "(set model.image_size)")
        dev = trainer.device
        if state is None:
            seed_everything(t_cfg.seed)
            model = create_model("vaegan", config=m_cfg, device=dev)
        else:
            model = load_checkpoint(ckpt, device=dev, weights="raw").train()
            model.config = m_cfg             # same architecture; records a relocated LPIPS file
        if trainer.dist.rank > 0:
            torch.manual_seed(_rank_seed(t_cfg.seed, trainer.dist.rank, 0))
        lpips = load_lpips(m_cfg.loss.lpips_weights, dev) if m_cfg.loss.perceptual == "lpips" else None
        task = VAEGANTask(model, t_cfg, ds, lpips=lpips, rank=trainer.dist.rank)
        if state is not None:
            trainer.note(f"resumed from {ckpt} at step {int(state['step'])}")
        data_info = {"stores": stores, "split": split, "scenes": list(scenes) if scenes else None, "frames": len(ds)}
        trainer.begin_writing(resume)              # every input is checked: the first write
        if trainer.dist.is_main:
            _write_run_info(trainer, "vaegan", m_cfg, t_cfg, data_info, state, {
                "variant": m_cfg.loss.variant, "perceptual": m_cfg.loss.perceptual,
                "parameters": {"encoder": _count(model.encoder), "decoder": _count(model.decoder),
                               "discriminator": _count(model.discriminator)}})
        task.data_info = data_info
        res = trainer.fit(task, state, last_checkpoint=ckpt, stop_after=stop_after)
        return {"step": res.step, "checkpoint": str(res.checkpoint), "run_dir": str(res.run_dir),
                "seconds": res.seconds, "sec_per_step": res.sec_per_step,
                "data_wait_fraction": res.data_wait_fraction, "first": res.first, "last": res.last,
                "perceptual": m_cfg.loss.perceptual, "variant": m_cfg.loss.variant,
                "world_size": trainer.dist.world_size}
    finally:
        trainer.close()


def _overrides(train_overrides: Mapping[str, Any] | None, steps: int | None) -> tuple[dict, dict]:
    """The train fields to replace (``--set``, and ``--steps`` as ``steps``) and how errors name them."""
    overrides = dict(train_overrides or {})
    if steps is None:
        return overrides, {}
    return {**overrides, "steps": steps}, {"steps": "--steps"}


def _write_run_info(trainer: Trainer, model_name: str, m_cfg, t_cfg, data_info: dict, state, extra: dict) -> None:
    """``run.json``: the configuration, the data and one entry per session."""
    info = trainer.run.read_run_info() or {}
    step = int(state["step"]) if state is not None else 0
    sessions = list(info.get("sessions", [])) + [{
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "from_step": step, "device": str(trainer.device),
        "world_size": trainer.dist.world_size, "torch": torch.__version__}]
    trainer.run.write_run_info({"model": model_name, **extra, "model_config": config_to_dict(m_cfg),
                                "train_config": config_to_dict(t_cfg), "data": data_info, "sessions": sessions})
