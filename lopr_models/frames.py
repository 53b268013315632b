"""Single L-OGM frames for representation learning: a chunk-aligned frame index over one or more
stores, a resumable shuffled batch order, and per-frame spatial augmentation.

Reading frames one by one from a Zarr store would decompress a whole 32-frame time chunk
(:data:`ogmkit.schema.FRAMES_PER_CHUNK`) for every frame. Here the order of an epoch is built from
*chunk groups*: the chunks of all selected scenes are shuffled, cut into groups of
``group_chunks`` chunks, and the frames of each group are shuffled among themselves. Consecutive
batches therefore draw from a few chunks, each of which is read once (uint8, into a small LRU
cache) and decoded only for the frames used.

The order of epoch ``e`` is a pure function of ``(seed, e)``; the sampler's state is just
``(epoch, cursor)`` (:meth:`FrameSampler.state_dict`), so a resumed run continues with exactly the
batches an uninterrupted run would have seen. Batches run on across epoch boundaries.

Augmentations (:func:`augment_frames`) follow the conventions of :mod:`lopr_models.data`:
``mirror`` reverses the columns (y -> -y), ``rot90`` turns ``k`` quarter turns counter-clockwise
(``torch.rot90(x, k, dims=(-2, -1))``, the mirror first); one draw per frame from a
``torch.Generator``.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["FrameDataset", "FrameSampler", "augment_frames", "AUGMENT_MODES"]

#: augmentation modes: the set of transforms drawn uniformly per frame.
AUGMENT_MODES = ("none", "mirror", "rot90", "mirror_rot90")


class FrameDataset:
    """Every ``frame_stride``-th frame of the selected scenes of one or more stores.

    Args:
        stores: store path(s) (same grid).
        split: a split name of ``manifests/`` or a file of scene names (see
            :func:`ogmkit.build.load_manifest_scenes`); None: all complete scenes.
        scenes: explicit scene names (intersected with the split when both are given).
        frame_stride: take every n-th store frame (1: all 20 Hz nuScenes sweeps).
        cache_chunks: decoded-chunk LRU cache size, in chunks.

    Attributes:
        scenes: list of ``(store index, scene name, n_frames, chunk length)``.
        scene_of, frame_of: per dataset index, the scene (index into :attr:`scenes`) and store frame.
    """

    def __init__(self, stores: str | os.PathLike | Sequence[str | os.PathLike], split: str | None = None,
                 scenes: Sequence[str] | None = None, frame_stride: int = 1, cache_chunks: int = 16):
        from ogmkit.build import load_manifest_scenes
        from ogmkit.store import complete_scenes, open_store

        if isinstance(stores, (str, os.PathLike)):
            stores = [stores]
        self.stores = [Path(s) for s in stores]
        if not self.stores:
            raise ValueError("no store given")
        if int(frame_stride) != frame_stride or frame_stride < 1:
            raise ValueError(f"frame_stride must be a positive integer, got {frame_stride!r}")
        self.frame_stride = int(frame_stride)
        self._roots = []
        self.scenes: list[tuple[int, str, int, int]] = []
        grid = None
        for si, path in enumerate(self.stores):
            root = open_store(path)
            if grid is None:
                grid = root.attrs["grid"]
            elif root.attrs["grid"] != grid:
                raise ValueError(f"{path} has grid {root.attrs['grid']}, unlike {self.stores[0]}")
            self._roots.append(root)
            available = complete_scenes(path)
            chosen = list(available)
            if split is not None:
                kind = root.attrs.get("source_kind", "nuscenes")
                try:
                    chosen = load_manifest_scenes(split, kind, available)
                except ValueError:
                    if len(self.stores) == 1:
                        raise
                    chosen = []
            if scenes is not None:
                wanted = set(scenes)
                missing = sorted(wanted - set(available))
                if missing and len(self.stores) == 1:
                    raise KeyError(f"scenes not in {path}: {', '.join(missing)} "
                                   f"(scenes: {', '.join(available) or 'none'})")
                chosen = [s for s in chosen if s in wanted]
            for name in chosen:
                arr = root[f"scenes/{name}"]["ogm"]
                self.scenes.append((si, name, int(arr.shape[0]), int(arr.chunks[0])))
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
        self._arrays: dict = {}

    def __len__(self) -> int:
        return len(self.frame_of)

    def __getstate__(self):  # zarr handles are re-opened in another process
        state = self.__dict__.copy()
        state["_roots"], state["_arrays"], state["_cache"] = None, {}, OrderedDict()
        return state

    def _array(self, k: int):
        a = self._arrays.get(k)
        if a is None:
            if self._roots is None:
                from ogmkit.store import open_store
                self._roots = [open_store(p) for p in self.stores]
            si, name, _, _ = self.scenes[k]
            a = self._arrays[k] = self._roots[si][f"scenes/{name}"]["ogm"]
        return a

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


class FrameSampler:
    """Endless stream of batches of dataset indices in chunk-grouped shuffled order.

    Args:
        dataset: the :class:`FrameDataset`.
        batch_size: frames per batch.
        seed: the order of epoch ``e`` depends only on ``(seed, e)``.
        group_chunks: chunks whose frames are shuffled together (1: chunk by chunk; larger mixes
            scenes more within a batch at the cost of a larger cache).
        shuffle: False gives the dataset order (for evaluation).
    """

    def __init__(self, dataset: FrameDataset, batch_size: int, seed: int = 0, group_chunks: int = 8,
                 shuffle: bool = True):
        if batch_size < 1 or group_chunks < 1:
            raise ValueError("batch_size and group_chunks must be >= 1")
        self.dataset, self.batch_size, self.seed = dataset, int(batch_size), int(seed)
        self.group_chunks, self.shuffle = int(group_chunks), bool(shuffle)
        self.epoch, self.cursor = 0, 0
        self._order_epoch, self._order = None, None

    def epoch_order(self, epoch: int) -> np.ndarray:
        """All dataset indices of epoch ``epoch``, in the order they are served."""
        n = len(self.dataset)
        if not self.shuffle:
            return np.arange(n, dtype=np.int64)
        rng = np.random.default_rng([self.seed, epoch])
        keys = self.dataset.chunk_key(np.arange(n))
        uniq, inverse = np.unique(keys, return_inverse=True)
        chunk_perm = rng.permutation(len(uniq))
        rank = np.empty(len(uniq), np.int64)
        rank[chunk_perm] = np.arange(len(uniq))
        group = rank[inverse] // self.group_chunks
        tiebreak = rng.permutation(n)
        return np.lexsort((tiebreak, group)).astype(np.int64)   # groups in order, shuffled inside

    def _current(self) -> np.ndarray:
        if self._order_epoch != self.epoch:
            self._order, self._order_epoch = self.epoch_order(self.epoch), self.epoch
        return self._order

    def next_indices(self) -> np.ndarray:
        out = []
        need = self.batch_size
        while need:
            order = self._current()
            take = order[self.cursor:self.cursor + need]
            out.append(take)
            need -= len(take)
            self.cursor += len(take)
            if self.cursor >= len(order):
                self.epoch, self.cursor = self.epoch + 1, 0
        return np.concatenate(out)

    def next_batch(self) -> np.ndarray:
        """The next ``(batch_size, H, W)`` float32 frames."""
        return self.dataset.read(self.next_indices())

    def state_dict(self) -> dict:
        return {"epoch": int(self.epoch), "cursor": int(self.cursor), "seed": self.seed,
                "batch_size": self.batch_size, "group_chunks": self.group_chunks, "n": len(self.dataset)}

    def load_state_dict(self, state: dict) -> None:
        now = {"seed": self.seed, "group_chunks": self.group_chunks, "n": len(self.dataset)}
        for k, v in now.items():
            if k in state and int(state[k]) != v:
                what = "number of frames" if k == "n" else k
                raise ValueError(f"cannot resume the data order: {what} was {int(state[k])}, now {v} "
                                 "(resume needs the same data, seed and group_chunks)")
        self.epoch, self.cursor = int(state["epoch"]), int(state["cursor"])


def augment_frames(x: Tensor, mode: str, generator: torch.Generator | None = None) -> Tensor:
    """Apply a random transform of ``mode`` to each frame of ``x`` (``(B, ..., H, W)``).

    ``mode``: ``none``, ``mirror`` (columns reversed with probability 1/2), ``rot90`` (k quarter turns
    counter-clockwise, k uniform in 0..3; square grids only) or ``mirror_rot90`` (both, mirror first:
    the 8 symmetries of the square). The draws come from ``generator`` (a CPU generator) or torch's
    global RNG.
    """
    if mode not in AUGMENT_MODES:
        raise ValueError(f"augment must be one of {AUGMENT_MODES}, got {mode!r}")
    if mode == "none" or x.shape[0] == 0:
        return x
    b = x.shape[0]
    flip = torch.randint(0, 2, (b,), generator=generator) if "mirror" in mode else torch.zeros(b, dtype=torch.long)
    rot = torch.randint(0, 4, (b,), generator=generator) if "rot90" in mode else torch.zeros(b, dtype=torch.long)
    if "rot90" in mode and x.shape[-1] != x.shape[-2]:
        raise ValueError(f"rot90 needs square frames, got {tuple(x.shape[-2:])}")
    out = []
    for i in range(b):
        xi = x[i]
        if flip[i]:
            xi = xi.flip(-1)
        if rot[i]:
            xi = torch.rot90(xi, int(rot[i]), dims=(-2, -1))
        out.append(xi)
    return torch.stack(out)
