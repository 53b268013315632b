"""Training / evaluation windows over L-OGM stores: a ``torch.utils.data.Dataset`` and the sequence
augmentations of LOPR (mirror, rotations, time reversal).

A *window* is ``T = observed + future`` frames of one scene taken every ``stride`` store frames,
``stride = round(store rate / rate_hz)`` (2 for 10 Hz from nuScenes' 20 Hz sweeps, 1 for Waymo's
10 Hz). The index is the list :attr:`OGMSequenceDataset.windows` of ``Window(store, scene, start,
stride)``; window ``k`` of a scene starts at store frame ``k * window_step`` and uses frames
``start, start + stride, ..., start + (T - 1) * stride``, so a scene of ``n`` frames holds::

    n_windows = floor((n - 1 - (T - 1) * stride) / window_step) + 1     (0 when negative)

windows (``window_step`` in store frames, default ``stride``: one window per frame at ``rate_hz``).
Windows never cross scenes. The *current* frame is the last observed one, index ``observed - 1``.

Each item is a dict (``torch.utils.data.default_collate`` batches it)::

    ogm           (T, H, W)            float32   occupancy probability (0.5 = unknown)
    map           (T, 3, H, W)         uint8     0/1 layers (drivable_area, stop_line, ped_crossing)   [maps=True]
    camera        (observed, V, 3, 224, 224) uint8  the V views (6 for nuScenes) nearest each observed
                                                 frame, via camera_index                        [cameras=True]
    trajectory    (future, 3)          float32   ego positions (x, y, z, m) of the future frames in the
                                                 ego frame of the current frame                  [trajectory=True]
    pose          (T, 4, 4)            float32   every window frame's ego pose in the current frame's
                                                 ego frame (pose[observed - 1] = identity)        [trajectory=True]
    location      (len(locations),)    float32   one-hot over ``locations`` (LOCATIONS by default) [location=True]
    augmentation  (16,)                float32   one-hot augmentation code (always; identity without augment)
    scene         str, start int (store frame of window frame 0), stride int, store int (index into stores)

Reads: each array of the window is read with one strided slice (``a[start:stop:stride]``), so only
the time chunks the window spans are fetched and decoded: a window spanning ``L`` store frames
touches at most ``ceil((L - 1) / 32) + 1`` chunks of :data:`ogmkit.schema.FRAMES_PER_CHUNK` = 32
frames (3 for 5 + 15 frames at stride 2, L = 39; 4 for 5 + 30, L = 69). Cameras are read as the set
of distinct camera frames the observed frames point to (one chunk per camera frame). Stores are
opened lazily in the process that reads (a pid check; zarr handles are dropped when the dataset is
pickled to a DataLoader worker), so ``num_workers > 0`` needs no ``worker_init_fn``.

Augmentations: the 16 codes of :mod:`lopr_models.data.augment` (mirror, rotations, time reversal),
applied consistently to OGMs, maps, trajectory and poses; cameras are *not* transformed (with time
reversal they are the images of the new observed frames), so a model that uses cameras should be
told through the ``augmentation`` one-hot, or trained with spatial augmentations off.
"""
from __future__ import annotations

import math
import os
from typing import Any, NamedTuple, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ogmkit.schema import FRAMES_PER_CHUNK, decode_ogm

from .augment import (LOCATIONS, Augmentation, _check_grid, _rebase, apply_augmentation, location_one_hot,
                      supported_augmentations)
from .index import NoScenesError, StoreIndex

__all__ = ["Window", "NoWindowsError", "OGMSequenceDataset", "stride_for", "windows_in_scene", "chunks_touched"]

# ==================================================================================================
# Windows
# ==================================================================================================

class Window(NamedTuple):
    store: int      #: index into OGMSequenceDataset.stores
    scene: str
    start: int      #: store frame of window frame 0
    stride: int     #: store frames between window frames


class NoWindowsError(NoScenesError):
    """No window of the requested length fits any selected scene."""


def stride_for(scene_rate_hz: float, rate_hz: float | None, tolerance: float = 0.05, where: str = "") -> int:
    """Store frames per output frame: ``round(scene_rate / rate_hz)``; ValueError unless the scene's
    rate is an integer multiple of ``rate_hz`` within ``tolerance`` (relative; measured rates such as
    19.98 Hz count as 20). ``rate_hz=None``: the store's own rate (1)."""
    if rate_hz is None:
        return 1
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    scene_rate_hz = float(scene_rate_hz or 0.0)
    ratio = scene_rate_hz / rate_hz
    k = int(round(ratio))
    if k < 1 or abs(ratio - k) > tolerance * k:
        options = sorted({round(scene_rate_hz / d, 3) for d in range(1, 5) if scene_rate_hz / d > 0})
        raise ValueError(f"{where or 'the store'} is at {scene_rate_hz:g} Hz, which is not an integer multiple "
                         f"of the requested {rate_hz:g} Hz (ratio {ratio:.3f}); rates this scene can give by "
                         f"striding: {', '.join(f'{o:g}' for o in options) or 'none'} Hz")
    return k


def windows_in_scene(n_frames: int, length: int, stride: int, window_step: int) -> int:
    """``floor((n - 1 - (length - 1) * stride) / window_step) + 1``, or 0 when the scene is too short."""
    span = n_frames - 1 - (length - 1) * stride
    return span // window_step + 1 if span >= 0 else 0


def chunks_touched(start: int, length: int, stride: int, chunk: int = FRAMES_PER_CHUNK) -> int:
    """Number of time chunks a window's frames span."""
    last = start + (length - 1) * stride
    return last // chunk - start // chunk + 1


class OGMSequenceDataset(Dataset):
    """Windows of ``observed + future`` L-OGM frames at ``rate_hz`` from one or more stores.

    Args:
        stores: one store path or several (all must have the same grid).
        split: a split name of the manifests (``"train"``, ``"val"``, ``"mini_val"``...) or a path
            to a JSON / text list of scene names; ``None``: every complete scene (or ``scenes``).
        split_kind: manifest family, ``"nuscenes"``, ``"waymo"``, ``"synthetic"`` or ``"auto"`` (the
            store's ``source_kind``; :func:`ogmkit.splits.scenes_of_split` falls back to
            the synthetic manifest).
        scenes: explicit scene names (intersected with the split when both are given).
        observed, future: T_O and T_F (5 + 15; 5 + 30 for extrapolation).
        rate_hz: output frame rate (10: stride 2 on 20 Hz nuScenes stores); ``None``: store rate.
        window_step: store frames between consecutive window starts (default: the stride).
        cameras, maps, trajectory, location: optional modalities (see the module docstring).
        augment: ``False`` (identity), ``True`` (uniform over every code the grid supports) or a
            list of codes / names to draw from uniformly.
        seed: with a seed, the augmentation of item ``i`` is a function of (seed, epoch, i)
            (:meth:`set_epoch`); without one it is drawn from torch's RNG, which DataLoader seeds
            per worker and per epoch.
        locations: the location vocabulary of the one-hot.
        rate_tolerance: relative tolerance of the rate check.
    """

    def __init__(self, stores: str | os.PathLike | Sequence[str | os.PathLike], split: str | None = None,
                 split_kind: str = "auto", scenes: Sequence[str] | None = None, observed: int = 5,
                 future: int = 15, rate_hz: float | None = 10.0, window_step: int | None = None,
                 cameras: bool = False, maps: bool = False, trajectory: bool = False, location: bool = True,
                 augment: bool | Sequence[int | str] = False, seed: int | None = None,
                 locations: Sequence[str] = LOCATIONS, rate_tolerance: float = 0.05):
        for name, v in (("observed", observed), ("future", future)):
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if window_step is not None and (int(window_step) != window_step or window_step < 1):
            raise ValueError(f"window_step must be a positive integer, got {window_step!r}")
        self.observed, self.future = int(observed), int(future)
        self.length = self.observed + self.future
        self.rate_hz = rate_hz
        self.cameras, self.maps, self.trajectory, self.location = bool(cameras), bool(maps), bool(trajectory), \
            bool(location)
        self.locations = tuple(locations)
        self.seed = seed
        self.epoch = 0
        self.split = split
        try:
            self.store_index = StoreIndex.of(stores, split=split, split_kind=split_kind, scenes=scenes)
        except NoScenesError as e:
            raise NoWindowsError(str(e)) from None
        self.stores = self.store_index.stores
        grid = self.store_index.grid

        self.scene_info: dict[tuple[int, str], dict] = {}
        windows: list[Window] = []
        self.skipped: list[str] = []      #: scenes without any window, with the reason
        longest = 0
        for entry in self.store_index.scenes:
            si, name = entry.key
            where = f"scene {name} of {self.stores[si]}"
            for flag, mod in ((self.cameras, "camera"), (self.maps, "map")):
                if flag and not entry.modalities.get(mod):
                    raise ValueError(f"{where} has no {mod} modality; rebuild it with {mod}s or set "
                                     f"{mod}s=False")
            stride = stride_for(entry.rate_hz, rate_hz, rate_tolerance, where)
            n = entry.n_frames
            longest = max(longest, n)
            step = int(window_step) if window_step is not None else stride
            k = windows_in_scene(n, self.length, stride, step)
            self.scene_info[(si, name)] = dict(n_frames=n, stride=stride, rate_hz=entry.rate_hz,
                                               location=entry.location, n_windows=k,
                                               views=len(entry.camera_channels))
            if k == 0:
                self.skipped.append(f"{name}: {n} frames < {(self.length - 1) * stride + 1} needed")
            windows += [Window(si, name, s * step, stride) for s in range(k)]
        self.grid = grid
        if not self.scene_info:
            raise NoWindowsError(f"no scene selected from {', '.join(map(str, self.stores))}"
                                 + (f" by split {split!r}" if split else ""))
        if not windows:
            strides = sorted({v["stride"] for v in self.scene_info.values()})
            need = (self.length - 1) * strides[0] + 1
            raise NoWindowsError(
                f"no window of {self.observed} + {self.future} frames at "
                f"{'the store rate' if rate_hz is None else f'{rate_hz:g} Hz'} ({need} store frames at stride "
                f"{strides[0]}) fits any of the {len(self.scene_info)} selected scenes (longest: {longest} frames)")
        self.windows = windows

        if augment is True:
            self.augmentations = supported_augmentations(grid)
        elif augment is False or augment is None:
            self.augmentations = [0]
        else:
            self.augmentations = [Augmentation.of(x).code for x in augment]
            if not self.augmentations:
                raise ValueError("augment: empty list (use False for no augmentation)")
            for c in self.augmentations:
                _check_grid(Augmentation(c), grid)

    def _scene_arrays(self, store: int, scene: str) -> dict:
        """The scene's zarr arrays this dataset reads (opened once per process by the store index)."""
        names = ("ogm",) + (("ego_pose",) if self.trajectory else ()) + (("map",) if self.maps else ()) \
            + (("camera", "camera_index") if self.cameras else ())
        return self.store_index.cached(("arrays", store, scene, names),
                                       lambda: {n: self.store_index.array((store, scene), n) for n in names})

    # -------------------------------------------------------------------------------- the items
    def __len__(self) -> int:
        return len(self.windows)

    def set_epoch(self, epoch: int) -> None:
        """With ``seed``, changes the augmentation drawn for each item."""
        self.epoch = int(epoch)

    def draw_augmentation(self, index: int) -> Augmentation:
        if len(self.augmentations) == 1:
            return Augmentation(self.augmentations[0])
        if self.seed is not None:
            j = int(np.random.default_rng([self.seed, self.epoch, index]).integers(len(self.augmentations)))
        else:
            j = int(torch.randint(len(self.augmentations), ()).item())
        return Augmentation(self.augmentations[j])

    def windows_per_scene(self) -> dict[str, int]:
        return {name: v["n_windows"] for (_, name), v in self.scene_info.items()}

    def __getitem__(self, index: int) -> dict:
        return self.get(index)

    def get(self, index: int, augmentation: Augmentation | int | str | None = None) -> dict:
        """Item ``index``; ``augmentation`` forces one (else it is drawn, see ``augment``)."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} windows")
        w = self.windows[index]
        aug = self.draw_augmentation(index) if augmentation is None else Augmentation.of(augmentation)
        if augmentation is not None:
            _check_grid(aug, self.grid)
        arrays = self._scene_arrays(w.store, w.scene)
        sl = slice(w.start, w.start + (self.length - 1) * w.stride + 1, w.stride)
        sample: dict[str, Any] = {"ogm": decode_ogm(arrays["ogm"][sl])}
        if self.maps:
            sample["map"] = np.asarray(arrays["map"][sl])
        if self.trajectory:
            poses = np.asarray(arrays["ego_pose"][sl], np.float64)
            rel = _rebase(poses, self.observed - 1)
            sample["pose"] = rel
            sample["trajectory"] = rel[self.observed:, :3, 3]
        sample = apply_augmentation(sample, aug, self.observed)
        if self.cameras:
            cam_index = np.asarray(arrays["camera_index"][sl])               # (T, V)
            frames = np.arange(self.length)
            if aug.reverse:
                frames = frames[::-1]
            sample["camera"] = self._read_cameras(arrays["camera"], cam_index[frames[:self.observed]])
        out: dict[str, Any] = {}
        for k, v in sample.items():
            v = np.ascontiguousarray(v)
            if v.dtype == np.float64:
                v = v.astype(np.float32)
            out[k] = torch.from_numpy(v)
        if self.location:
            out["location"] = torch.from_numpy(
                location_one_hot(self.scene_info[(w.store, w.scene)]["location"], self.locations))
        out["augmentation"] = torch.from_numpy(aug.one_hot())
        out.update(scene=w.scene, start=w.start, stride=w.stride, store=w.store)
        return out

    @staticmethod
    def _read_cameras(cams, idx: np.ndarray) -> np.ndarray:
        """Images ``(T_O, V, 3, h, w)`` for camera indices ``idx`` (T_O, V): one orthogonal read of the
        distinct camera frames, then a gather per view."""
        uniq, inverse = np.unique(idx, return_inverse=True)
        block = np.asarray(cams.get_orthogonal_selection((uniq,)))        # (U, V, 3, h, w)
        inverse = inverse.reshape(idx.shape)
        views = np.arange(idx.shape[1])
        return block[inverse, views[None, :]]

    def __repr__(self) -> str:
        return (f"OGMSequenceDataset({len(self)} windows of {self.observed}+{self.future} frames at "
                f"{self.rate_hz} Hz from {len(self.scene_info)} scenes, augmentations {len(self.augmentations)})")
