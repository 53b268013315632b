"""Scene splits: the manifests shipped with ogmkit (package data, read with :mod:`importlib.resources`
so that an installed wheel has them) and user lists of scene names.

    scenes_of_split("val", "nuscenes")                       # the official nuScenes val scenes
    scenes_of_split("train", "nuscenes", available=names)    # those of a store's scenes, in manifest order
    scenes_of_split("my_scenes.txt", "nuscenes")             # a file: JSON list / {"scenes": [...]} / lines

Manifests are ``ogmkit/manifests/<kind>_splits.json`` (``{"source": ..., "splits": {name: [scene, ...]}}``);
``synthetic_splits.json`` (scene index % 5 == 4 is val) is the fallback of every kind, so synthetic
stores written in the nuScenes format take ``train`` / ``val`` too. ``tools/make_manifests.py`` writes them.
"""
from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Sequence

__all__ = ["scenes_of_split", "manifest_splits", "SplitError"]


class SplitError(ValueError):
    """A split that is neither a file nor a manifest split, or that names none of the given scenes."""


def manifest_splits(kind: str) -> dict[str, list[str]]:
    """The splits of ``<kind>_splits.json`` (empty when ogmkit ships no manifest of that kind)."""
    f = resources.files("ogmkit") / "manifests" / f"{kind}_splits.json"
    if not f.is_file():
        return {}
    return {k: list(v) for k, v in json.loads(f.read_text())["splits"].items()}


def _read_list(path: Path) -> list[str]:
    text = path.read_text()
    if path.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise SplitError(f"{path}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
        names = data if isinstance(data, list) else data.get("scenes") if isinstance(data, dict) else None
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise SplitError(f"{path}: a scene list is a JSON list of names or {{\"scenes\": [names]}}")
        return list(names)
    return [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]


def scenes_of_split(split: str, kind: str, available: Sequence[str] | None = None) -> list[str]:
    """Scene names of a split: a path to a JSON / text list of names, or a split name of the ``kind``
    manifest, then of the synthetic one (the first whose split names scenes of ``available``, when
    given). Raises :class:`SplitError` when nothing matches."""
    p = Path(split)
    if p.is_file():
        names = _read_list(p)
        return [n for n in names if available is None or n in set(available)]
    known: list[str] = []
    for family in dict.fromkeys((kind, "synthetic")):
        splits = manifest_splits(family)
        known += list(splits)
        if split in splits:
            names = splits[split]
            if available is None:
                return names
            have = set(available)
            names = [n for n in names if n in have]
            if names:
                return names
    if split in known:
        raise SplitError(f"split {split!r} names none of the dataset's scenes")
    raise SplitError(f"unknown split {split!r}: not a file, and not one of {sorted(set(known))} "
                     "(ogmkit/manifests/)")
