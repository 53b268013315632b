"""Training the frame-space baselines (``lopr train baseline``): SimVP, PredRNN v2, PredNet, ... on
windows of L-OGMs, through the shared engine (resume, torchrun, logging, checkpoints).

    summary = train_baseline("simvp_tiny", "data.zarr", "runs/simvp", steps=200)

A baseline is any registered :class:`~lopr_models.models.base.Predictor` with the training contract

    model.training_losses(observed, future, step, generator) -> {"loss": scalar, term: scalar, ...}
    model.training_terms                         # the terms besides "loss" to log (optional)

with ``observed`` ``(B, T_O, H, W)`` and ``future`` ``(B, T_F, H, W)`` probabilities; ``step`` lets a
model schedule its own curriculum (PredRNN v2's reverse scheduled sampling) and ``generator`` its
draws, so a resumed run draws what an uninterrupted one would. A model with ``conditioning_keys``
(``pose``, ``map``, ``trajectory``) is also given ``conditioning=``, those inputs of the same windows
(batched as :class:`~lopr_models.data.OGMSequenceDataset` gives them, augmented with the L-OGMs).

A config file is a JSON object with sections ``"model"`` (``"name"``: the registered model, plus
fields of its config) and ``"train"`` (:class:`BaselineTrainConfig`); keys starting with ``_`` are
comments. Windows come from :class:`~lopr_models.data.OGMSequenceDataset` (augmentations of
(seed, epoch, window) when ``train.augment``); their order is a function of (seed, epoch) and the step.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from ..registry import check_config, config_to_dict, get_model_entry
from .config import ConfigMismatch, EngineConfig, apply_overrides, config_diff, read_config_file, resume_diff, \
    section, state_config
from .config import train_config as build_train_config
from .engine import OptimizerSpec, Phase, Trainer, TrainTask
from .rng import seed_everything
from .vaegan import _overrides, _rank_seed, _write_run_info

__all__ = ["BaselineTrainConfig", "BaselineTask", "WindowOGMBatches", "train_baseline", "trainable_baselines"]


@dataclass(frozen=True)
class BaselineTrainConfig(EngineConfig):
    """The engine's settings plus the windows a baseline trains on."""

    steps: int = 20_000
    batch_size: int = 8
    lr: float = 5e-4
    observed: int = 5               #: T_O (must be what the model was built for)
    future: int = 15                #: T_F frames supervised per window
    rate_hz: float = 10.0           #: window frame rate (10: stride 2 on 20 Hz nuScenes stores)
    window_step: int = 0            #: store frames between window starts (0: the stride)
    augment: bool = True            #: the store's flips / rotations / time reversal, per (seed, epoch, window)

    def __post_init__(self):
        super().__post_init__()
        if self.observed < 1 or self.future < 1 or self.rate_hz <= 0 or self.window_step < 0:
            raise ValueError("observed >= 1, future >= 1, rate_hz > 0 and window_step >= 0 needed")


def trainable_baselines() -> list[str]:
    """Registered models that implement the training contract (module docstring)."""
    from ..models import list_models
    return [n for n in list_models() if callable(getattr(get_model_entry(n).model_cls, "training_losses", None))]


#: the window inputs a trained baseline may take besides the L-OGMs (its ``conditioning_keys``)
TRAINING_CONDITIONING = ("pose", "map", "trajectory")


def training_conditioning(model) -> tuple[str, ...]:
    """The conditioning inputs ``model`` trains on; a one-line error for one training cannot give."""
    keys = tuple(getattr(model, "conditioning_keys", ()) or ())
    bad = [k for k in keys if k not in TRAINING_CONDITIONING]
    if bad:
        raise ValueError(f"{type(model).__name__} conditions on {bad}: baseline training gives only "
                         f"{', '.join(TRAINING_CONDITIONING)}")
    return keys


class WindowOGMBatches:
    """``fetch(items)``: the OGM windows ``(B, T_O + T_F, H, W)`` of ``[(index, epoch), ...]``, each with
    the augmentation drawn for that epoch; with ``keys``, a dict of those windows (``"ogm"``) and of
    the conditioning inputs ``keys``. Picklable for DataLoader workers."""

    def __init__(self, dataset, keys: tuple[str, ...] = ()):
        self.dataset, self.keys = dataset, tuple(keys)

    def __call__(self, items: list[tuple[int, int]]):
        out = []
        for i, epoch in items:
            self.dataset.set_epoch(epoch)
            out.append(self.dataset.get(int(i)))
        ogm = torch.stack([o["ogm"] for o in out])
        if not self.keys:
            return ogm
        return {"ogm": ogm, **{k: torch.stack([o[k] for o in out]) for k in self.keys}}


class WindowTask(TrainTask):
    """What every task trained on L-OGM windows shares: a seeded, resumable epoch order over the
    windows of an :class:`~lopr_models.data.OGMSequenceDataset`, their batches fetched by
    :class:`WindowOGMBatches`, and ``draws``, the task's generator (seeded per rank)."""

    def _windows(self, dataset, seed: int, rank: int) -> None:
        from ..data.samplers import permutation_order

        self.dataset = dataset
        self._order = permutation_order(len(dataset), seed) if dataset is not None else None
        self.draws = torch.Generator(device=self.model.device)
        self.draws.manual_seed(seed + 1 if rank == 0 else _rank_seed(seed, rank, 1))

    def __len__(self) -> int:
        return len(self.dataset)

    def epoch_order(self, epoch: int) -> np.ndarray:
        return self._order(epoch)

    def fetcher(self):
        return WindowOGMBatches(self.dataset, getattr(self, "conditioning_keys", ()))


class BaselineTask(WindowTask):
    """A baseline's engine plug-in: one phase, the model's own ``training_losses``."""

    kind = "baseline"

    def __init__(self, model, config: BaselineTrainConfig, dataset, rank: int = 0):
        self.model, self.config = model, config
        self.conditioning_keys = training_conditioning(model)
        self.terms = tuple(t for t in getattr(model, "training_terms", ()) if t != "loss")
        self.csv_fields = ("total",) + self.terms + ("grad_norm",)
        self.progress_keys = ("total",) + self.terms[:2]
        self._windows(dataset, config.seed, rank)

    def to_device(self, batch, step: int, micro: int, positions: np.ndarray):
        dev = self.model.device
        if isinstance(batch, dict):          # a conditioned model's windows (WindowOGMBatches with keys)
            return {k: v.to(dev, torch.float32 if k != "map" else v.dtype, non_blocking=True)
                    for k, v in batch.items()}
        return batch.to(dev, torch.float32, non_blocking=True)

    def optimizers(self) -> dict[str, OptimizerSpec]:
        return {"model": OptimizerSpec(list(self.model.parameters()), self.config.lr, clip=self.config.grad_clip)}

    def phases(self, step: int) -> list[Phase]:
        return [Phase("", "model", lambda batch, ctx: self._loss(batch, step))]

    def _loss(self, batch, step: int) -> dict:
        t_o = self.config.observed
        if isinstance(batch, dict):
            ogm, cond = batch["ogm"], {k: batch[k] for k in self.conditioning_keys}
            terms = self.model.training_losses(ogm[:, :t_o], ogm[:, t_o:], step, self.draws, conditioning=cond)
        else:
            terms = self.model.training_losses(batch[:, :t_o], batch[:, t_o:], step, self.draws)
        if "loss" not in terms:
            raise RuntimeError(f"{type(self.model).__name__}.training_losses returned no 'loss' ({sorted(terms)})")
        return {"loss": terms["loss"], "total": terms["loss"], **{k: terms[k] for k in self.terms if k in terms}}

    def generators(self) -> dict[str, torch.Generator]:
        return {"draws": self.draws}

    @torch.no_grad()
    def write_images(self, step: int, batch) -> tuple:
        """Observed frames, the truth and the forecast of the first window (eval mode)."""
        m, c = self.model, self.config
        was = m.training
        m.eval()
        try:
            item = self.dataset.get(0, augmentation=0)
            ogm = item["ogm"]
            cond = {k: item[k][None].to(m.device) for k in self.conditioning_keys}
            pred = m.predict(ogm[None, :c.observed].to(m.device), c.future,
                             conditioning=cond)[0, 0].float().cpu().numpy()
        finally:
            m.train(was)
        obs = np.concatenate([ogm[:c.observed].numpy(),
                              np.full((max(c.future - c.observed, 0),) + ogm.shape[1:], 0.5, np.float32)])[:c.future]
        return [obs, ogm[c.observed:].numpy(), pred], ["observed", "truth", "forecast"]


def _read_config(config, model: str | None, model_config: Mapping | None, overrides: dict, named: dict):
    """``(model name or None, model fields, train config)`` from the file, the arguments and the
    overrides; every error is raised here, before the run directory is touched."""
    data = read_config_file(config, ("model", "train")) if config is not None else {}
    src = str(config) if config is not None else "the arguments"
    fields = dict(section(data, "model", src))
    name = model or fields.get("name")
    fields.pop("name", None)
    if name is not None:
        entry = get_model_entry(name)
        if not callable(getattr(entry.model_cls, "training_losses", None)):
            raise ValueError(f"model {name!r} has no training_losses: not a trainable baseline "
                             f"(trainable: {', '.join(trainable_baselines()) or 'none'})")
        fields = {**check_config(entry.config_cls, fields, source=src, path="model"),
                  **check_config(entry.config_cls, dict(model_config or {}), source="model_config", path="model")}
    t_cfg = build_train_config(BaselineTrainConfig, section(data, "train", src), overrides, src, named)
    return name, fields, t_cfg


#: config fields a model takes from the store it reads (``use_grid``), not from its config file
GRID_FIELDS = ("resolution_m", "ego_offset_m")


def _trained_fields(cfg) -> dict:
    """A model config as a resumed run compares it: without the grid geometry, which the store gives."""
    return {k: v for k, v in config_to_dict(cfg).items() if k not in GRID_FIELDS}


def _dataset(t_cfg: BaselineTrainConfig, store: str, split, scenes, keys: tuple[str, ...] = ()):
    from ..data import OGMSequenceDataset

    return OGMSequenceDataset(store, split=split, scenes=scenes, observed=t_cfg.observed, future=t_cfg.future,
                              rate_hz=t_cfg.rate_hz, window_step=t_cfg.window_step or None,
                              augment=t_cfg.augment, seed=t_cfg.seed, location=False, maps="map" in keys,
                              trajectory=bool({"pose", "trajectory"} & set(keys)))


def train_baseline(model: str | None, data: str | os.PathLike, out: str | os.PathLike,
                   config: str | os.PathLike | None = None, *, model_config: Mapping | None = None,
                   device: str | torch.device = "auto", steps: int | None = None, resume: bool = True,
                   split: str | None = None, scenes: Sequence[str] | None = None, progress: bool = True,
                   log: Callable[[str], None] | None = None, stop_after: int | None = None,
                   train_overrides: Mapping[str, Any] | None = None) -> dict:
    """Train (or resume) the baseline ``model`` (a registered name; or ``model.name`` of the config)
    on the windows of ``data``. Arguments as :func:`lopr_models.training.vaegan.train_vaegan`;
    ``model_config``: fields of the model's config over the file's.

    Returns ``step``, ``checkpoint``, ``run_dir``, ``seconds``, ``sec_per_step``, ``first`` / ``last``
    (logged values of this session), ``model``, ``parameters``, ``world_size``."""
    from ..checkpoint import checkpoint_model_config, load_checkpoint
    from ..models import create_model
    from ..models.base import use_grid
    from .device import resolve_device

    trainer = Trainer(out, resolve_device(device), progress=progress, log=log)
    try:
        store = str(Path(data).resolve())
        overrides, named = _overrides(train_overrides, steps)
        name, fields, t_cfg = _read_config(config, model, model_config, overrides, named)
        ckpt = trainer.prepare(resume)             # takes the run directory's lock; writes nothing yet
        state = trainer.load_state(ckpt, "baseline")
        if state is None:
            if name is None:
                raise ValueError("a fresh baseline run needs a model: --model NAME or model.name in the config "
                                 f"(trainable: {', '.join(trainable_baselines())})")
            m_cfg = get_model_entry(name).make_config(**fields)
        else:
            entry, saved = checkpoint_model_config(ckpt)
            saved_t = state_config(BaselineTrainConfig, state, "train_config", ckpt)
            diffs = [] if name is None else (
                ([f"model: {entry.name} -> {name}"] if entry.name != name else [])
                + config_diff(_trained_fields(saved), _trained_fields(get_model_entry(name).make_config(**fields)),
                              "model.")
                + (resume_diff(saved_t, t_cfg) if config is not None else []))
            if diffs:
                raise ConfigMismatch(f"{trainer.run.path} was trained with another configuration; to resume, give "
                                     "the same model and config (or none); otherwise use --no-resume or another "
                                     "--out. Differences (checkpoint -> given): " + "; ".join(diffs))
            name, m_cfg = entry.name, saved
            t_cfg = apply_overrides(saved_t, overrides, named)
        if state is None:
            seed_everything(t_cfg.seed)
            net = create_model(name, config=m_cfg, device=trainer.device).train()
        else:
            net = load_checkpoint(ckpt, device=trainer.device, weights="raw").train()
            trainer.note(f"resumed from {ckpt} at step {int(state['step'])}")
        ds = _dataset(t_cfg, store, split, scenes, training_conditioning(net))
        use_grid(net, ds.grid)                     # a model that moves cells takes the store's cell size
        if trainer.dist.rank > 0:
            torch.manual_seed(_rank_seed(t_cfg.seed, trainer.dist.rank, 0))
        task = BaselineTask(net, t_cfg, ds, rank=trainer.dist.rank)
        task.data_info = {"store": store, "split": split, "scenes": list(scenes) if scenes else None,
                          "windows": len(ds)}
        n_params = sum(p.numel() for p in net.parameters())
        trainer.begin_writing(resume)              # every input is checked: the first write
        if trainer.dist.is_main:
            _write_run_info(trainer, name, m_cfg, t_cfg, task.data_info, state, {"parameters": n_params})
        res = trainer.fit(task, state, last_checkpoint=ckpt, stop_after=stop_after)
        return {"step": res.step, "checkpoint": str(res.checkpoint), "run_dir": str(res.run_dir),
                "seconds": res.seconds, "sec_per_step": res.sec_per_step,
                "data_wait_fraction": res.data_wait_fraction, "first": res.first, "last": res.last,
                "model": name, "parameters": n_params, "world_size": trainer.dist.world_size}
    finally:
        trainer.close()
