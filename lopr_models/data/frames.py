"""Single L-OGM frames for representation learning: a chunk-aligned frame index over one or more
stores, a resumable shuffled batch order, and per-frame spatial augmentation.

Reading frames one by one from a Zarr store would decompress a whole 32-frame time chunk
(:data:`ogmkit.schema.FRAMES_PER_CHUNK`) for every frame. Here the order of an epoch is built from
*chunk groups*: the chunks of all selected scenes are shuffled, cut into groups of
``group_chunks`` chunks, and the frames of each group are shuffled among themselves. Consecutive
batches therefore draw from a few chunks, each of which is read once (uint8, into a small LRU
cache) and decoded only for the frames used.

The order of epoch ``e`` (:func:`frame_order`) is a pure function of ``(seed, e)``; training serves
it through :class:`lopr_models.data.samplers.StepBatchSampler`, so a resumed run continues with
exactly the batches an uninterrupted run would have seen. Batches run on across epoch boundaries.

Augmentations (:func:`augment_frames`) follow the conventions of :mod:`lopr_models.data`:
``mirror`` reverses the columns (y -> -y), ``rot90`` turns ``k`` quarter turns counter-clockwise
(``torch.rot90(x, k, dims=(-2, -1))``, the mirror first); one draw per frame from a
``torch.Generator``.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from .index import NoScenesError, StoreIndex

__all__ = ["FrameDataset", "frame_order", "FrameBatches", "augment_frames", "draw_frame_augmentations", "apply_frame_augmentations",
           "AUGMENT_MODES"]

#: augmentation modes: the set of transforms drawn uniformly per frame.
AUGMENT_MODES = ("none", "mirror", "rot90", "mirror_rot90")


class FrameDataset:
    """Every ``frame_stride``-th frame of the selected scenes of one or more stores.

    Args:
        stores: store path(s) (same grid).
        split: a split name of the manifests or a file of scene names (see
            :class:`~lopr_models.data.index.StoreIndex`); None: all complete scenes.
        scenes: explicit scene names (intersected with the split when both are given).
        frame_stride: take every n-th store frame (1: all 20 Hz nuScenes sweeps).
        cache_chunks: decoded-chunk LRU cache size, in chunks.

    Attributes:
        scenes: list of ``(store index, scene name, n_frames, chunk length)``.
        scene_of, frame_of: per dataset index, the scene (index into :attr:`scenes`) and store frame.
    """

    def __init__(self, stores: str | os.PathLike | Sequence[str | os.PathLike], split: str | None = None,
                 scenes: Sequence[str] | None = None, frame_stride: int = 1, cache_chunks: int = 16):
        if int(frame_stride) != frame_stride or frame_stride < 1:
            raise ValueError(f"frame_stride must be a positive integer, got {frame_stride!r}")
        self.frame_stride = int(frame_stride)
        try:
            self.store_index = StoreIndex.of(stores, split=split, scenes=scenes)
        except NoScenesError as e:
            raise ValueError(f"no frames selected: {e}") from None
        self.stores = self.store_index.stores
        self.scenes: list[tuple[int, str, int, int]] = [
            (e.store, e.name, e.n_frames, e.chunk_frames) for e in self.store_index.scenes]
        grid = self.store_index.grid.to_attr()
        self.grid = grid
        scene_of, frame_of = [], []
        for k, (_, _, n, _) in enumerate(self.scenes):
            f = np.arange(0, n, self.frame_stride, dtype=np.int64)
            scene_of.append(np.full(len(f), k, np.int64))
            frame_of.append(f)
        self.scene_of = np.concatenate(scene_of) if scene_of else np.zeros(0, np.int64)
        self.frame_of = np.concatenate(frame_of) if frame_of else np.zeros(0, np.int64)
        if len(self.frame_of) == 0:
            raise ValueError(f"no frames selected from {', '.join(map(str, self.stores))}"
                             + (f" (split {split!r})" if split else ""))
        self.cache_chunks = int(cache_chunks)
        self._cache: OrderedDict = OrderedDict()

    def __len__(self) -> int:
        return len(self.frame_of)

    def __getstate__(self):  # the decoded-chunk cache is per process
        state = self.__dict__.copy()
        state["_cache"] = OrderedDict()
        return state

    def _array(self, k: int):
        return self.store_index.array(self.store_index.scenes[k], "ogm")

    def chunk_key(self, index: np.ndarray) -> np.ndarray:
        """A unique integer per (scene, time chunk) of the dataset indices."""
        chunk_len = np.array([c for _, _, _, c in self.scenes], np.int64)
        return self.scene_of[index] * (1 << 32) + self.frame_of[index] // chunk_len[self.scene_of[index]]

    def _chunk(self, k: int, c: int) -> np.ndarray:
        key = (k, c)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        chunk_len = self.scenes[k][3]
        data = np.asarray(self._array(k)[c * chunk_len:(c + 1) * chunk_len])  # one chunk, uint8
        self._cache[key] = data
        while len(self._cache) > max(self.cache_chunks, 1):
            self._cache.popitem(last=False)
        return data

    def read(self, index: Sequence[int] | np.ndarray) -> np.ndarray:
        """Frames ``(N, H, W)`` float32 probabilities of the dataset indices, in that order."""
        from ogmkit.schema import decode_ogm

        index = np.asarray(index, np.int64)
        out = None
        for j, i in enumerate(index):
            k, f = int(self.scene_of[i]), int(self.frame_of[i])
            cl = self.scenes[k][3]
            q = self._chunk(k, f // cl)[f % cl]
            if out is None:
                out = np.empty((len(index),) + q.shape, np.float32)
            out[j] = decode_ogm(q)
        return out if out is not None else np.zeros((0, 0, 0), np.float32)

    def locate(self, i: int) -> tuple[str, str, int]:
        """``(store path, scene name, store frame)`` of dataset index ``i``."""
        si, name, _, _ = self.scenes[int(self.scene_of[i])]
        return str(self.stores[si]), name, int(self.frame_of[i])


class frame_order:  # noqa: N801  (used like a function: order = frame_order(ds, seed); order(epoch))
    """``order(epoch)``: every dataset index once, in chunk-grouped shuffled order (module docstring),
    a pure function of ``(seed, epoch)``. ``group_chunks``: chunks whose frames are shuffled together
    (1: chunk by chunk; larger mixes scenes more within a batch at the cost of a larger cache).
    Picklable (DataLoader workers of any start method)."""

    def __init__(self, dataset: FrameDataset, seed: int, group_chunks: int = 8):
        if group_chunks < 1:
            raise ValueError("group_chunks must be >= 1")
        self.n, self.seed, self.group_chunks = len(dataset), int(seed), int(group_chunks)
        uniq, self.inverse = np.unique(dataset.chunk_key(np.arange(self.n)), return_inverse=True)
        self.n_chunks = len(uniq)

    def __call__(self, epoch: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, int(epoch)])
        chunk_perm = rng.permutation(self.n_chunks)
        rank = np.empty(self.n_chunks, np.int64)
        rank[chunk_perm] = np.arange(self.n_chunks)
        group = rank[self.inverse] // self.group_chunks
        tiebreak = rng.permutation(self.n)
        return np.lexsort((tiebreak, group)).astype(np.int64)   # groups in order, shuffled inside


class FrameBatches:
    """``fetch(items)``: the ``(B, 1, H, W)`` float32 frames of ``[(index, epoch), ...]`` (picklable:
    what a DataLoader worker runs)."""

    def __init__(self, dataset: FrameDataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __call__(self, items: list[tuple[int, int]]) -> Tensor:
        return torch.from_numpy(self.dataset.read([i for i, _ in items]))[:, None]


def draw_frame_augmentations(n: int, mode: str, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """The transforms of ``n`` frames: ``(flip, rot)`` long tensors (flip 0/1, rot 0..3), drawn in this
    order from ``generator`` (a CPU generator) or torch's global RNG; zeros for what ``mode`` leaves out."""
    if mode not in AUGMENT_MODES:
        raise ValueError(f"augment must be one of {AUGMENT_MODES}, got {mode!r}")
    zeros = torch.zeros(n, dtype=torch.long)
    if mode == "none" or n == 0:
        return zeros, zeros
    flip = torch.randint(0, 2, (n,), generator=generator) if "mirror" in mode else zeros
    rot = torch.randint(0, 4, (n,), generator=generator) if "rot90" in mode else zeros
    return flip, rot


def apply_frame_augmentations(x: Tensor, flip: Tensor, rot: Tensor) -> Tensor:
    """Mirror (columns reversed) where ``flip``, then ``rot`` quarter turns counter-clockwise, per frame
    of ``x`` (``(B, ..., H, W)``)."""
    if not bool(flip.any()) and not bool(rot.any()):
        return x
    if bool(rot.any()) and x.shape[-1] != x.shape[-2]:
        raise ValueError(f"rot90 needs square frames, got {tuple(x.shape[-2:])}")
    out = []
    for i in range(x.shape[0]):
        xi = x[i]
        if flip[i]:
            xi = xi.flip(-1)
        if rot[i]:
            xi = torch.rot90(xi, int(rot[i]), dims=(-2, -1))
        out.append(xi)
    return torch.stack(out)


def augment_frames(x: Tensor, mode: str, generator: torch.Generator | None = None) -> Tensor:
    """Apply a random transform of ``mode`` to each frame of ``x`` (``(B, ..., H, W)``).

    ``mode``: ``none``, ``mirror`` (columns reversed with probability 1/2), ``rot90`` (k quarter turns
    counter-clockwise, k uniform in 0..3; square grids only) or ``mirror_rot90`` (both, mirror first:
    the 8 symmetries of the square). The draws (:func:`draw_frame_augmentations`) come from
    ``generator`` (a CPU generator) or torch's global RNG.
    """
    if mode in AUGMENT_MODES and "rot90" in mode and x.shape[0] and x.shape[-1] != x.shape[-2]:
        raise ValueError(f"rot90 needs square frames, got {tuple(x.shape[-2:])}")
    flip, rot = draw_frame_augmentations(x.shape[0], mode, generator)
    return apply_frame_augmentations(x, flip, rot)
