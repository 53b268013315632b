"""Self-describing checkpoints, and the one way to name a model everywhere.

    save_checkpoint(model, "runs/x/checkpoints/step_00001000", training_state={...}, ema=ema_model)
    model = load_checkpoint("runs/x")                  # a run directory: its latest checkpoint
    model = load_model("fixed_frame")                  # a registered name, a checkpoint or a run directory

A checkpoint is a directory:

* ``config.json``: format name and version, the registered model name, the config class and every
  config field (JSON; tuples are stored as lists and come back as tuples), which weight files exist;
* ``model.safetensors``: the state dict (no pickle; an empty but valid file for models without
  parameters);
* ``ema.safetensors`` (optional): the exponential moving average of the weights, same keys.
  :func:`load_checkpoint` uses it by default (``weights="auto"``) because evaluation should; training
  resumes from the raw weights (``weights="raw"``);
* ``training_state.pt`` (optional): ``torch.save`` of a dict made only of tensors, numbers, strings,
  bytes, ``None``, ``torch.dtype`` / ``torch.device`` / ``torch.Size`` and containers of those. It is
  checked when saving and read with ``torch.load(weights_only=True)``.

Loading never unpickles arbitrary objects: it reads JSON, safetensors and ``weights_only`` pickles;
a directory holding only a pickle (``model.pt``, ``*.ckpt``... of another program) is refused, not
loaded. ``config.json`` is written last, so a directory that has one is complete. Older checkpoints
holding ``model.pt`` (a ``weights_only`` state dict) still load.

A damaged checkpoint raises :class:`CheckpointError` (a ValueError) whose one-line message names the
file and the problem: ``.../model.safetensors: truncated or not a safetensors file (...)``,
``.../model.safetensors: weights do not fit vaegan (2 missing keys e.g. ..., 1 unexpected e.g. ...)``,
``.../config.json: config.image_size must be int, got str 'abc'``. A path that does not exist raises
``FileNotFoundError`` naming it.

A *run directory* (:class:`lopr_models.training.RunDir`) holds ``checkpoints/step_NNNNNNNN/`` and
``checkpoints/latest``; :func:`resolve_checkpoint` turns one into its latest complete checkpoint.
"""
from __future__ import annotations

import collections
import json
import os
import pickle
from pathlib import Path
from typing import Any, Callable

from .models import get_model_entry, list_models
from .registry import ConfigError, ModelEntry, UnknownModelError, config_from_dict, config_to_dict

__all__ = ["FORMAT", "FORMAT_VERSION", "CONFIG_FILE", "SAFETENSORS_FILE", "EMA_FILE", "TRAINING_STATE_FILE",
           "save_checkpoint", "load_checkpoint", "load_training_state", "read_checkpoint_config",
           "checkpoint_model_config", "resolve_checkpoint", "is_checkpoint", "load_model", "describe_model",
           "split_option", "spec_option_chain",
           "CheckpointError", "CheckpointNotFound", "CheckpointModelUnknown", "CheckpointConfigInvalid",
           "CheckpointWeightsMismatch", "CheckpointUnsafe"]

FORMAT = "lopr_models.checkpoint"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
SAFETENSORS_FILE = "model.safetensors"
EMA_FILE = "ema.safetensors"
LEGACY_TORCH_WEIGHTS_FILE = "model.pt"
TRAINING_STATE_FILE = "training_state.pt"
CHECKPOINT_PREFIX = "step_"
WEIGHTS_CHOICES = ("auto", "ema", "raw")


PICKLE_SUFFIXES = (".pt", ".pth", ".ckpt", ".pkl", ".pickle", ".bin")


class CheckpointError(ValueError):
    """A path that is not a usable checkpoint; the one-line message names the file and the problem.

    The subclasses below also derive from the exception the same failure raised before this class
    existed, so that older ``except`` clauses still catch them."""


class CheckpointNotFound(CheckpointError, FileNotFoundError):
    """An existing directory that holds no complete checkpoint (no ``config.json``)."""


class CheckpointModelUnknown(CheckpointError, UnknownModelError):
    """``config.json`` names a model that is not registered."""


class CheckpointConfigInvalid(CheckpointError, ConfigError):
    """A config in ``config.json`` or ``training_state.pt`` that does not fit its dataclass."""


class CheckpointWeightsMismatch(CheckpointError, RuntimeError):
    """Weights of another model: missing / unexpected keys or other shapes (strict loading)."""


class CheckpointUnsafe(CheckpointError, pickle.UnpicklingError):
    """A pickle ``torch.load(weights_only=True)`` refuses to read (it is never read otherwise)."""


def _qualname(obj: Any) -> str:
    return f"{obj.__module__}.{obj.__qualname__}"


def _name_of(model: Any) -> str:
    name = getattr(model, "registry_name", None)
    if name is not None:
        try:
            if isinstance(model, get_model_entry(name).model_cls):
                return name
        except UnknownModelError:
            pass
    from .registry import _REGISTRY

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


def save_checkpoint(model: Any, path: str | os.PathLike, training_state: dict | None = None,
                    ema: Any = None) -> Path:
    """Write ``model`` (a registered model built from its config) to the directory ``path``.

    ``ema``: a module of the same class holding the averaged weights (written as ``ema.safetensors``).
    Creates the directory if needed and replaces an existing checkpoint there (stale optional files
    are removed). Returns the directory.
    """
    import torch
    from safetensors.torch import save_model

    name = _name_of(model)
    entry = get_model_entry(name)
    config = getattr(model, "config", None)
    if type(config) is not entry.config_cls:
        raise TypeError(f"model.config must be a {entry.config_cls.__name__}, got {type(config).__name__}")
    cfg_json = config_to_dict(config)
    if training_state is not None:
        if type(training_state) not in (dict, collections.OrderedDict):
            raise TypeError(f"training_state must be a dict, got {type(training_state).__name__}")
        _check_weights_only_safe(training_state, "training_state")
    if ema is not None and type(ema) is not type(model):
        raise TypeError(f"ema must be a {type(model).__name__} like the model, got {type(ema).__name__}")

    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    if (root / CONFIG_FILE).exists():
        (root / CONFIG_FILE).unlink()  # the directory is incomplete until the new one is written
    _replace_atomically(lambda p: save_model(model, str(p), metadata={"format": "pt"}), root / SAFETENSORS_FILE)
    optional = {EMA_FILE: ema, TRAINING_STATE_FILE: training_state, LEGACY_TORCH_WEIGHTS_FILE: None}
    for fname, obj in optional.items():
        if obj is None:
            if (root / fname).exists():
                (root / fname).unlink()
        elif fname == EMA_FILE:
            _replace_atomically(lambda p: save_model(obj, str(p), metadata={"format": "pt"}), root / fname)
        else:
            _replace_atomically(lambda p: torch.save(obj, p), root / fname)

    from . import __version__

    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": name,
        "config_class": _qualname(entry.config_cls),
        "config": cfg_json,
        "weights": SAFETENSORS_FILE,
        "ema": EMA_FILE if ema is not None else None,
        "training_state": TRAINING_STATE_FILE if training_state is not None else None,
        "lopr_models_version": __version__,
        "torch_version": torch.__version__,
    }
    text = json.dumps(meta, indent=2, sort_keys=False) + "\n"
    _replace_atomically(lambda p: p.write_text(text), root / CONFIG_FILE)
    return root


def is_checkpoint(path: str | os.PathLike) -> bool:
    return (Path(path) / CONFIG_FILE).is_file()


def _run_checkpoints(run: Path) -> list[tuple[int, Path]]:
    out = []
    ck = run / "checkpoints"
    if ck.is_dir():
        for d in ck.iterdir():
            if d.is_dir() and d.name.startswith(CHECKPOINT_PREFIX) and is_checkpoint(d):
                try:
                    out.append((int(d.name[len(CHECKPOINT_PREFIX):]), d))
                except ValueError:
                    continue
    return sorted(out)


def _pickles(p: Path) -> list[str]:
    return sorted(f.name for f in p.iterdir() if f.is_file() and f.suffix.lower() in PICKLE_SUFFIXES)


def _not_a_checkpoint(p: Path) -> Exception:
    """Why the existing path ``p`` is neither a checkpoint nor a run directory with checkpoints."""
    never = "pickled checkpoints are never loaded (unpickling can run any code)"
    if p.is_file():
        if p.suffix.lower() in PICKLE_SUFFIXES:
            return CheckpointError(f"{p}: a pickle file, not a lopr_models checkpoint directory; {never}")
        if p.name in (CONFIG_FILE, SAFETENSORS_FILE, EMA_FILE, TRAINING_STATE_FILE):
            return CheckpointError(f"{p}: a file of a checkpoint; give its directory {p.parent}")
        return CheckpointError(f"{p}: a file, not a checkpoint directory (with {CONFIG_FILE})")
    pickles = _pickles(p)
    if pickles:
        return CheckpointError(f"{p}: not a lopr_models checkpoint (no {CONFIG_FILE}; it holds {', '.join(pickles)}); "
                               f"{never}")
    if (p / SAFETENSORS_FILE).is_file():
        return CheckpointNotFound(f"{p / CONFIG_FILE}: missing, so {p} is an incomplete checkpoint (its writer was "
                                  "stopped before the end) or not a lopr_models one")
    return CheckpointNotFound(f"{p} is neither a checkpoint (no {CONFIG_FILE}) nor a run directory with checkpoints")


def _latest_in_run(p: Path) -> Path | None:
    latest = p / "checkpoints" / "latest"
    if latest.is_file():
        d = p / "checkpoints" / latest.read_text().strip()
        if is_checkpoint(d):
            return d
    found = _run_checkpoints(p)
    return found[-1][1] if found else None


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint directory as it is, or a run directory's latest complete checkpoint (the one
    ``checkpoints/latest`` names, else the newest ``checkpoints/step_*``). ``FileNotFoundError`` when
    ``path`` does not exist; :class:`CheckpointError` naming what is there otherwise."""
    p = Path(path)
    if is_checkpoint(p):
        return p
    if not p.exists():
        raise FileNotFoundError(f"{p} does not exist")
    found = _latest_in_run(p) if p.is_dir() else None
    if found is None:
        raise _not_a_checkpoint(p)
    return found


def read_checkpoint_config(path: str | os.PathLike) -> dict:
    """The parsed ``config.json`` of a checkpoint (or of a run directory's latest one), after checking
    its format and fields."""
    from .jsonfile import read_json

    f = resolve_checkpoint(path) / CONFIG_FILE
    meta = read_json(f, "checkpoint config", CheckpointError)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{f} is not a {FORMAT} file")
    version = meta.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(f"{f} has format version {version!r}; this lopr_models reads up to "
                              f"{FORMAT_VERSION} (upgrade lopr_models)")
    for key, ok, what in (("model", isinstance(meta.get("model"), str), "a model name"),
                          ("config", isinstance(meta.get("config", {}), dict), "an object"),
                          ("weights", isinstance(meta.get("weights", SAFETENSORS_FILE), str), "a file name"),
                          ("ema", isinstance(meta.get("ema"), (str, type(None))), "a file name or null")):
        if not ok:
            raise CheckpointError(f"{f}: {key} must be {what}, got {meta.get(key)!r:.60}")
    return meta


def checkpoint_model_config(path: str | os.PathLike) -> tuple[ModelEntry, Any]:
    """The registry entry and the config (checked) that ``config.json`` of a checkpoint names."""
    f = resolve_checkpoint(path) / CONFIG_FILE
    meta = read_checkpoint_config(f.parent)
    try:
        entry = get_model_entry(meta["model"])
    except UnknownModelError as e:
        raise CheckpointModelUnknown(f"{f}: {e}") from None
    try:
        return entry, config_from_dict(entry.config_cls, meta.get("config", {}), source=str(f), path="config")
    except ConfigError as e:
        raise CheckpointConfigInvalid(str(e), e.source, e.path, e.problem) from None


def _first(e: Exception) -> str:
    """The first sentence of an error message of a library (one line, at most 120 characters)."""
    text = (str(e).strip().splitlines() or [type(e).__name__])[0]
    return text.split(". ")[0][:120]


def _torch_load(f: Path, device: Any = "cpu") -> Any:
    """``torch.load(f, weights_only=True)``; a refused or damaged file raises CheckpointError naming it."""
    import torch

    try:
        return torch.load(f, map_location=device, weights_only=True)
    except pickle.UnpicklingError as e:
        why = str(e).split("WeightsUnpickler error:")[-1].strip().split(". ")[0].split("\n")[0]
        raise CheckpointUnsafe(f"{f}: not a file lopr_models wrote (torch.load(weights_only=True) refuses it: "
                               f"{why}); it is never unpickled otherwise") from None
    except OSError:
        raise                                 # permissions and the like name the file themselves
    except Exception as e:
        if isinstance(e, RuntimeError) and "device" in str(e).lower():
            raise                             # map_location to a device this machine lacks: not damage
        raise CheckpointError(f"{f}: truncated or not a torch.save file ({_first(e)})") from None


def _mismatch(f: Path, name: str, own: dict, theirs: dict) -> CheckpointWeightsMismatch | None:
    missing = [k for k in own if k not in theirs]
    unexpected = [k for k in theirs if k not in own]
    shapes = [k for k in own if k in theirs and tuple(own[k]) != tuple(theirs[k])]
    if not (missing or unexpected or shapes):
        return None
    parts = [f"{len(missing)} missing keys e.g. {missing[0]}" if missing else "",
             f"{len(unexpected)} unexpected e.g. {unexpected[0]}" if unexpected else "",
             f"{len(shapes)} of another shape e.g. {shapes[0]} {tuple(theirs[shapes[0]])} in the file, "
             f"{tuple(own[shapes[0]])} in the model" if shapes else ""]
    return CheckpointWeightsMismatch(f"{f}: weights do not fit {name} ({', '.join(x for x in parts if x)})")


def _load_weights(model, root: Path, fname: str, name: str) -> None:
    f = root / fname
    if not f.is_file():
        raise CheckpointNotFound(f"{f}: missing (named by {root / CONFIG_FILE})")
    own = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    if fname == LEGACY_TORCH_WEIGHTS_FILE:
        sd = _torch_load(f)
        if not isinstance(sd, dict) or not all(hasattr(v, "shape") for v in sd.values()):
            raise CheckpointError(f"{f}: not a state dict of tensors")
        bad = _mismatch(f, name, own, {k: tuple(v.shape) for k, v in sd.items()})
        if bad is not None:
            raise bad
        model.load_state_dict(sd, strict=True)
        return
    from safetensors import safe_open
    from safetensors.torch import load_model as load_safetensors

    try:
        with safe_open(str(f), "pt") as fh:
            theirs = {k: tuple(fh.get_slice(k).get_shape()) for k in fh.keys()}
    except Exception as e:
        raise CheckpointError(f"{f}: truncated or not a safetensors file ({_first(e)})") from None
    if all(own[k] == theirs[k] for k in own if k in theirs):
        missing, unexpected = load_safetensors(model, str(f), strict=False)   # tied tensors are stored once
        if not missing and not unexpected:
            return
        theirs = {**{k: own[k] for k in own if k not in missing}, **{k: theirs[k] for k in unexpected}}
    raise _mismatch(f, name, own, theirs)


def load_checkpoint(path: str | os.PathLike, device: Any = "cpu", weights: str = "auto"):
    """Rebuild a model from a checkpoint directory (or a run directory: its latest checkpoint):
    registered name + config from ``config.json``, weights strictly (missing or unexpected keys raise).

    ``weights``: ``auto`` (the EMA weights when the checkpoint has them, else the raw ones), ``ema``
    (an error without them) or ``raw``. Returns the model on ``device`` in eval mode, with
    ``model.checkpoint_path`` and ``model.weights_used`` (``"ema"`` / ``"raw"``) set. Raises
    :class:`CheckpointError` (module docstring) or ``FileNotFoundError``.
    """
    if weights not in WEIGHTS_CHOICES:
        raise ValueError(f"weights must be one of {WEIGHTS_CHOICES}, got {weights!r}")
    root = resolve_checkpoint(path)
    meta = read_checkpoint_config(root)
    entry, config = checkpoint_model_config(root)
    model = entry.model_cls(config)
    if getattr(model, "config", None) is not config:
        model.config = config
    model.registry_name = entry.name
    ema = meta.get("ema")
    if weights == "ema" and not ema:
        raise CheckpointError(f"{root} has no EMA weights (train with train.ema_decay > 0)")
    use_ema = bool(ema) and weights in ("auto", "ema")
    _load_weights(model, root, ema if use_ema else meta.get("weights", SAFETENSORS_FILE), entry.name)
    model.checkpoint_path = str(root)
    model.weights_used = "ema" if use_ema else "raw"
    return model.to(device).eval()


def load_training_state(path: str | os.PathLike, device: Any = "cpu") -> dict | None:
    """The training state saved with a checkpoint (``torch.load(..., weights_only=True)``, tensors
    mapped to ``device``), or None when the checkpoint has none. :class:`CheckpointError` naming the
    file when it is damaged, refused (:class:`CheckpointUnsafe`) or not a dict."""
    f = resolve_checkpoint(path) / TRAINING_STATE_FILE
    if not f.is_file():
        return None
    state = _torch_load(f, device)
    if not isinstance(state, dict):
        raise CheckpointError(f"{f}: a training state is a dict, got {type(state).__name__}")
    return state


def split_option(spec: str | os.PathLike) -> tuple[str, str] | None:
    """``"BASE::OPTIONS"`` -> ``(BASE, OPTIONS)``, the outermost option (the last ``::``); None for a spec
    without one. ``SEEN::fill=FILL`` is split first by :func:`~lopr_models.models.ego_fill.split_fill_spec`."""
    base, sep, options = str(spec).rpartition("::")
    return (base, options) if sep else None


def spec_option_chain(spec: str | os.PathLike) -> list[tuple[str, str]]:
    """Every ``(BASE, OPTIONS)`` of a model spec, outermost first, through both specs of a fill
    (``"@a::decode=residual::temperature=3::fill=@b::ego=cv"`` -> the temperature, the decode, then the ego)."""
    from .models.ego_fill import split_fill_spec

    filled = split_fill_spec(str(spec))
    if filled:
        return [o for part in filled for o in spec_option_chain(part)]
    out, rest = [], split_option(spec)
    while rest:
        out.append(rest)
        rest = split_option(rest[0])
    return out


def describe_model(spec: str | os.PathLike) -> tuple[str, str]:
    """``(label, source)`` of a model spec without building it: a registered name gives ``(name,
    "registry")``; a checkpoint or run directory ``("model:step_N", checkpoint path)``. Raises
    :class:`UnknownModelError` naming the three accepted forms otherwise."""
    from .models.ego_fill import split_fill_spec

    filled = split_fill_spec(str(spec))
    if filled:                                   # "SEEN::fill=FILL": the cells entering the grid from FILL
        (seen, s_src), (fill, f_src) = describe_model(filled[0]), describe_model(filled[1])
        return f"{seen}+fill:{fill}", f"{s_src}::fill={f_src}"
    if split := split_option(spec):            # "BASE::OPTIONS" (lopr_models.spec_options)
        from .spec_options import spec_option

        base, options = split
        option = spec_option(str(spec), options)
        suffix = option.label(option.parse(options))
        label, source = describe_model(base)
        return label + suffix, f"{base if source == 'registry' else source}::{options}"
    p = Path(spec)
    if p.exists():
        ck = resolve_checkpoint(p)
        return f"{read_checkpoint_config(ck)['model']}:{ck.name}", str(ck)
    try:
        get_model_entry(str(spec))
    except UnknownModelError:
        raise UnknownModelError(f"unknown model {str(spec)!r}: neither a registered model "
                                f"({', '.join(list_models()) or 'none'}), nor a checkpoint directory (with "
                                f"{CONFIG_FILE}), nor a run directory with checkpoints") from None
    return str(spec), "registry"


def load_model(spec: str | os.PathLike, device: Any = "cpu", weights: str = "auto", **overrides: Any):
    """A model from any of its three names: a registered name (built from its default config plus
    ``overrides``, random init), a checkpoint directory or a run directory (its latest checkpoint).
    A spec may end with ``::diffusion=DECODER[&sampler=ddpm|ddim][&steps=N|all][&eta=E]``: the model's
    forecast refined by a trained diffusion decoder (:mod:`lopr_models.models.refined`); or with
    ``::ego=cv|plan``: the model run in the last observed ego frame, its forecast moved to the future
    ego frames (:class:`lopr_models.models.ego_warp.EgoCompensated`); or, for a LOPR, with
    ``::decode=residual[&threshold=T]|full`` (``LOPRConfig.decode``) and ``::temperature=TAU``
    (``LOPRConfig.sample_temperature``). Options chain, the last one outermost
    (``RUN::decode=residual::temperature=2``). ``SEEN::fill=FILL`` (the last
    option) fills the cells an ego-frame forecast has not seen from a second model
    (:class:`lopr_models.models.ego_fill.EgoFilled`).
    Returns the model in eval mode with ``model.model_label`` set (see :func:`describe_model`)."""
    from .models import create_model
    from .models.ego_fill import EgoFillConfig, EgoFilled, ego_motion_of, split_fill_spec

    filled = split_fill_spec(str(spec))
    if filled:                                   # "SEEN::fill=FILL" (lopr_models.models.ego_fill)
        seen = load_model(filled[0], device, weights, **overrides)
        fill = load_model(filled[1], device, weights)
        model = EgoFilled(seen, fill, EgoFillConfig(motion=ego_motion_of(seen))).eval()
        model.model_label = describe_model(spec)[0]
        return model
    if split := split_option(spec):            # "BASE::OPTIONS" (lopr_models.spec_options)
        from .spec_options import spec_option

        base, options = split
        option = spec_option(str(spec), options)
        settings = option.parse(options)
        load = lambda path: load_checkpoint(resolve_checkpoint(Path(path)), device=device, weights=weights)  # noqa: E731
        model = option.wrap(load_model(base, device, weights, **overrides), settings, load).eval()
        model.model_label = describe_model(spec)[0]
        return model
    label, source = describe_model(spec)
    if source == "registry":
        model = create_model(str(spec), device=device, **overrides).eval()
    else:
        if overrides:
            raise ValueError(f"{spec} is a checkpoint: config overrides {sorted(overrides)} do not apply")
        model = load_checkpoint(source, device=device, weights=weights)
    model.model_label = label
    return model
