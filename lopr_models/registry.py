"""Model registry (timm style) and self-describing checkpoints.

Register a model family once, with its frozen dataclass config::

    @dataclass(frozen=True)
    class MyConfig:
        hidden: int = 64

    @register_model("my_model", config=MyConfig)
    class MyModel(Predictor):
        def __init__(self, config: MyConfig): ...

    model = create_model("my_model", hidden=128, device="cuda")
    save_checkpoint(model, "runs/x/ckpt", training_state={"step": 10, "optimizer": opt.state_dict()})
    model = load_checkpoint("runs/x/ckpt", device="cuda")          # no other argument needed
    state = load_training_state("runs/x/ckpt")                     # or None

A checkpoint is a directory:

* ``config.json``: format name and version, the registered model name, the config class and every
  config field (JSON; tuples are stored as lists and come back as tuples);
* ``model.safetensors``: the state dict (no pickle; an empty but valid file for models without
  parameters). If ``safetensors`` is not installed, ``model.pt`` holds the state dict instead,
  written with ``torch.save`` and read back with ``torch.load(weights_only=True)``;
* ``training_state.pt`` (optional): ``torch.save`` of a dict made only of tensors, numbers, strings,
  bytes, ``None``, ``torch.dtype`` / ``torch.device`` / ``torch.Size`` and lists, tuples, sets and
  dicts of those (an optimizer's ``state_dict()`` qualifies; NumPy arrays do not: convert them with
  ``torch.from_numpy``). It is checked when saving and read with ``torch.load(weights_only=True)``.

Loading therefore never unpickles arbitrary objects: it reads JSON, safetensors, and pickles
restricted by ``weights_only=True``. ``config.json`` is written last, so a directory that has one is
complete.
"""
from __future__ import annotations

import collections
import dataclasses
import fnmatch
import json
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

__all__ = [
    "FORMAT", "FORMAT_VERSION", "CONFIG_FILE", "SAFETENSORS_FILE", "TORCH_WEIGHTS_FILE",
    "TRAINING_STATE_FILE", "ModelEntry", "UnknownModelError", "register_model", "unregister_model",
    "list_models", "get_model_entry", "create_model", "save_checkpoint", "load_checkpoint",
    "load_training_state", "read_checkpoint_config", "config_to_dict", "config_from_dict",
]

FORMAT = "lopr_models.checkpoint"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
SAFETENSORS_FILE = "model.safetensors"
TORCH_WEIGHTS_FILE = "model.pt"
TRAINING_STATE_FILE = "training_state.pt"


@dataclass(frozen=True)
class ModelEntry:
    """One registered name: the model class, its config class and the variant's config defaults."""

    name: str
    model_cls: type
    config_cls: type
    defaults: Mapping[str, Any] = field(default_factory=dict)

    def make_config(self, **overrides: Any) -> Any:
        values = {**self.defaults, **overrides}
        _check_fields(self.config_cls, values, f"model {self.name!r}")
        return self.config_cls(**values)


class UnknownModelError(KeyError):
    """A model name that is not registered; the message lists the registered ones."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


_REGISTRY: dict[str, ModelEntry] = {}
_BUILTINS_LOADED = False


def _ensure_builtins() -> None:
    """Import the built-in model zoo (lazily: the models import this module to register)."""
    global _BUILTINS_LOADED
    if not _BUILTINS_LOADED:
        import lopr_models.models  # noqa: F401

        _BUILTINS_LOADED = True


def _check_config_cls(config_cls: Any, what: str) -> None:
    if not (isinstance(config_cls, type) and dataclasses.is_dataclass(config_cls)):
        raise TypeError(f"{what}: config must be a dataclass class, got {config_cls!r}")
    if not config_cls.__dataclass_params__.frozen:
        raise TypeError(f"{what}: config class {config_cls.__name__} must be frozen "
                        "(@dataclass(frozen=True))")


def _check_fields(config_cls: type, values: Mapping[str, Any], what: str) -> None:
    names = {f.name for f in dataclasses.fields(config_cls) if f.init}
    unknown = sorted(set(values) - names)
    if unknown:
        raise TypeError(f"{what}: unknown config field(s) {unknown} for {config_cls.__name__}; "
                        f"fields are {sorted(names)}")


def register_model(name: str | type | None = None, /, *, config: type | None = None,
                   overwrite: bool = False, **defaults: Any) -> Callable[[type], type]:
    """Class decorator registering a model family under ``name``.

    Args:
        name: registry name (default: the class name in snake case). ``@register_model`` without
            arguments also works when the class has a ``config_class`` attribute.
        config: the frozen dataclass config class (default: ``cls.config_class``). The model is
            built as ``cls(config_instance)``.
        overwrite: allow replacing a name already bound to a different class.
        **defaults: config values for this named variant (e.g. ``register_model("lopr_small",
            config=LOPRConfig, hidden=64)`` stacked on the same class); overrides given to
            :func:`create_model` win over them.

    Sets ``cls.config_class`` when the class has none. Returns the class unchanged otherwise.
    """
    if isinstance(name, type):  # bare @register_model
        return register_model(None, config=config, overwrite=overwrite, **defaults)(name)

    def decorator(cls: type) -> type:
        import torch

        if not (isinstance(cls, type) and issubclass(cls, torch.nn.Module)):
            raise TypeError(f"register_model decorates torch.nn.Module subclasses, got {cls!r}")
        reg_name = name or _snake(cls.__name__)
        cfg_cls = config if config is not None else getattr(cls, "config_class", None)
        if cfg_cls is None:
            raise TypeError(f"register_model({reg_name!r}): give config=... or set {cls.__name__}.config_class")
        _check_config_cls(cfg_cls, f"register_model({reg_name!r})")
        _check_fields(cfg_cls, defaults, f"register_model({reg_name!r})")
        old = _REGISTRY.get(reg_name)
        if old is not None and not overwrite and _qualname(old.model_cls) != _qualname(cls):
            raise ValueError(f"model name {reg_name!r} is already registered to {_qualname(old.model_cls)}; "
                             "pass overwrite=True to replace it")
        _REGISTRY[reg_name] = ModelEntry(reg_name, cls, cfg_cls, dict(defaults))
        if getattr(cls, "config_class", None) is None:
            cls.config_class = cfg_cls
        return cls

    return decorator


def unregister_model(name: str) -> None:
    """Remove a name from the registry (no error if absent); meant for tests and notebooks."""
    _REGISTRY.pop(name, None)


def list_models(pattern: str | None = None) -> list[str]:
    """Sorted registered names, optionally filtered by a shell-style ``pattern`` (``"lopr*"``)."""
    _ensure_builtins()
    names = sorted(_REGISTRY)
    return [n for n in names if pattern is None or fnmatch.fnmatchcase(n, pattern)]


def get_model_entry(name: str) -> ModelEntry:
    """The :class:`ModelEntry` of a registered name; :class:`UnknownModelError` otherwise."""
    _ensure_builtins()
    try:
        return _REGISTRY[name]
    except KeyError:
        avail = ", ".join(sorted(_REGISTRY)) or "(none)"
        raise UnknownModelError(f"unknown model {name!r}; available models: {avail}") from None


def create_model(name: str, /, *, config: Any = None, device: Any = "cpu", **overrides: Any):
    """Build a registered model.

    Args:
        name: registered name (see :func:`list_models`).
        config: a ready config instance (its class must be the registered one); ``overrides``
            then replace fields of it. Without it, the config is the registered variant's defaults
            plus ``overrides``.
        device: where to put the model (``model.to(device)``).
        **overrides: config field values; an unknown field raises ``TypeError`` naming the fields.
            (Fields called ``config`` or ``device`` can only be set through ``config=``.)

    Returns:
        The model, with ``model.config`` and ``model.registry_name`` set, in training mode.
    """
    entry = get_model_entry(name)
    if config is None:
        cfg = entry.make_config(**overrides)
    else:
        if type(config) is not entry.config_cls:
            raise TypeError(f"model {name!r} takes a {entry.config_cls.__name__} config, "
                            f"got {type(config).__name__}")
        _check_fields(entry.config_cls, overrides, f"model {name!r}")
        cfg = dataclasses.replace(config, **overrides) if overrides else config
    model = entry.model_cls(cfg)
    if getattr(model, "config", None) is not cfg:
        model.config = cfg
    model.registry_name = name
    return model.to(device)


# --------------------------------------------------------------------------------------------------
# Config <-> JSON
# --------------------------------------------------------------------------------------------------

def _snake(name: str) -> str:
    out = []
    for i, ch in enumerate(name):
        if ch.isupper() and i and (not name[i - 1].isupper() or (i + 1 < len(name) and name[i + 1].islower())):
            out.append("_")
        out.append(ch.lower())
    return "".join(out)


def _qualname(obj: Any) -> str:
    return f"{obj.__module__}.{obj.__qualname__}"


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


def _from_json(tp: Any, value: Any) -> Any:
    if isinstance(tp, type) and dataclasses.is_dataclass(tp) and isinstance(value, dict):
        return config_from_dict(tp, value)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or origin is types.UnionType:
        for a in args:
            if a is type(None):
                continue
            if isinstance(value, dict) and isinstance(a, type) and dataclasses.is_dataclass(a):
                return config_from_dict(a, value)
            if isinstance(value, list) and typing.get_origin(a) in (tuple, list):
                return _from_json(a, value)
        return tuple(value) if isinstance(value, list) else value
    if isinstance(value, list):
        if origin is list:
            sub = args[0] if args else Any
            return [_from_json(sub, v) for v in value]
        if origin is tuple and args:
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(_from_json(args[0], v) for v in value)
            if len(args) == len(value):
                return tuple(_from_json(a, v) for a, v in zip(args, value))
        return tuple(_from_json(Any, v) for v in value)  # frozen configs: tuples by default
    if isinstance(value, dict) and origin is dict and len(args) == 2:
        return {k: _from_json(args[1], v) for k, v in value.items()}
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def config_from_dict(config_cls: type, data: Mapping[str, Any]) -> Any:
    """Rebuild a config dataclass from :func:`config_to_dict` output. Fields missing from ``data``
    take their defaults (configs may grow); unknown fields raise ``TypeError``."""
    _check_fields(config_cls, data, f"config {config_cls.__name__}")
    try:
        hints = typing.get_type_hints(config_cls)
    except Exception:  # annotations naming local classes cannot always be resolved
        hints = {}
    values = {k: _from_json(hints.get(k, Any), v) for k, v in data.items()}
    return config_cls(**values)


# --------------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------------

def _have_safetensors() -> bool:
    try:
        import safetensors.torch  # noqa: F401
    except ImportError:
        return False
    return True


def _name_of(model: Any) -> str:
    name = getattr(model, "registry_name", None)
    _ensure_builtins()
    if name is not None and name in _REGISTRY and isinstance(model, _REGISTRY[name].model_cls):
        return name
    for n, e in _REGISTRY.items():
        if type(model) is e.model_cls:
            return n
    raise ValueError(f"{type(model).__name__} is not a registered model class; register it with "
                     "@register_model before saving")


def _check_weights_only_safe(obj: Any, where: str) -> None:
    import torch

    if type(obj) in (torch.Tensor, torch.nn.Parameter):
        return
    if obj is None or type(obj) in (bool, int, float, complex, str, bytes, torch.dtype, torch.device, torch.Size):
        return
    if type(obj) in (list, tuple, set):
        for i, v in enumerate(obj):
            _check_weights_only_safe(v, f"{where}[{i}]")
        return
    if type(obj) in (dict, collections.OrderedDict):
        for k, v in obj.items():
            _check_weights_only_safe(k, f"{where} key {k!r}")
            _check_weights_only_safe(v, f"{where}[{k!r}]")
        return
    hint = " (convert NumPy data with torch.from_numpy / .item())" if type(obj).__module__ == "numpy" else ""
    raise TypeError(f"{where} has type {type(obj).__module__}.{type(obj).__qualname__}, which "
                    f"torch.load(weights_only=True) will not read back{hint}; use tensors, numbers, "
                    "strings, None and lists / tuples / sets / dicts of them")


def _replace_atomically(write: Callable[[Path], None], dest: Path) -> None:
    tmp = dest.with_name(f".{dest.name}.partial")
    try:
        write(tmp)
        os.replace(tmp, dest)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_checkpoint(model: Any, path: str | os.PathLike, training_state: dict | None = None) -> Path:
    """Write ``model`` (a registered model built from its config) to the directory ``path``.

    Creates the directory if needed and replaces an existing checkpoint there (a stale
    ``training_state.pt`` is removed when ``training_state`` is None). Returns the directory.
    """
    import torch

    name = _name_of(model)
    entry = _REGISTRY[name]
    config = getattr(model, "config", None)
    if type(config) is not entry.config_cls:
        raise TypeError(f"model.config must be a {entry.config_cls.__name__}, got {type(config).__name__}")
    cfg_json = config_to_dict(config)
    if training_state is not None:
        if type(training_state) not in (dict, collections.OrderedDict):
            raise TypeError(f"training_state must be a dict, got {type(training_state).__name__}")
        _check_weights_only_safe(training_state, "training_state")

    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    if (root / CONFIG_FILE).exists():
        (root / CONFIG_FILE).unlink()  # the directory is incomplete until the new one is written

    if _have_safetensors():
        from safetensors.torch import save_model

        weights = SAFETENSORS_FILE
        _replace_atomically(lambda p: save_model(model, str(p), metadata={"format": "pt"}), root / weights)
    else:
        weights = TORCH_WEIGHTS_FILE
        state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
        _replace_atomically(lambda p: torch.save(state, p), root / weights)
    for other in (SAFETENSORS_FILE, TORCH_WEIGHTS_FILE):
        if other != weights and (root / other).exists():
            (root / other).unlink()

    if training_state is not None:
        _replace_atomically(lambda p: torch.save(training_state, p), root / TRAINING_STATE_FILE)
    elif (root / TRAINING_STATE_FILE).exists():
        (root / TRAINING_STATE_FILE).unlink()

    from . import __version__

    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": name,
        "config_class": _qualname(entry.config_cls),
        "config": cfg_json,
        "weights": weights,
        "training_state": TRAINING_STATE_FILE if training_state is not None else None,
        "lopr_models_version": __version__,
        "torch_version": torch.__version__,
    }
    text = json.dumps(meta, indent=2, sort_keys=False) + "\n"
    _replace_atomically(lambda p: p.write_text(text), root / CONFIG_FILE)
    return root


def read_checkpoint_config(path: str | os.PathLike) -> dict:
    """The parsed ``config.json`` of a checkpoint directory, after checking its format."""
    f = Path(path) / CONFIG_FILE
    if not f.is_file():
        raise FileNotFoundError(f"no checkpoint at {path} ({CONFIG_FILE} missing)")
    meta = json.loads(f.read_text())
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{f} is not a {FORMAT} file")
    version = meta.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise ValueError(f"{f} has format version {version!r}; this lopr_models reads up to "
                         f"{FORMAT_VERSION} (upgrade lopr_models)")
    return meta


def load_checkpoint(path: str | os.PathLike, device: Any = "cpu"):
    """Rebuild a model from a checkpoint directory: registered name + config from ``config.json``,
    weights from ``model.safetensors`` (or ``model.pt`` via ``weights_only=True``), strictly
    (missing or unexpected keys raise). Returns the model on ``device`` in eval mode."""
    import torch

    root = Path(path)
    meta = read_checkpoint_config(root)
    entry = get_model_entry(meta["model"])
    config = config_from_dict(entry.config_cls, meta.get("config", {}))
    model = entry.model_cls(config)
    if getattr(model, "config", None) is not config:
        model.config = config
    model.registry_name = entry.name
    weights = meta.get("weights", SAFETENSORS_FILE)
    if weights == SAFETENSORS_FILE:
        if not _have_safetensors():
            raise ImportError(f"{root} stores its weights as safetensors: pip install safetensors")
        from safetensors.torch import load_model

        load_model(model, str(root / weights), strict=True)
    elif weights == TORCH_WEIGHTS_FILE:
        state = torch.load(root / weights, map_location="cpu", weights_only=True)
        model.load_state_dict(state, strict=True)
    else:
        raise ValueError(f"{root / CONFIG_FILE}: unknown weights file {weights!r}")
    return model.to(device).eval()


def load_training_state(path: str | os.PathLike, device: Any = "cpu") -> dict | None:
    """The training state saved with a checkpoint (``torch.load(..., weights_only=True)``, tensors
    mapped to ``device``), or None when the checkpoint has none."""
    import torch

    f = Path(path) / TRAINING_STATE_FILE
    if not f.is_file():
        return None
    return torch.load(f, map_location=device, weights_only=True)
