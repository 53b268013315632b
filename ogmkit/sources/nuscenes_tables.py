"""The nuScenes tables a build reads, indexed by token, without the devkit.

A build needs seven of a version's thirteen tables: ``scene``, ``log``, ``sample``, ``sample_data``,
``ego_pose``, ``calibrated_sensor`` and ``sensor``. The devkit's ``NuScenes`` loads all of them,
annotations included (``sample_annotation`` and ``instance`` are half of trainval's 1.3 GB of JSON),
and importing it costs about 2 s (it pulls in scikit-learn and matplotlib), paid by every
``ogmkit build`` before its first sweep. :class:`NuScenesTables` reads only the seven and offers
the part of the devkit's interface the source uses, with the same meaning:

- ``tables.scene``: the scene records, in file order;
- ``tables.get(table, token)``: one record;
- the devkit's reverse index: ``sample_data["channel"]`` and ``["sensor_modality"]`` (from the
  record's sensor), and ``sample["data"]``, the keyframe sample_data token of each channel.

Every fault names the file: a missing or unreadable table, invalid JSON (line and column), a table
that is not a list of records with a ``token``, a record without a field the build reads, or a
token that points at no record. ``tests/test_nuscenes_tables.py`` checks the records against the
devkit's on the synthetic dataset.
"""
from __future__ import annotations

import json
from pathlib import Path

from .base import SourceError

__all__ = ["NuScenesTables", "BUILD_TABLES"]

BUILD_TABLES = ("scene", "log", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor")

#: the fields each table's records must have for the build (and the reverse index) to read them
_FIELDS = {
    "scene": ("name", "log_token", "first_sample_token"),
    "log": ("location",),
    "sample": ("scene_token",),
    "sample_data": ("sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp", "filename",
                    "is_key_frame", "prev", "next"),
    "ego_pose": ("translation", "rotation"),
    "calibrated_sensor": ("sensor_token", "translation", "rotation"),
    "sensor": ("channel", "modality"),
}


def read_table(path: Path, dataroot: Path, version: str) -> list:
    """The records of one table file: a JSON list of objects, each with a ``token``."""
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise SourceError(f"{dataroot}: cannot open version {version}: missing table {path}") from None
    except OSError as e:
        raise SourceError(f"{path}: cannot be read ({e.strerror or e})") from None
    try:
        table = json.loads(text.decode("utf-8"))
    except UnicodeDecodeError:
        raise SourceError(f"{path}: not UTF-8 text, cannot be a nuScenes table") from None
    except json.JSONDecodeError as e:
        raise SourceError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    if not isinstance(table, list):
        raise SourceError(f"{path}: expected a JSON list of records, found a {type(table).__name__}")
    for i, rec in enumerate(table):
        if not isinstance(rec, dict) or "token" not in rec:
            raise SourceError(f"{path}: record {i} is not an object with a 'token'")
    return table


class NuScenesTables:
    """The build's seven tables of ``dataroot/version``, loaded and indexed once (see the module
    docstring). The folder is assumed to exist (the source checks it first)."""

    def __init__(self, dataroot: str | Path, version: str):
        self.dataroot = Path(dataroot)
        self.version = version
        self.table_root = self.dataroot / version
        self._rows: dict[str, list] = {}
        self._index: dict[str, dict] = {}
        for name in BUILD_TABLES:
            rows = read_table(self.table_root / f"{name}.json", self.dataroot, version)
            for i, rec in enumerate(rows):
                missing = [f for f in _FIELDS[name] if f not in rec]
                if missing:
                    raise SourceError(f"{self.table_root / name}.json: record {i} (token {rec['token']!r}) has no "
                                      f"field {missing[0]!r}")
            self._rows[name] = rows
            self._index[name] = {rec["token"]: i for i, rec in enumerate(rows)}
        self._reverse_index()

    @property
    def scene(self) -> list[dict]:
        return self._rows["scene"]

    def get(self, table: str, token: str) -> dict:
        """The record of ``table`` with ``token``; a token that names no record is a SourceError."""
        try:
            return self._rows[table][self._index[table][token]]
        except KeyError:
            if table not in self._rows:
                raise ValueError(f"table {table!r} is not read by a build (only {', '.join(BUILD_TABLES)})") from None
            raise SourceError(f"{self.table_root / table}.json: no record with token {token!r}") from None

    def _reverse_index(self) -> None:
        """What the devkit adds on load: each sample_data's channel and modality, each sample's
        keyframe sample_data per channel."""
        for sample in self._rows["sample"]:
            sample["data"] = {}
        for sd in self._rows["sample_data"]:
            sensor = self.get("sensor", self.get("calibrated_sensor", sd["calibrated_sensor_token"])["sensor_token"])
            sd["channel"] = sensor["channel"]
            sd["sensor_modality"] = sensor["modality"]
            if sd["is_key_frame"]:
                self.get("sample", sd["sample_token"])["data"][sd["channel"]] = sd["token"]
