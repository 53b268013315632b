"""The sequence augmentations of LOPR (mirror, rotations, time reversal) and the location one-hot.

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

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from ogmkit.grid import GridSpec

__all__ = [
    "LOCATIONS", "NUM_AUGMENTATIONS", "AUGMENTATIONS", "Augmentation", "supported_augmentations",
    "augment_grids", "invert_grids", "augment_points", "invert_points", "augment_poses", "invert_poses",
    "apply_augmentation", "invert_augmentation", "location_one_hot",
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
