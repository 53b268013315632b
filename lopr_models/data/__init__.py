"""Data: one store index and the datasets built on it.

* :mod:`~lopr_models.data.index`: :class:`StoreIndex` (open, grid, split, scenes), the one place a
  split is chosen;
* :mod:`~lopr_models.data.windows`: :class:`OGMSequenceDataset`, windows of observed + future frames;
* :mod:`~lopr_models.data.frames`: :class:`FrameDataset`, single frames (VAE-GAN training);
* :mod:`~lopr_models.data.latents`: :class:`LatentWindowDataset`, windows of VAE-GAN latents;
* :mod:`~lopr_models.data.augment`: the 16 sequence augmentations and the location one-hot;
* :mod:`~lopr_models.data.samplers`: the step-indexed, rank-sharded batch sampler of the trainers.
"""
from .augment import (AUGMENTATIONS, LOCATIONS, NUM_AUGMENTATIONS, Augmentation, apply_augmentation, augment_grids,
                      augment_points, augment_poses, invert_augmentation, invert_grids, invert_points, invert_poses,
                      location_one_hot, supported_augmentations)
from .index import NoScenesError, SceneEntry, StoreIndex
from .windows import NoWindowsError, OGMSequenceDataset, Window, chunks_touched, stride_for, windows_in_scene

__all__ = [
    "AUGMENTATIONS", "LOCATIONS", "NUM_AUGMENTATIONS", "Augmentation", "apply_augmentation", "augment_grids",
    "augment_points", "augment_poses", "invert_augmentation", "invert_grids", "invert_points", "invert_poses",
    "location_one_hot", "supported_augmentations", "NoScenesError", "SceneEntry", "StoreIndex", "NoWindowsError",
    "OGMSequenceDataset", "Window", "chunks_touched", "stride_for", "windows_in_scene",
]
