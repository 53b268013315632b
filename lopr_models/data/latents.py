"""Windows of VAE-GAN latents for LOPR training: a latent store (``lopr encode``) read with the window
index of :class:`lopr_models.data.OGMSequenceDataset` over its source store.

    ds = LatentWindowDataset("LATENTS.zarr", "data.zarr", observed=5, future=15, rate_hz=10.0,
                             augment="reverse", seed=0)
    item = ds.get(0)       # latent (T, C, S, S) float32, location (12,), augmentation (16,), ...

Window ``i`` is the same as window ``i`` of ``OGMSequenceDataset(store, ...)`` with the same
arguments (scene, start store frame, stride), and latent frame ``t`` of a scene is the encoding of
store frame ``t`` (the latent store is aligned frame by frame), so ``latent[j]`` encodes
``ogm[j]`` of that window. The constructor checks the alignment: every selected scene must exist in
the latent store with the source's frame count, and the timestamps of its first and last frames
must match the source's.

Augmentation modes:

* ``"none"``: code 0 (identity);
* ``"reverse"``: time reversal (code 8) or identity with equal probability: the only augmentation
  that is exact on stored latents (the frames are the same, in the other order);
* ``"online"``: every augmentation the grid supports (:func:`lopr_models.data.supported_augmentations`,
  spatial ones included), applied to the OGMs; items then carry ``ogm`` (no ``latent``) and the
  trainer encodes them with the VAE-GAN on the fly (correct for spatial augmentations, slower).

With a ``seed`` the code of item ``i`` in epoch ``e`` is a function of (seed, e, i), so training is
reproducible and resumable. A scene's latents are read once, on first use, and kept in memory as
float32 (4 KiB per 64 x 4 x 4 frame: 1.4 GB for all 850 nuScenes scenes at 20 Hz).

Training serves windows through :class:`lopr_models.data.samplers.StepBatchSampler` (a permutation
per (seed, epoch), indexed by the step) and :class:`WindowBatches`.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from .augment import LOCATIONS, Augmentation, location_one_hot
from .windows import OGMSequenceDataset

__all__ = ["AUGMENT_MODES", "LatentWindowDataset", "WindowBatches", "latent_stats", "collate"]

AUGMENT_MODES = ("none", "reverse", "online")


class LatentWindowDataset(Dataset):
    """Latent windows aligned with :class:`~lopr_models.data.OGMSequenceDataset` (module docstring).

    Args:
        latents: the latent store written by ``lopr encode`` (``None`` only with ``augment="online"``).
        store: its source L-OGM store (for the window index, locations and ground-truth OGMs).
        split, split_kind, scenes, observed, future, rate_hz, window_step, locations: as for
            :class:`~lopr_models.data.OGMSequenceDataset`.
        augment: ``"none"``, ``"reverse"`` or ``"online"``.
        seed: reproducible augmentation draws (see the module docstring).
        ogm: also return the window's OGMs (``ogm`` (T, H, W), same augmentation).
        logvar: also return the stored posterior log-variances (``logvar`` (T, C, S, S)).
        maps, trajectory, cameras: also return the window's ``map`` (T, 3, H, W), ``trajectory``
            (future, 3) and ``pose`` (T, 4, 4), ``camera`` (observed, V, 3, h, w) (LOPR's conditioning;
            ``LOPRConfig.data_flags``), read from the source store through the
            :class:`~lopr_models.data.OGMSequenceDataset` item of the same window with the same
            augmentation (time reversal re-bases the trajectory and takes the new observed frames'
            cameras). These items read the window's OGMs too.
    """

    def __init__(self, latents: str | os.PathLike | None, store: str | os.PathLike, split: str | None = None,
                 split_kind: str = "auto", scenes: Sequence[str] | None = None, observed: int = 5,
                 future: int = 15, rate_hz: float | None = 10.0, window_step: int | None = None,
                 augment: str = "none", seed: int | None = 0, ogm: bool = False, logvar: bool = False,
                 locations: Sequence[str] = LOCATIONS, maps: bool = False, trajectory: bool = False,
                 cameras: bool = False):
        if augment not in AUGMENT_MODES:
            raise ValueError(f"augment must be one of {AUGMENT_MODES}, got {augment!r}")
        if latents is None and augment != "online":
            raise ValueError("a latent store is needed unless augment='online'")
        self.mode = augment
        self.index = OGMSequenceDataset(store, split=split, split_kind=split_kind, scenes=scenes,
                                        observed=observed, future=future, rate_hz=rate_hz,
                                        window_step=window_step, location=True,
                                        augment=True if augment == "online" else False, seed=seed,
                                        locations=locations, maps=maps, trajectory=trajectory, cameras=cameras)
        self.conditioning_modalities = bool(maps or trajectory or cameras)
        self.windows = self.index.windows
        self.observed, self.future, self.length = self.index.observed, self.index.future, self.index.length
        self.seed, self.ogm, self.logvar = seed, bool(ogm), bool(logvar)
        self.grid = self.index.grid
        self.store = Path(store)
        self.latents = Path(latents) if latents is not None else None
        self.scene_names = sorted({name for (_, name) in self.index.scene_info})
        self._cache: dict[tuple[str, str], np.ndarray] = {}
        self._root = None
        self.latent_shape: tuple[int, ...] | None = None
        if self.latents is not None:
            self._check_alignment()

    # ---------------------------------------------------------------------------------------------
    def _latent_root(self):
        if self._root is None:
            from .latent_store import open_latents
            self._root = open_latents(self.latents)
        return self._root

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_root"] = None
        return state

    def _check_alignment(self) -> None:
        from ogmkit.store import SceneReader, open_store

        root = self._latent_root()
        self.latent_shape = tuple(int(v) for v in root.attrs["latent_shape"])
        src = open_store(self.store)
        have = set(root["scenes"].group_keys()) if "scenes" in root else set()
        missing = [s for s in self.scene_names if s not in have]
        if missing:
            raise KeyError(f"{self.latents} has no latents for scene(s) {', '.join(missing)} of {self.store}; "
                           "run `lopr encode` on this store")
        from .latent_store import latent_scene

        for name in self.scene_names:
            g = latent_scene(root, self.latents, name)
            r = SceneReader(src, name, checked=True)       # the window index checked the scene already
            n = int(g.attrs.get("n_frames", -1))
            if n != r.n_frames or g["mu"].shape[0] != r.n_frames:
                raise ValueError(f"{self.latents}: scene {name} has {n} latent frames, the store has "
                                 f"{r.n_frames}: the latents do not belong to this store")
            if n:
                lt, st = g["timestamp"], r.group["timestamp"]
                if int(lt[0]) != int(st[0]) or int(lt[n - 1]) != int(st[n - 1]):
                    raise ValueError(f"{self.latents}: scene {name}'s timestamps differ from the store's: the "
                                     "latents do not belong to this store")

    def scene_latents(self, name: str, key: str = "mu") -> np.ndarray:
        """All latents ``(n_frames, C, S, S)`` float32 of a scene (read once, then cached)."""
        k = (name, key)
        a = self._cache.get(k)
        if a is None:
            from .latent_store import latent_scene

            a = np.asarray(latent_scene(self._latent_root(), self.latents, name)[key][:], dtype=np.float32)
            self._cache[k] = a
        return a

    # ---------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.windows)

    def draw_augmentation(self, index: int, epoch: int = 0) -> Augmentation:
        if self.mode == "none":
            return Augmentation(0)
        if self.mode == "reverse":
            if self.seed is None:
                return Augmentation(8 * int(torch.randint(2, ()).item()))
            return Augmentation(8 * int(np.random.default_rng([self.seed, epoch, index]).integers(2)))
        self.index.set_epoch(epoch)
        return self.index.draw_augmentation(index)

    def __getitem__(self, index: int) -> dict:
        return self.get(index)

    def get(self, index: int, epoch: int = 0, augmentation: Augmentation | int | str | None = None,
            ogm: bool | None = None) -> dict:
        """Item ``index`` with the augmentation drawn for ``epoch`` (or the one given)."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} windows")
        w = self.windows[index]
        aug = self.draw_augmentation(index, epoch) if augmentation is None else Augmentation.of(augmentation)
        if self.mode != "online" and aug.is_spatial:
            raise ValueError(f"augmentation {aug.name!r} is spatial: stored latents cannot be rotated or mirrored "
                             "(use augment='online')")
        want_ogm = self.ogm if ogm is None else bool(ogm)
        out: dict[str, Any] = {}
        if self.mode == "online" or want_ogm or self.conditioning_modalities:
            item = self.index.get(index, augmentation=aug)
            if self.mode == "online" or want_ogm:
                out["ogm"] = item["ogm"]
            out["location"] = item["location"]
            for key in ("map", "trajectory", "pose", "camera"):
                if key in item:
                    out[key] = item[key]
        else:
            out["location"] = torch.from_numpy(location_one_hot(
                self.index.scene_info[(w.store, w.scene)]["location"], self.index.locations))
        if self.mode != "online":
            sl = slice(w.start, w.start + (self.length - 1) * w.stride + 1, w.stride)
            keys = ["mu"] + (["logvar"] if self.logvar else [])
            for key in keys:
                a = self.scene_latents(w.scene, key)[sl]
                if aug.reverse:
                    a = a[::-1]
                out["latent" if key == "mu" else "logvar"] = torch.from_numpy(np.ascontiguousarray(a))
        out["augmentation"] = torch.from_numpy(aug.one_hot())
        out.update(scene=w.scene, start=w.start, stride=w.stride, index=int(index))
        return out

    def __repr__(self) -> str:
        return (f"LatentWindowDataset({len(self)} windows of {self.observed}+{self.future} latent frames from "
                f"{len(self.scene_names)} scenes, augment={self.mode!r})")


class WindowBatches:
    """``fetch(items)``: the collated windows of ``[(index, epoch), ...]`` (the augmentation drawn for
    that epoch); picklable, so DataLoader workers of any start method run it."""

    def __init__(self, dataset: LatentWindowDataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __call__(self, items: list[tuple[int, int]]) -> dict:
        return collate([self.dataset.get(i, epoch=e) for i, e in items])


def collate(items: Sequence[dict]) -> dict:
    """Stack tensors, keep lists of the rest."""
    out: dict[str, Any] = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        out[k] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
    return out


def latent_stats(ds: LatentWindowDataset) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and standard deviation of ``mu`` over every frame of the dataset's scenes."""
    c = ds.latent_shape[0]
    s1 = np.zeros(c, np.float64)
    s2 = np.zeros(c, np.float64)
    n = 0
    for name in ds.scene_names:
        a = ds.scene_latents(name).astype(np.float64)           # (T, C, S, S)
        s1 += a.sum(axis=(0, 2, 3))
        s2 += (a ** 2).sum(axis=(0, 2, 3))
        n += a.shape[0] * a.shape[2] * a.shape[3]
    mean = s1 / max(n, 1)
    std = np.sqrt(np.maximum(s2 / max(n, 1) - mean ** 2, 1e-12))
    return torch.from_numpy(mean.astype(np.float32)), torch.from_numpy(std.astype(np.float32))
