"""The model registry (timm style): register a family once, with its frozen dataclass config::

    @dataclass(frozen=True)
    class MyConfig:
        hidden: int = 64

    @register_model("my_model", config=MyConfig)
    class MyModel(Predictor):
        def __init__(self, config: MyConfig): ...

    model = lopr_models.create_model("my_model", hidden=128, device="cuda")

This module is a leaf: it never imports the model zoo. The built-in families register themselves
when :mod:`lopr_models.models` is imported, which :func:`lopr_models.create_model` /
:func:`lopr_models.list_models` (re-exported from there) and :mod:`lopr_models.checkpoint` always do.
It re-exports the config <-> JSON conversion that checkpoints and config files share
(:mod:`lopr_models.jsonfile`: checked, raising :class:`ConfigError`).
"""
from __future__ import annotations

import dataclasses
import fnmatch
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from .jsonfile import ConfigError, check_config, config_from_dict, config_to_dict

__all__ = ["ModelEntry", "UnknownModelError", "ConfigError", "register_model", "unregister_model", "list_models",
           "get_model_entry", "create_model", "config_to_dict", "config_from_dict", "check_config"]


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
    names = sorted(_REGISTRY)
    return [n for n in names if pattern is None or fnmatch.fnmatchcase(n, pattern)]


def get_model_entry(name: str) -> ModelEntry:
    """The :class:`ModelEntry` of a registered name; :class:`UnknownModelError` otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        avail = ", ".join(sorted(_REGISTRY)) or "none (import lopr_models.models, or use lopr_models.create_model)"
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
# Names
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
