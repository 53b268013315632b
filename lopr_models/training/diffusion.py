"""Training LOPR's diffusion batch decoder (``lopr train diffusion``) through the shared engine.

    summary = train_diffusion("runs/vaegan", "data.zarr", "runs/diffusion", model_config="tiny", steps=200)

As in the LOPR paper, the decoder learns to refine the VAE-GAN's single-frame decodings of the *true*
latents: every training window holds ``delta + 1`` frames ``x[t-Delta-1 : t]`` of a store at
``rate_hz``; a frozen VAE-GAN (a run directory or checkpoint, loaded once, eval mode, EMA weights
when it has them) gives the teacher frames ``x_hat = decode(mu(encode(x)))`` of the last ``delta``
frames, computed on the fly under ``no_grad`` on the training device; the first frame is the
conditioning frame ``x_prev``. The loss is :meth:`DiffusionDecoder.training_loss` (MSE on the noise,
or on v), with timesteps and noise drawn from the task's own generator, so a resumed run draws what
an uninterrupted one would (bit-identical weights on CPU).

A config file is a JSON object with sections ``"model"`` (``"preset"``: ``tiny`` | ``paper``, plus
fields of :class:`~lopr_models.models.diffusion_decoder.DiffusionDecoderConfig`) and ``"train"``
(:class:`DiffusionTrainConfig`); keys starting with ``_`` are comments.

The decoder is saved by the checkpoint module like every model (``config.json`` with its config +
``model.safetensors``); it is registered as ``diffusion_decoder`` / ``diffusion_decoder_tiny`` when
:mod:`lopr_models.models.diffusion_decoder` is imported (diffusers is an optional extra), so load it
with :func:`load_diffusion_decoder` (which imports it first). ``run.json`` records the VAE-GAN
checkpoint (``"vaegan"``) and its config; resuming reuses that checkpoint.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from ..registry import check_config, config_from_dict, config_to_dict
from .config import ConfigError, ConfigMismatch, EngineConfig, apply_overrides, config_diff, read_config_file, \
    resume_diff, section, state_config
from .config import train_config as build_train_config
from .baselines import WindowTask
from .engine import OptimizerSpec, Phase, Trainer
from .rng import seed_everything
from .vaegan import _overrides, _rank_seed, _write_run_info

__all__ = ["DiffusionTrainConfig", "DiffusionTask", "train_diffusion", "load_diffusion_decoder", "PRESETS"]

PRESETS = ("tiny", "paper")


@dataclass(frozen=True)
class DiffusionTrainConfig(EngineConfig):
    """The engine's settings plus the windows the decoder trains on (``delta + 1`` frames each, ``delta``
    from the decoder's config)."""

    steps: int = 100_000
    batch_size: int = 8
    lr: float = 1e-4
    rate_hz: float = 10.0           #: window frame rate (10: stride 2 on 20 Hz nuScenes stores)
    window_step: int = 0            #: store frames between window starts (0: the stride)
    augment: bool = True            #: the store's flips / rotations / time reversal, per (seed, epoch, window)
    teacher_chunk: int = 256        #: frames per VAE-GAN call when computing the teacher frames
    #: store frames whose teacher decodings are kept in memory (0: none). A frame's teacher depends only
    #: on the frozen VAE-GAN and the frame, and overlapping windows share frames, so on CPU, where the
    #: VAE-GAN's encode + decode costs more than the denoiser's step, caching pays. Needs augment off
    #: (an augmented window's frames are new images). 64 KiB per 128 x 128 frame.
    teacher_cache: int = 0
    sample_steps: int = 10          #: DDIM steps of the refinement in the image grid

    def __post_init__(self):
        super().__post_init__()
        if self.rate_hz <= 0 or self.window_step < 0 or self.teacher_chunk < 1 or self.sample_steps < 1 \
                or self.teacher_cache < 0:
            raise ValueError("rate_hz > 0, window_step >= 0, teacher_chunk >= 1, sample_steps >= 1 and "
                             "teacher_cache >= 0 needed")
        if self.teacher_cache and self.augment:
            raise ValueError("teacher_cache needs augment = false (augmented frames have no cached teacher)")


def _decoder_module():
    from ..extras import diffusion_decoder_module

    return diffusion_decoder_module()


def load_diffusion_decoder(path: str | os.PathLike, device: Any = "cpu", weights: str = "auto"):
    """A trained decoder from a checkpoint or run directory of :func:`train_diffusion` (eval mode)."""
    from ..checkpoint import load_checkpoint

    mod = _decoder_module()
    model = load_checkpoint(path, device=device, weights=weights)
    if not isinstance(model, mod.DiffusionDecoder):
        raise ValueError(f"{path} holds a {model.registry_name!r} model, not a diffusion decoder")
    return model


def _load_teacher(spec: str | os.PathLike, device) -> tuple[Any, str]:
    """The frozen VAE-GAN of a run directory (its latest checkpoint) or checkpoint, and the resolved
    checkpoint path (recorded, and reloaded on resume). One-line errors for a missing or foreign model."""
    from ..checkpoint import resolve_checkpoint
    from ..encode import load_vaegan

    p = Path(spec)
    if not p.exists():
        raise FileNotFoundError(f"VAE-GAN run {spec} does not exist (--vaegan takes a VAE-GAN run directory or "
                                "checkpoint)")
    model, source = load_vaegan(str(resolve_checkpoint(p).resolve()), device=device)
    model.requires_grad_(False)
    return model.eval(), source


class DiffusionTask(WindowTask):
    """The diffusion decoder's engine plug-in: one phase, DDPM noise MSE against VAE-GAN teacher frames."""

    kind = "diffusion"
    csv_fields = ("mse", "grad_norm")
    progress_keys = ("mse",)

    def __init__(self, model, vaegan, config: DiffusionTrainConfig, dataset=None, rank: int = 0):
        """``dataset``: the :class:`~lopr_models.data.OGMSequenceDataset` of ``delta + 1``-frame windows
        (None for :meth:`Trainer.step_batch` on batches you give)."""
        self.model, self.vaegan, self.config = model, vaegan, config
        self._windows(dataset, config.seed, rank)
        self._cache: dict[tuple, torch.Tensor] = {}

    @torch.no_grad()
    def teacher(self, x: torch.Tensor) -> torch.Tensor:
        """VAE-GAN decodings of the posterior means of frames ``(B, T, H, W)`` -> ``(B, T, H, W)``."""
        b, t, h, w = x.shape
        frames = x.reshape(b * t, h, w).to(self.vaegan.device, torch.float32)
        n = self.config.teacher_chunk
        out = [self.vaegan.decode(self.vaegan.encode(frames[i:i + n])[0])[:, 0] for i in range(0, len(frames), n)]
        return torch.cat(out).reshape(b, t, h, w).to(self.model.device)

    def windows(self, x: torch.Tensor, keys: list | None = None) -> dict[str, torch.Tensor]:
        """A batch of windows ``(B, delta + 1, H, W)`` -> ``x_true``, ``x_hat`` (teacher) and ``x_prev``.
        ``keys``: per window, the store frames of its last ``delta`` frames (for the teacher cache)."""
        x = x.to(self.model.device, torch.float32, non_blocking=True)
        x_hat = self.teacher(x[:, 1:]) if keys is None else self._cached_teacher(x[:, 1:], keys)
        return {"x_true": x[:, 1:], "x_hat": x_hat, "x_prev": x[:, 0]}

    def _cached_teacher(self, x: torch.Tensor, keys: list) -> torch.Tensor:
        """:meth:`teacher` through the cache: the frames not cached yet in one VAE-GAN pass."""
        b, t, h, w = x.shape
        flat = [k for window in keys for k in window]
        frames = x.reshape(b * t, h, w)
        missing = [i for i, k in enumerate(flat) if k not in self._cache]
        if missing:
            new = self.teacher(frames[missing][None])[0]
            for i, f in zip(missing, new):
                if len(self._cache) < self.config.teacher_cache:
                    self._cache[flat[i]] = f.cpu()
        got = dict(zip(missing, new)) if missing else {}
        out = [got[i] if i in got else self._cache[k].to(x.device) for i, k in enumerate(flat)]
        return torch.stack(out).reshape(b, t, h, w)

    def _frame_keys(self, positions: np.ndarray) -> list:
        """Per stream position: ``(store, scene, store frame)`` of the window's last ``delta`` frames."""
        n = len(self.dataset)
        out = []
        for p in positions:
            w = self.dataset.windows[int(self.epoch_order(int(p) // n)[int(p) % n])]
            out.append([(w.store, w.scene, w.start + j * w.stride) for j in range(1, self.dataset.length)])
        return out

    def to_device(self, batch: torch.Tensor, step: int, micro: int, positions: np.ndarray) -> dict:
        return self.windows(batch, self._frame_keys(positions) if self.config.teacher_cache else None)

    def optimizers(self) -> dict[str, OptimizerSpec]:
        return {"model": OptimizerSpec(list(self.model.parameters()), self.config.lr, clip=self.config.grad_clip)}

    def phases(self, step: int) -> list[Phase]:
        return [Phase("", "model", self._loss)]

    def _loss(self, batch: dict, ctx: dict) -> dict:
        loss = self.model.training_loss(batch["x_true"], batch["x_hat"], batch["x_prev"], self.draws)["loss"]
        return {"loss": loss, "mse": loss}

    def generators(self) -> dict[str, torch.Generator]:
        return {"draws": self.draws}

    @torch.no_grad()
    def write_images(self, step: int, batch) -> tuple:
        """Truth, teacher frames and a DDIM refinement of the first window (eval mode; a generator of its
        own, so the training streams are untouched)."""
        w = self.windows(self.dataset.get(0, augmentation=0)["ogm"][None])
        steps = min(self.config.sample_steps, self.model.config.num_train_timesteps)
        gen = torch.Generator(device=self.model.device).manual_seed(0)
        ref = self.model.refine(w["x_hat"], w["x_prev"], steps=steps, sampler="ddim", generator=gen)
        rows = [w["x_true"][0], w["x_hat"][0], ref[0]]
        return [r.float().cpu().numpy() for r in rows], ["truth", "VAE-GAN", "refined"]


def _model_fields(preset: str, fields: Mapping, src: str) -> dict:
    mod = _decoder_module()
    if preset not in PRESETS:
        raise ConfigError(f"{src}: model.preset must be one of {', '.join(PRESETS)}, got {preset!r}", src)
    base = dict(mod.TINY_FIELDS) if preset == "tiny" else {}
    return {**base, **check_config(mod.DiffusionDecoderConfig, dict(fields), source=src, path="model")}


def _read_config(config, model_config, overrides: dict, named: dict):
    """``(decoder config or None when nothing was given, train config)``; every error is raised here,
    before the run directory is touched. ``model_config``: a preset name, a DiffusionDecoderConfig or a
    mapping of fields (over the file's)."""
    mod = _decoder_module()
    data = read_config_file(config, ("model", "train")) if config is not None else {}
    src = str(config) if config is not None else "the arguments"
    fields = dict(section(data, "model", src))
    t_cfg = build_train_config(DiffusionTrainConfig, section(data, "train", src), overrides, src, named)
    if isinstance(model_config, mod.DiffusionDecoderConfig):
        return model_config, t_cfg
    if isinstance(model_config, str):
        fields["preset"] = model_config
        model_config = None
    if not fields and model_config is None:
        return None, t_cfg
    preset = fields.pop("preset", "paper")
    merged = _model_fields(preset, fields, src)
    merged.update(check_config(mod.DiffusionDecoderConfig, dict(model_config or {}), source="model_config",
                               path="model"))
    return config_from_dict(mod.DiffusionDecoderConfig, merged, source=src, path="model"), t_cfg


def _dataset(t_cfg: DiffusionTrainConfig, delta: int, store: str, split, scenes):
    from ..data import OGMSequenceDataset

    return OGMSequenceDataset(store, split=split, scenes=scenes, observed=1, future=delta, rate_hz=t_cfg.rate_hz,
                              window_step=t_cfg.window_step or None, augment=t_cfg.augment, seed=t_cfg.seed,
                              location=False)


def train_diffusion(vaegan_run: str | os.PathLike | None, data: str | os.PathLike, out: str | os.PathLike,
                    config: str | os.PathLike | None = None, *, model_config=None,
                    device: str | torch.device = "auto", steps: int | None = None, resume: bool = True,
                    split: str | None = None, scenes: Sequence[str] | None = None, progress: bool = True,
                    log: Callable[[str], None] | None = None, stop_after: int | None = None,
                    train_overrides: Mapping[str, Any] | None = None) -> dict:
    """Train (or resume) the diffusion batch decoder on the windows of ``data`` against the frozen
    VAE-GAN ``vaegan_run`` (a run directory: its latest checkpoint, or a checkpoint; not needed to
    resume, where the run's own VAE-GAN checkpoint is used and a different one is refused).

    ``model_config``: ``"tiny"`` / ``"paper"``, a DiffusionDecoderConfig or fields over the config file's
    ``model`` section (default: paper size). Other arguments as
    :func:`lopr_models.training.baselines.train_baseline`. Returns ``step``, ``checkpoint``, ``run_dir``,
    ``seconds``, ``sec_per_step``, ``data_wait_fraction``, ``first`` / ``last``, ``model``,
    ``parameters``, ``world_size`` and ``vaegan`` (the teacher's checkpoint)."""
    from ..checkpoint import checkpoint_model_config, load_checkpoint
    from ..models import create_model
    from .device import resolve_device

    mod = _decoder_module()
    trainer = Trainer(out, resolve_device(device), progress=progress, log=log)
    try:
        store = str(Path(data).resolve())
        if not Path(store).exists():
            raise FileNotFoundError(f"store {data} does not exist")
        overrides, named = _overrides(train_overrides, steps)
        given, t_cfg = _read_config(config, model_config, overrides, named)
        teacher = source = None
        if vaegan_run is not None:
            teacher, source = _load_teacher(vaegan_run, trainer.device)
        ckpt = trainer.prepare(resume)             # takes the run directory's lock; writes nothing yet
        state = trainer.load_state(ckpt, "diffusion")
        if state is None:
            if teacher is None:
                raise ValueError("a fresh diffusion-decoder run needs the VAE-GAN (--vaegan RUN_OR_CHECKPOINT)")
            m_cfg = given if given is not None else mod.DiffusionDecoderConfig.paper()
            name = "diffusion_decoder_tiny" if config_to_dict(m_cfg) == config_to_dict(
                mod.DiffusionDecoderConfig.tiny()) else "diffusion_decoder"
        else:
            entry, saved = checkpoint_model_config(ckpt)
            saved_t = state_config(DiffusionTrainConfig, state, "train_config", ckpt)
            diffs = [] if given is None else config_diff(config_to_dict(saved), config_to_dict(given), "model.")
            if config is not None:
                diffs += resume_diff(saved_t, t_cfg)
            saved_src = state["data"].get("vaegan")
            if source is not None and saved_src is not None and source != saved_src:
                diffs.append(f"vaegan: {saved_src} -> {source}")
            if diffs:
                raise ConfigMismatch(f"{trainer.run.path} was trained with another configuration; to resume, give "
                                     "the same VAE-GAN and config (or none); otherwise use --no-resume or another "
                                     "--out. Differences (checkpoint -> given): " + "; ".join(diffs))
            if teacher is None:
                if saved_src is None:
                    raise ValueError(f"{ckpt}: the training state names no VAE-GAN; give --vaegan")
                teacher, source = _load_teacher(saved_src, trainer.device)
            name, m_cfg = entry.name, saved
            t_cfg = apply_overrides(saved_t, overrides, named)
        ds = _dataset(t_cfg, m_cfg.delta, store, split, scenes)
        hw = tuple(ds.grid.shape)
        vs = teacher.config.image_size
        if hw != (vs, vs) or teacher.config.in_channels != 1:
            raise ValueError(f"the store's grids are {hw}, the VAE-GAN {source} takes {teacher.config.in_channels} "
                             f"x {vs} x {vs} frames")
        factor = m_cfg.patch_size * 2 ** (len(m_cfg.block_out_channels) - 1)
        if hw[0] % factor or hw[1] % factor:
            raise ValueError(f"the store's grids are {hw}: the decoder's UNet needs sides divisible by {factor}")
        if state is None:
            seed_everything(t_cfg.seed)
            net = create_model(name, config=m_cfg, device=trainer.device).train()
        else:
            net = load_checkpoint(ckpt, device=trainer.device, weights="raw").train()
            trainer.note(f"resumed from {ckpt} at step {int(state['step'])}")
        if trainer.dist.rank > 0:
            torch.manual_seed(_rank_seed(t_cfg.seed, trainer.dist.rank, 0))
        task = DiffusionTask(net, teacher, t_cfg, ds, rank=trainer.dist.rank)
        task.data_info = {"store": store, "split": split, "scenes": list(scenes) if scenes else None,
                          "windows": len(ds), "vaegan": source}
        n_params = net.parameter_count()
        trainer.begin_writing(resume)              # every input is checked: the first write
        if trainer.dist.is_main:
            _write_run_info(trainer, name, m_cfg, t_cfg, task.data_info, state,
                            {"parameters": n_params, "vaegan": source,
                             "vaegan_config": config_to_dict(teacher.config)})
        res = trainer.fit(task, state, last_checkpoint=ckpt, stop_after=stop_after)
        return {"step": res.step, "checkpoint": str(res.checkpoint), "run_dir": str(res.run_dir),
                "seconds": res.seconds, "sec_per_step": res.sec_per_step,
                "data_wait_fraction": res.data_wait_fraction, "first": res.first, "last": res.last,
                "model": name, "parameters": n_params, "world_size": trainer.dist.world_size, "vaegan": source}
    finally:
        trainer.close()
