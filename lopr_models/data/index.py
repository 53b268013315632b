"""One index over one or more L-OGM stores: opened and checked once, the common grid, the scenes a
split selects and each scene's attributes. Every dataset of :mod:`lopr_models.data` is built on it.

    index = StoreIndex(["train.zarr"], split="train")
    index.grid                     # ogmkit.grid.GridSpec shared by all stores
    [s.name for s in index.scenes] # the selected complete scenes, in store then manifest order
    index.array(s, "ogm")          # a zarr array of a scene, opened once per process

Split selection (:func:`ogmkit.splits.scenes_of_split`) is done here and nowhere else: a split name of
the store's manifest family (``split_kind="auto"``: the store's ``source_kind``), or a file of scene
names; ``scenes`` narrows the choice to explicit names. With several stores a split that names none of
one store's scenes selects nothing there (another store may hold them).

Handles are per process: the index can be pickled to DataLoader workers, which reopen the stores.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ogmkit.grid import GridSpec

__all__ = ["SceneEntry", "StoreIndex", "NoScenesError"]


class NoScenesError(ValueError):
    """The stores, split and scene list select no scene."""


@dataclass(frozen=True)
class SceneEntry:
    """A selected scene: its store (index into :attr:`StoreIndex.stores`), name and attributes."""

    store: int
    name: str
    n_frames: int
    rate_hz: float
    location: str | None
    chunk_frames: int                       #: frames per time chunk of its ``ogm`` array
    modalities: dict = field(default_factory=dict)
    camera_channels: tuple[str, ...] = ()
    attrs: dict = field(default_factory=dict, repr=False)

    @property
    def key(self) -> tuple[int, str]:
        return (self.store, self.name)


class StoreIndex:
    """Stores, grid, split and scenes (see the module docstring).

    Args:
        stores: one store path or several (same grid).
        split: a split name or a file of scene names; None: every complete scene.
        split_kind: manifest family (``nuscenes``, ``waymo``, ``synthetic``) or ``auto``.
        scenes: explicit scene names (intersected with the split when both are given); with one
            store, a name it lacks is a ``KeyError``.
    """

    def __init__(self, stores: str | os.PathLike | Sequence[str | os.PathLike], split: str | None = None,
                 split_kind: str = "auto", scenes: Sequence[str] | None = None):
        from ogmkit.splits import SplitError, scenes_of_split
        from ogmkit.store import list_scenes, open_store

        if isinstance(stores, (str, os.PathLike)):
            stores = [stores]
        self.stores = [Path(s) for s in stores]
        if not self.stores:
            raise ValueError("no store given")
        self.split, self.split_kind = split, split_kind
        self.requested_scenes = list(scenes) if scenes is not None else None
        self.grid: GridSpec | None = None
        self.root_attrs: list[dict] = []
        self.scenes: list[SceneEntry] = []
        for si, path in enumerate(self.stores):
            root = open_store(path)                       # checks the schema; the handle is not kept
            attrs = dict(root.attrs)
            g = GridSpec.from_attr(attrs["grid"])
            if self.grid is None:
                self.grid = g
            elif g.to_attr() != self.grid.to_attr():
                raise ValueError(f"{path} has grid {g.to_attr()}, unlike {self.stores[0]} ({self.grid.to_attr()})")
            self.root_attrs.append(attrs)
            available = list_scenes(path)
            chosen = list(available)
            if split is not None:
                kind = attrs.get("source_kind", "nuscenes") if split_kind == "auto" else split_kind
                try:
                    chosen = scenes_of_split(split, kind, available)
                except SplitError as e:
                    if "names none" in str(e) and len(self.stores) > 1:
                        chosen = []
                    else:
                        raise ValueError(f"{path}: {e}") from None
            if scenes is not None:
                missing = [s for s in scenes if s not in available]
                if missing and len(self.stores) == 1:
                    raise KeyError(f"scenes not in {path}: {', '.join(missing)} "
                                   f"(scenes: {', '.join(available) or 'none'})")
                wanted = set(scenes)
                chosen = [s for s in chosen if s in wanted]
            self.scenes += [self._entry(si, path, name, g.shape) for name in chosen]
        if not self.scenes:
            raise NoScenesError(f"no scene selected from {', '.join(map(str, self.stores))}"
                                + (f" by split {split!r}" if split else ""))
        self._handles: dict = {}
        self._pid: int | None = None

    @staticmethod
    def _entry(si: int, path: Path, name: str, grid_shape: tuple) -> SceneEntry:
        """The scene's entry, after checking it from metadata (schema, lengths, manifest)."""
        from ogmkit.store import check_scene

        a, arrays = check_scene(path, name, grid_shape)
        chunks = arrays["ogm"].get("chunk_grid", {}).get("configuration", {}).get("chunk_shape", [0])
        return SceneEntry(store=si, name=name, n_frames=int(a["n_frames"]), rate_hz=float(a.get("rate_hz") or 0.0),
                          location=a.get("location"), chunk_frames=int(chunks[0]) or 1,
                          modalities=dict(a.get("modalities") or {}),
                          camera_channels=tuple(a.get("camera_channels") or ()), attrs=a)

    @classmethod
    def of(cls, stores: "StoreIndex | str | os.PathLike | Sequence", **kwargs: Any) -> "StoreIndex":
        """``stores`` itself when it is an index (``kwargs`` must then be empty or agree), else a new one."""
        if isinstance(stores, StoreIndex):
            asked = {k: v for k, v in kwargs.items() if v is not None and k != "split_kind"}
            have = {"split": stores.split, "scenes": stores.requested_scenes}
            clash = {k: v for k, v in asked.items() if have.get(k) != (list(v) if k == "scenes" else v)}
            if clash:
                raise ValueError(f"an existing StoreIndex was given with other selection arguments {clash}")
            return stores
        return cls(stores, **kwargs)

    # ------------------------------------------------------------------------------------- access
    @property
    def scene_names(self) -> list[str]:
        return [s.name for s in self.scenes]

    def source_kind(self, store: int = 0) -> str:
        return self.root_attrs[store].get("source_kind", "nuscenes")

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_handles"], state["_pid"] = {}, None
        return state

    def root(self, store: int):
        """The zarr group of store ``store``, opened once per process."""
        if self._pid != os.getpid():
            self._handles, self._pid = {}, os.getpid()
        key = ("root", store)
        if key not in self._handles:
            from ogmkit.store import open_store
            self._handles[key] = open_store(self.stores[store])
        return self._handles[key]

    def cached(self, key: tuple, make):
        """``make()``, computed once per process and key (for handles derived from the arrays)."""
        if self._pid != os.getpid():
            self._handles, self._pid = {}, os.getpid()
        if key not in self._handles:
            self._handles[key] = make()
        return self._handles[key]

    def array(self, scene: SceneEntry | tuple[int, str], name: str):
        """Array ``name`` (``ogm``, ``ego_pose``, ``map``, ``camera``...) of a scene, opened once per
        process, read through :class:`ogmkit.integrity.CheckedArray` (absent or corrupt chunks raise)."""
        store, scene_name = scene.key if isinstance(scene, SceneEntry) else scene
        root = self.root(store)                            # resets the handles in a new process
        key = (store, scene_name, name)
        if key not in self._handles:
            from ogmkit.store import checked_group

            self._handles[key] = checked_group(root, scene_name, self.source_kind(store))[name]
        return self._handles[key]

    def __len__(self) -> int:
        return len(self.scenes)

    def __repr__(self) -> str:
        return (f"StoreIndex({len(self.scenes)} scenes from {len(self.stores)} store(s)"
                + (f", split {self.split!r}" if self.split else "") + ")")
