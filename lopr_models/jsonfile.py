"""The JSON side of the project: reading its JSON files (configs, recipes, checkpoint metadata) with
errors that name the file, and config dataclasses to and from JSON with errors that name the key.

    read_json("configs/x.json", "config file")          # FileNotFoundError / "x.json: not JSON (line 3, ...)"
    config_from_dict(VAEGANConfig, {"image_size": "abc"}, source="x.json", path="model")
    # ConfigError: x.json: model.image_size must be int, got str 'abc'

:func:`config_from_dict` checks every key against the dataclass fields (an unknown one names the
closest valid key) and every value against the field's annotation (``int`` takes no bool, ``float``
takes an int, ``tuple[int, ...]`` a list of ints, ``X | None`` also null, a nested dataclass an
object, checked in turn); a value the dataclass itself refuses (its ``__post_init__``) is reported
with the key that caused it. This module is a leaf: it imports nothing of the project.
"""
from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import os
import sys
import types
import typing
from pathlib import Path
from typing import Any, Iterable, Literal, Mapping

__all__ = ["read_json", "ConfigError", "config_to_dict", "config_from_dict", "check_config"]


def read_json(path: str | os.PathLike, what: str = "file", error: type[Exception] = ValueError) -> Any:
    """The parsed content of ``path``. ``FileNotFoundError("<what> <path> does not exist")`` when it is
    absent; ``error("<path>: not JSON (line L, column C: ...)")`` when it does not parse."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} {p} does not exist") from None
    except IsADirectoryError:
        raise error(f"{p}: a directory, not a JSON {what}") from None
    try:
        return json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise error(f"{p}: not JSON (not UTF-8 text: byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise error(f"{p}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None


class ConfigError(ValueError, TypeError):
    """A config that does not fit its dataclass: an unknown key, a value of the wrong type or out of
    range. The message is one line, ``SOURCE: ...``, SOURCE being the file, ``--set KEY`` or the config
    class, and names the dotted key. For wrong types and ranges ``str(e) == f"{source}: {path}{problem}"``
    (the attributes), so that an enclosing config can re-root the path.

    A ValueError; also a TypeError, which ``config_from_dict`` raised for unknown fields before this
    class existed (``except TypeError`` clauses written then still catch it)."""

    def __init__(self, message: str, source: str | None = None, path: str = "", problem: str | None = None):
        super().__init__(message)
        self.source, self.path, self.problem = source, path, problem


class _Bad(Exception):
    """A key or value that does not fit (``path`` empty for unknown keys); ``top`` is the top-level key."""

    def __init__(self, path: str, problem: str):
        super().__init__(problem)
        self.path, self.problem, self.top = path, problem, None


# --------------------------------------------------------------------------------------------------
# config -> JSON
# --------------------------------------------------------------------------------------------------

def _to_json(value: Any, where: str) -> Any:
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_json(getattr(value, f.name), f"{where}.{f.name}") for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_to_json(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        if not all(isinstance(k, str) for k in value):
            raise TypeError(f"config value {where}: mapping keys must be strings")
        return {k: _to_json(v, f"{where}.{k}") for k, v in value.items()}
    raise TypeError(f"config value {where} of type {type(value).__name__} cannot be stored in JSON; "
                    "use None, bool, int, float, str, tuples, string-keyed dicts or nested frozen dataclasses")


def config_to_dict(config: Any) -> dict:
    """JSON-ready dict of a config dataclass (nested dataclasses become dicts, tuples lists)."""
    return _to_json(config, type(config).__name__)


# --------------------------------------------------------------------------------------------------
# JSON -> config, checked
# --------------------------------------------------------------------------------------------------

def _is_dc(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> dict:
    """Field annotations, resolved; one that cannot be (a class local to a function) checks nothing."""
    try:
        return typing.get_type_hints(cls)
    except Exception:
        pass
    ns = dict(vars(sys.modules[cls.__module__])) if cls.__module__ in sys.modules else {}
    out = {}
    for f in dataclasses.fields(cls):
        try:
            out[f.name] = eval(f.type, ns) if isinstance(f.type, str) else f.type  # what get_type_hints does
        except Exception:
            out[f.name] = Any
    return out


def _describe(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is type(None):
        return "null"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
        return f"a list of {len(args)} ({', '.join(_describe(a) for a in args)})"
    if origin in (tuple, list):
        return f"a list of {_describe(args[0])}" if args else "a list"
    if origin is dict or tp is dict:
        return "an object"
    if _is_dc(tp):
        return f"an object ({tp.__name__})"
    return getattr(tp, "__name__", str(tp))


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def _got(v: Any) -> str:
    return "null" if v is None else f"{type(v).__name__} {_short(v)}"


def _bad(tp: Any, v: Any, path: str) -> _Bad:
    return _Bad(path, f" must be {_describe(tp)}, got {_got(v)}")


def _convert(tp: Any, v: Any, path: str, build: bool, comments: bool) -> Any:
    """``v`` checked against the annotation ``tp`` (lists become tuples where a tuple is expected)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return tuple(v) if isinstance(v, list) else v
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        opts = [a for a in args if a is not type(None)]
        for a in opts:                 # an object for a dataclass: report the inner key that does not fit
            if _is_dc(a) and isinstance(v, Mapping):
                return _convert(a, v, path, build, comments)
        for a in opts:
            try:
                return _convert(a, v, path, build, comments)
            except _Bad:
                continue
        raise _bad(tp, v, path)
    if origin is Literal:
        if any(type(v) is type(a) and v == a for a in args):
            return v
        raise _bad(tp, v, path)
    if tp is type(None) or tp is None:
        if v is not None:
            raise _bad(type(None), v, path)
        return None
    if tp is bool or tp is str:
        if not isinstance(v, tp):
            raise _bad(tp, v, path)
        return v
    if tp is int:
        if isinstance(v, float) and v.is_integer():
            return int(v)                 # 1e5 in JSON is a float
        if isinstance(v, bool) or not isinstance(v, int):
            raise _bad(tp, v, path)
        return v
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise _bad(tp, v, path)
        return float(v)
    if _is_dc(tp):
        if isinstance(v, tp):
            return v
        if not isinstance(v, Mapping):
            raise _bad(tp, v, path)
        return _fields(tp, v, path + ".", build, comments)
    if origin in (tuple, list) or tp in (tuple, list):
        if not isinstance(v, (list, tuple)):
            raise _bad(tp, v, path)
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(v) != len(args):
                raise _bad(tp, v, path)
            items = [_convert(a, x, f"{path}[{i}]", build, comments) for i, (a, x) in enumerate(zip(args, v))]
        else:
            sub = args[0] if args else Any
            items = [_convert(sub, x, f"{path}[{i}]", build, comments) for i, x in enumerate(v)]
        return list(items) if (origin is list or tp is list) else tuple(items)
    if origin is dict or tp is dict or origin is typing.Mapping or origin is Mapping:
        if not isinstance(v, Mapping) or not all(isinstance(k, str) for k in v):
            raise _bad(tp, v, path)
        sub = args[1] if len(args) == 2 else Any
        return {k: _convert(sub, x, f"{path}.{k}", build, comments) for k, x in v.items()}
    if isinstance(tp, type) and not isinstance(v, tp):
        raise _bad(tp, v, path)
    return v


def _unknown(cls: type, keys: Iterable[str], names: list[str], prefix: str) -> _Bad:
    parts = []
    for k in keys:
        close = difflib.get_close_matches(k, names, n=1)
        parts.append(f"'{prefix}{k}'" + (f" (did you mean '{close[0]}'?)" if close else ""))
    where = prefix[:-1] or cls.__name__
    s = "s" if len(parts) > 1 else ""
    return _Bad("", f"unknown key{s} {', '.join(parts)}; keys of {where} are {', '.join(names)}")


def _fields(cls: type, data: Mapping, prefix: str, build: bool, comments: bool,
            fixed: Iterable[str] = (), construct: bool | None = None) -> Any:
    """The checked fields of ``cls`` from ``data``: an instance when ``construct`` (default: ``build``),
    else a dict; nested dataclass objects are built when ``build``."""
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    items = {k: v for k, v in data.items() if not (comments and isinstance(k, str) and k.startswith("_"))}
    unknown = [k for k in items if k not in names]
    if unknown:
        raise _unknown(cls, unknown, names, prefix)
    hints, values = _hints(cls), {}
    for k, v in items.items():
        try:
            values[k] = _convert(hints.get(k, Any), v, prefix + k, build, comments)
        except _Bad as b:
            b.top = k
            raise
    return _construct(cls, values, prefix, fixed) if (build if construct is None else construct) else values


def _builds(cls: type, values: dict) -> bool:
    try:
        cls(**values)
    except Exception:
        return False
    return True


def _construct(cls: type, values: dict, prefix: str, fixed: Iterable[str] = ()) -> Any:
    """``cls(**values)``; a ValueError / TypeError of its ``__post_init__`` names the keys whose default
    would have passed (the culprits), or the section when no single key is to blame."""
    try:
        return cls(**values)
    except (ValueError, TypeError) as e:
        err = e
    culprits = [k for k in values if k not in fixed and _builds(cls, {x: y for x, y in values.items() if x != k})]
    if len(culprits) == 1 and isinstance(err, ConfigError) and err.problem is not None and err.path:
        b = _Bad(f"{prefix}{culprits[0]}.{err.path}", err.problem)     # a nested config built by __post_init__
    elif len(culprits) == 1:
        b = _Bad(prefix + culprits[0], f" = {_short(values[culprits[0]])}: {err}")
    elif culprits:
        b = _Bad("", ", ".join(f"{prefix}{k} = {_short(values[k])}" for k in culprits) + f": {err}")
    else:
        b = _Bad(prefix[:-1], f": {err}" if prefix else str(err))
    b.top = culprits[0] if culprits else None
    raise b from None


def _run(cls, data, source, path, build, comments, origins, fixed, construct) -> Any:
    origins = origins or {}
    prefix = f"{path}." if path else ""
    src = source or cls.__name__
    try:
        if not isinstance(data, Mapping):
            raise _Bad(path or "the config", f" must be an object, got {_got(data)}")
        return _fields(cls, data, prefix, build, comments, fixed, construct)
    except _Bad as b:
        src = origins.get(b.top, src)
        raise ConfigError(f"{src}: {b.path}{b.problem}", src, b.path, b.problem if b.path else None) from None


def config_from_dict(config_cls: type, data: Mapping[str, Any], *, source: str | None = None, path: str = "",
                     comments: bool = False, origins: Mapping[str, str] | None = None,
                     fixed: Iterable[str] = (), nested: bool = True) -> Any:
    """Rebuild a config dataclass from :func:`config_to_dict` output (or a config-file section), checked
    (module docstring). Fields missing from ``data`` take their defaults (configs may grow).

    Args:
        source: what the message starts with (the file; default: the class name).
        path: the dotted key of ``data`` in its file (``"model"``), prefixed to the keys named.
        comments: skip keys starting with ``_`` at every level (config files).
        origins: another source for some top-level keys (``{"lr": "--set lr"}``).
        fixed: top-level keys never blamed for a range error (given by the program, not the user).
        nested: build nested dataclass objects; False passes them to ``config_cls`` as checked dicts (for a
            class whose ``__post_init__`` completes them, as LOPRConfig does its ``conditioning``).

    Raises:
        ConfigError: an unknown key, a wrong type, a value the dataclass refuses.
    """
    return _run(config_cls, data, source, path, nested, comments, origins, tuple(fixed), True)


def check_config(config_cls: type, data: Mapping[str, Any], *, source: str | None = None, path: str = "",
                 comments: bool = False, origins: Mapping[str, str] | None = None) -> dict:
    """The keys and types of :func:`config_from_dict`, without building: the converted values as a dict
    (nested dataclass objects stay dicts, checked). For sections completed later by the program."""
    return _run(config_cls, data, source, path, False, comments, origins, (), False)
