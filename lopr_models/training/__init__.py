"""Training: one engine (:class:`Trainer`) and a plug-in per model family (:class:`TrainTask`).

    from lopr_models.training import train_vaegan, train_lopr
    train_vaegan("data.zarr", "runs/vaegan", "configs/vaegan_tiny.json", device="cpu")

Distributed: ``torchrun --standalone --nproc_per_node=N -m lopr_models.cli train vaegan ...``
(:mod:`lopr_models.training.distributed`).
"""
from .config import ConfigError, ConfigMismatch, EngineConfig
from .device import resolve_device
from .engine import OptimizerSpec, Phase, Trainer, TrainResult, TrainTask
from .lopr import LOPRTask, LOPRTrainConfig, load_lopr_config, train_lopr
from .run_dir import RunDir, RunDirLock, RunDirLocked
from .vaegan import VAEGANTask, VAEGANTrainConfig, load_vaegan_config, train_vaegan

__all__ = ["ConfigError", "ConfigMismatch", "EngineConfig", "resolve_device", "OptimizerSpec", "Phase", "Trainer",
           "TrainResult", "TrainTask", "LOPRTask", "LOPRTrainConfig", "load_lopr_config", "train_lopr", "RunDir",
           "RunDirLock", "RunDirLocked", "VAEGANTask", "VAEGANTrainConfig", "load_vaegan_config", "train_vaegan"]
