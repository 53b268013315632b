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

Augmentations (:class:`Augmentation`, code ``c`` in 0..15, one-hot of length 16)::

    c = 8 * reverse + 4 * mirror + rot

    rot      0..3: ``rot`` quarter turns counter-clockwise in the ego frame about the grid centre
             ((x, y) -> (-y, x) per turn: forward becomes left), i.e. ``np.rot90(grid, rot)`` on the
             (y, x) image axes;
    mirror   0/1: left-right mirror, y -> -y (columns reversed), applied *before* the rotation;
    reverse  0/1: time reversal of the whole window (frame i <- frame T - 1 - i). The observed part
             then is the last ``observed`` frames of the original, backwards, and the trajectory is
             recomputed from the poses relative to the new current frame (the ego drives backwards).

    code  name              code  name
    0     identity          8     reverse
    1     rot90             9     reverse+rot90
    2     rot180            10    reverse+rot180
    3     rot270            11    reverse+rot270
    4     mirror            12    reverse+mirror
    5     mirror+rot90      13    reverse+mirror+rot90
    6     mirror+rot180     14    reverse+mirror+rot180
    7     mirror+rot270     15    reverse+mirror+rot270

The spatial part is the linear map ``M = R^rot F^mirror`` of ego (x, y) about the grid centre, which
must be the ego origin: mirror needs a grid centred in y, rotations a centred grid, and 90 / 270
degree turns a square one (:func:`supported_augmentations`). It is applied consistently: OGM and map
rasters are flipped / rotated, trajectory points are mapped ``p -> M p``, poses conjugated ``P -> M P
M^-1`` (still rigid), so a trajectory point lands in the augmented grid's cell that holds what the
original cell held. Cameras are *not* transformed (mirroring a camera image would need its views
swapped and re-projected); with time reversal they are the images of the new observed frames. A
model that uses cameras should be told through the ``augmentation`` one-hot, or trained with
spatial augmentations off. :func:`invert_augmentation` undoes :func:`apply_augmentation` exactly.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ogmkit.grid import GridSpec
from ogmkit.schema import FRAMES_PER_CHUNK, decode_ogm

__all__ = [
    "LOCATIONS", "NUM_AUGMENTATIONS", "AUGMENTATIONS", "Augmentation", "supported_augmentations",
    "augment_grids", "invert_grids", "augment_points", "invert_points", "augment_poses", "invert_poses",
    "apply_augmentation", "invert_augmentation", "location_one_hot",
    "Window", "NoWindowsError", "OGMSequenceDataset", "stride_for", "windows_in_scene", "chunks_touched",
    "worker_init_fn",
]

#: Fixed location vocabulary of the one-hot: the four nuScenes map names first, then the Waymo Open
#: Dataset v2 locations, then "other" for anything else (including Waymo's "location_other").
LOCATIONS: tuple[str, ...] = (
    "boston-seaport", "singapore-onenorth", "singapore-queenstown", "singapore-hollandvillage",
    "location_sf", "location_phx", "location_mtv", "location_la", "location_det", "location_sea",
    "location_chd", "other",
)


def location_one_hot(location: str | None, locations: Sequence[str] = LOCATIONS) -> np.ndarray:
    """float32 one-hot of ``location`` over ``locations``; unknown names go to ``"other"`` when the
    vocabulary has it, else raise ValueError."""
    v = np.zeros(len(locations), np.float32)
    loc = str(location or "")
    if loc in locations:
        v[list(locations).index(loc)] = 1
    elif "other" in locations:
        v[list(locations).index("other")] = 1
    else:
        raise ValueError(f"location {loc!r} is not in the vocabulary {list(locations)}")
    return v


# ==================================================================================================
# Augmentations
# ==================================================================================================

NUM_AUGMENTATIONS = 16


def _aug_name(code: int) -> str:
    rot, mirror, reverse = code % 4, (code // 4) % 2, code // 8
    parts = (["reverse"] if reverse else []) + (["mirror"] if mirror else []) + ([f"rot{90 * rot}"] if rot else [])
    return "+".join(parts) or "identity"


#: Names of the 16 codes, index = code.
AUGMENTATIONS: tuple[str, ...] = tuple(_aug_name(c) for c in range(NUM_AUGMENTATIONS))


@dataclass(frozen=True)
class Augmentation:
    """One element of (dihedral group D4) x (time reversal); see the module docstring for the codes."""

    code: int

    def __post_init__(self):
        if isinstance(self.code, bool) or not 0 <= int(self.code) < NUM_AUGMENTATIONS:
            raise ValueError(f"augmentation code must be in 0..{NUM_AUGMENTATIONS - 1}, got {self.code!r}")
        object.__setattr__(self, "code", int(self.code))

    @classmethod
    def of(cls, aug: "Augmentation | int | str") -> "Augmentation":
        """From an Augmentation, a code or a name (``"mirror+rot90"``, ``"reverse"``)."""
        if isinstance(aug, Augmentation):
            return aug
        if isinstance(aug, str):
            if aug not in AUGMENTATIONS:
                raise ValueError(f"unknown augmentation {aug!r}; known: {', '.join(AUGMENTATIONS)}")
            return cls(AUGMENTATIONS.index(aug))
        if isinstance(aug, (int, np.integer)) and not isinstance(aug, bool):
            return cls(int(aug))
        raise TypeError(f"an augmentation is a code, a name or an Augmentation, got {type(aug).__name__}")

    @classmethod
    def from_parts(cls, rot: int = 0, mirror: bool = False, reverse: bool = False) -> "Augmentation":
        return cls(8 * int(bool(reverse)) + 4 * int(bool(mirror)) + int(rot) % 4)

    @classmethod
    def from_one_hot(cls, v: Any) -> "Augmentation":
        a = np.asarray(v.detach().cpu() if isinstance(v, torch.Tensor) else v)
        if a.shape != (NUM_AUGMENTATIONS,):
            raise ValueError(f"expected a one-hot vector of length {NUM_AUGMENTATIONS}, got shape {a.shape}")
        return cls(int(np.argmax(a)))

    @property
    def rot(self) -> int:
        return self.code % 4

    @property
    def mirror(self) -> bool:
        return bool((self.code // 4) % 2)

    @property
    def reverse(self) -> bool:
        return bool(self.code // 8)

    @property
    def name(self) -> str:
        return AUGMENTATIONS[self.code]

    @property
    def is_spatial(self) -> bool:
        return self.rot != 0 or self.mirror

    def one_hot(self) -> np.ndarray:
        v = np.zeros(NUM_AUGMENTATIONS, np.float32)
        v[self.code] = 1
        return v

    def matrix(self) -> np.ndarray:
        """The 2 x 2 linear map ``M = R^rot F^mirror`` of ego (x, y)."""
        f = np.diag([1.0, -1.0]) if self.mirror else np.eye(2)
        r = np.array([[0.0, -1.0], [1.0, 0.0]])
        return np.linalg.matrix_power(r, self.rot) @ f

    def matrix4(self) -> np.ndarray:
        """``M`` as a 4 x 4 homogeneous transform of (x, y, z) (z unchanged)."""
        m = np.eye(4)
        m[:2, :2] = self.matrix()
        return m

    def __repr__(self) -> str:
        return f"Augmentation({self.code}: {self.name})"


def supported_augmentations(grid: GridSpec) -> list[int]:
    """Codes whose spatial part maps ``grid`` onto itself about the ego origin."""
    ox, oy = grid.ego_offset_m
    H, W = grid.shape
    out = []
    for c in range(NUM_AUGMENTATIONS):
        a = Augmentation(c)
        if a.mirror and abs(oy) > 1e-9:
            continue
        if a.rot in (1, 3) and (H != W or abs(ox) > 1e-9 or abs(oy) > 1e-9):
            continue
        if a.rot == 2 and (abs(ox) > 1e-9 or abs(oy) > 1e-9):
            continue
        out.append(c)
    return out


def _check_grid(aug: Augmentation, grid: GridSpec | None) -> None:
    if grid is not None and aug.code not in supported_augmentations(grid):
        raise ValueError(f"augmentation {aug.name!r} does not map the grid {grid.shape} with ego offset "
                         f"{grid.ego_offset_m} onto itself (mirror needs a grid centred in y, rotations a "
                         "centred grid, 90/270 degrees a square one)")


# -- array helpers working on NumPy arrays and torch tensors alike ----------------------------------

def _flip(x, axis: int):
    return torch.flip(x, dims=(axis,)) if isinstance(x, torch.Tensor) else np.flip(x, axis=axis)


def _rot90(x, k: int):
    if k % 4 == 0:
        return x
    if isinstance(x, torch.Tensor):
        return torch.rot90(x, k, dims=(-2, -1))
    return np.rot90(x, k, axes=(-2, -1))


def _const(m: np.ndarray, like):
    if isinstance(like, torch.Tensor):
        return torch.as_tensor(m, dtype=like.dtype, device=like.device)
    return m.astype(like.dtype if np.issubdtype(like.dtype, np.floating) else np.float64)


def _inv(x):
    return torch.linalg.inv(x) if isinstance(x, torch.Tensor) else np.linalg.inv(x)


def _contig(x):
    return x.contiguous() if isinstance(x, torch.Tensor) else np.ascontiguousarray(x)


def augment_grids(x, aug, time_axis: int | None = -3, grid: GridSpec | None = None):
    """Apply ``aug`` to rasters ``x`` whose last two axes are (y, x) grid rows and columns.

    ``time_axis``: the axis reversed by time reversal (``-3`` for OGMs ``(..., T, H, W)``, ``-4`` for
    maps ``(..., T, L, H, W)``); ``None`` for single frames (time reversal then does nothing).
    NumPy arrays or torch tensors; returns a contiguous copy.
    """
    a = Augmentation.of(aug)
    _check_grid(a, grid)
    if a.reverse and time_axis is not None:
        x = _flip(x, time_axis)
    if a.mirror:
        x = _flip(x, -1)
    x = _rot90(x, a.rot)
    return _contig(x)


def invert_grids(x, aug, time_axis: int | None = -3, grid: GridSpec | None = None):
    """Undo :func:`augment_grids`."""
    a = Augmentation.of(aug)
    _check_grid(a, grid)
    x = _rot90(x, -a.rot)
    if a.mirror:
        x = _flip(x, -1)
    if a.reverse and time_axis is not None:
        x = _flip(x, time_axis)
    return _contig(x)


def augment_points(p, aug):
    """Map ego points ``p`` (``(..., 2)`` or ``(..., 3)``, metres) by the spatial part ``M`` of ``aug``
    (z unchanged). Time reversal does not act on points (see :func:`apply_augmentation`)."""
    a = Augmentation.of(aug)
    m = _const(a.matrix(), p)
    out = p.clone() if isinstance(p, torch.Tensor) else np.array(p, copy=True)
    out[..., :2] = p[..., :2] @ m.T
    return out


def invert_points(p, aug):
    """Undo :func:`augment_points`."""
    a = Augmentation.of(aug)
    m = _const(a.matrix().T, p)  # orthogonal: inverse = transpose
    out = p.clone() if isinstance(p, torch.Tensor) else np.array(p, copy=True)
    out[..., :2] = p[..., :2] @ m.T
    return out


def _rebase(pose, current: int):
    """Express poses ``(..., T, 4, 4)`` in the frame of ``pose[..., current]``."""
    return _inv(pose[..., current:current + 1, :, :]) @ pose


def augment_poses(pose, aug, observed: int):
    """Apply ``aug`` to relative poses ``(..., T, 4, 4)`` (any common frame; returned in the frame of
    the new current frame ``observed - 1``): time reversal reverses and re-bases them, the spatial part
    conjugates them, ``P -> M P M^-1``."""
    a = Augmentation.of(aug)
    if a.reverse:
        pose = _rebase(_flip(pose, -3), observed - 1)
    if a.is_spatial:
        m = _const(a.matrix4(), pose)
        pose = m @ pose @ m.T
    return _contig(pose)


def invert_poses(pose, aug, observed: int):
    """Undo :func:`augment_poses` (the result is in the frame of the original current frame)."""
    a = Augmentation.of(aug)
    if a.is_spatial:
        m = _const(a.matrix4(), pose)
        pose = m.T @ pose @ m
    if a.reverse:
        pose = _rebase(_flip(pose, -3), observed - 1)
    return _contig(pose)


def _sample_op(sample: dict, aug, observed: int, grid: GridSpec | None, forward: bool) -> dict:
    a = Augmentation.of(aug)
    _check_grid(a, grid)
    out = dict(sample)
    g = augment_grids if forward else invert_grids
    if "ogm" in sample:
        out["ogm"] = g(sample["ogm"], a, time_axis=-3)
    if "map" in sample:
        out["map"] = g(sample["map"], a, time_axis=-4)
    if "pose" in sample:
        out["pose"] = (augment_poses if forward else invert_poses)(sample["pose"], a, observed)
        if "trajectory" in sample:
            out["trajectory"] = _contig(out["pose"][..., observed:, :3, 3])
    elif "trajectory" in sample:
        if a.reverse:
            raise ValueError("time reversal of a trajectory needs the window's poses: pass 'pose' too")
        out["trajectory"] = (augment_points if forward else invert_points)(sample["trajectory"], a)
    if "augmentation" in sample:
        out["augmentation"] = _const(Augmentation(a.code if forward else 0).one_hot(), sample["augmentation"])
    return out


def apply_augmentation(sample: dict, aug, observed: int, grid: GridSpec | None = None) -> dict:
    """Apply ``aug`` consistently to the entries of a (possibly batched) sample dict.

    Keys acted on (others are copied): ``ogm`` (..., T, H, W), ``map`` (..., T, L, H, W), ``pose``
    (..., T, 4, 4) relative poses, ``trajectory`` (..., T_F, 3) (recomputed from ``pose`` when present,
    which time reversal needs), ``augmentation`` (set to the one-hot of ``aug``; it should be identity
    on input). ``camera`` is left as it is. ``grid`` (optional) checks that ``aug`` suits the grid.
    """
    return _sample_op(sample, aug, observed, grid, forward=True)


def invert_augmentation(sample: dict, aug, observed: int, grid: GridSpec | None = None) -> dict:
    """Undo :func:`apply_augmentation` (``augmentation`` goes back to identity). Use it on model
    outputs, too: ``invert_grids(pred, aug)`` on ``(B, K, T, H, W)`` forecasts of an augmented input."""
    return _sample_op(sample, aug, observed, grid, forward=False)


# ==================================================================================================
# Windows
# ==================================================================================================

class Window(NamedTuple):
    store: int      #: index into OGMSequenceDataset.stores
    scene: str
    start: int      #: store frame of window frame 0
    stride: int     #: store frames between window frames


class NoWindowsError(ValueError):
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


def _scene_attrs(store: Path, name: str) -> dict:
    return json.loads((store / "scenes" / name / "zarr.json").read_text()).get("attributes", {})


def worker_init_fn(worker_id: int) -> None:  # noqa: ARG001
    """Optional: reset the dataset's store handles in a DataLoader worker. Not needed (the dataset
    checks the process id), kept for code that passes one."""
    info = torch.utils.data.get_worker_info()
    if info is not None and isinstance(info.dataset, OGMSequenceDataset):
        info.dataset._reset_handles()


class OGMSequenceDataset(Dataset):
    """Windows of ``observed + future`` L-OGM frames at ``rate_hz`` from one or more stores.

    Args:
        stores: one store path or several (all must have the same grid).
        split: a split name of the manifests (``"train"``, ``"val"``, ``"mini_val"``...) or a path
            to a JSON / text list of scene names; ``None``: every complete scene (or ``scenes``).
        split_kind: manifest family, ``"nuscenes"``, ``"waymo"``, ``"synthetic"`` or ``"auto"`` (the
            store's ``source_kind``; :func:`ogmkit.build.load_manifest_scenes` falls back to
            ``manifests/synthetic_splits.json``).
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
        from ogmkit.build import load_manifest_scenes
        from ogmkit.store import complete_scenes, open_store

        if isinstance(stores, (str, os.PathLike)):
            stores = [stores]
        self.stores = [Path(s) for s in stores]
        if not self.stores:
            raise ValueError("no store given")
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

        grid = None
        self.scene_info: dict[tuple[int, str], dict] = {}
        windows: list[Window] = []
        self.skipped: list[str] = []      #: scenes without any window, with the reason
        longest = 0
        for si, path in enumerate(self.stores):
            root = open_store(path)       # checks the schema; the handle is not kept
            g = GridSpec.from_attr(root.attrs["grid"])
            if grid is None:
                grid = g
            elif g.to_attr() != grid.to_attr():
                raise ValueError(f"{path} has grid {g.to_attr()}, unlike {self.stores[0]} ({grid.to_attr()})")
            available = complete_scenes(path)
            chosen = list(available)
            if split is not None:
                kind = root.attrs.get("source_kind", "nuscenes") if split_kind == "auto" else split_kind
                try:
                    chosen = load_manifest_scenes(split, kind, available)
                except ValueError as e:
                    if "names none" in str(e) and len(self.stores) > 1:
                        chosen = []   # another store may hold the split's scenes
                    else:
                        raise ValueError(f"{path}: {e}") from None
            if scenes is not None:
                missing = [s for s in scenes if s not in available]
                if missing and len(self.stores) == 1:
                    raise KeyError(f"scenes not in {path}: {', '.join(missing)} (scenes: {', '.join(available)})")
                chosen = [s for s in chosen if s in set(scenes)]
            for name in chosen:
                a = _scene_attrs(path, name)
                where = f"scene {name} of {path}"
                mods = a.get("modalities", {})
                for flag, mod in ((self.cameras, "camera"), (self.maps, "map")):
                    if flag and not mods.get(mod):
                        raise ValueError(f"{where} has no {mod} modality; rebuild it with {mod}s or set "
                                         f"{mod}s=False")
                stride = stride_for(a.get("rate_hz", 0.0), rate_hz, rate_tolerance, where)
                n = int(a["n_frames"])
                longest = max(longest, n)
                step = int(window_step) if window_step is not None else stride
                k = windows_in_scene(n, self.length, stride, step)
                self.scene_info[(si, name)] = dict(n_frames=n, stride=stride, rate_hz=a.get("rate_hz"),
                                                   location=a.get("location"), n_windows=k,
                                                   views=len(a.get("camera_channels") or []))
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
        self._handles: dict = {}
        self._pid: int | None = None

    # ------------------------------------------------------------------------------------ handles
    def _reset_handles(self) -> None:
        self._handles = {}
        self._pid = os.getpid()

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_handles"] = {}
        state["_pid"] = None
        return state

    def _scene_arrays(self, store: int, scene: str) -> dict:
        """The scene's zarr arrays, opened once per process."""
        if self._pid != os.getpid():
            self._reset_handles()
        key = (store, scene)
        arrays = self._handles.get(key)
        if arrays is None:
            rkey = ("root", store)
            if rkey not in self._handles:
                from ogmkit.store import open_store
                self._handles[rkey] = open_store(self.stores[store])
            grp = self._handles[rkey][f"scenes/{scene}"]
            names = ["ogm"] + (["ego_pose"] if self.trajectory else []) + (["map"] if self.maps else []) \
                + (["camera", "camera_index"] if self.cameras else [])
            arrays = {n: grp[n] for n in names}
            self._handles[key] = arrays
        return arrays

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
