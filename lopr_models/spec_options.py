"""The options of a model spec, ``BASE::OPTIONS``: one handler per option, in one table.

    runs/simvp::ego=plan                                   the model run in the last observed ego frame
    runs/lopr_ego::decode=residual&threshold=0.05          a LOPR's forecast decoded as a change
    runs/lopr::temperature=2                               a LOPR sampling its prior at twice the spread
    runs/lopr::diffusion=runs/dd&sampler=ddim&steps=10     refined by a diffusion decoder
    SEEN::fill=FILL                                        two specs (the outermost option; models.ego_fill)

A handler (:class:`SpecOption`) names its option's keys, checks the options and makes the label
suffix without building anything (``lopr eval`` refuses a bad spec before it reads any data), and
wraps the loaded base model. Options chain, the last one outermost
(``RUN::decode=residual&threshold=0.4::temperature=2``). :func:`lopr_models.checkpoint.describe_model` and
:func:`~lopr_models.checkpoint.load_model` go through the table; a new option is a new row.
``&`` separates an option's fields because ``lopr eval --models`` separates models with commas.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from .spec_fields import MAX_TEMPERATURE, number_field, option_fields

__all__ = ["SpecOption", "option_fields", "spec_option", "SPEC_OPTIONS"]


@dataclass(frozen=True)
class SpecOption:
    """``parse(options)``: the option's settings (one-line ``ValueError`` when bad); ``label(settings)``:
    what the model's label gains; ``wrap(model, settings, load)``: the wrapped model, where
    ``load(path)`` loads a checkpoint on the caller's device and weights (handed in by
    :func:`~lopr_models.checkpoint.load_model`, so that this module does not import it)."""

    key: str
    parse: Callable[[str], Any]
    label: Callable[[Any], str]
    wrap: Callable[[Any, Any, Callable[[str], Any]], Any]


_EGO_EXPECTED = "ego=cv (constant velocity) or ego=plan (the planned trajectory)"


def _ego(options: str) -> str:
    from .models.ego_warp import EGO_OPTIONS

    fields = option_fields(options, ("ego",), _EGO_EXPECTED)
    if fields["ego"] not in EGO_OPTIONS:
        raise ValueError(f"model option {options!r}: expected {_EGO_EXPECTED}")
    return EGO_OPTIONS[fields["ego"]]


def _wrap_ego(model, motion: str, load):
    from .models.ego_warp import EgoCompensated, EgoWarpConfig

    return EgoCompensated(model, EgoWarpConfig(motion=motion))


def _decode(options: str) -> dict:
    from .models.lopr import parse_decode_option

    return parse_decode_option(options)


def _wrap_decode(model, fields: dict, load):
    from .models.lopr import LOPR

    if not isinstance(model, LOPR):
        raise ValueError(f"model option decode= applies to a LOPR, {getattr(model, 'model_label', '')} is a "
                         f"{type(model).__name__}")
    return model.with_prediction(**fields)


def _decode_label(fields: dict) -> str:
    threshold = fields.get("change_threshold")
    return f"+decode:{fields['decode']}" + (f"@{threshold:g}" if threshold else "")


def _temperature(options: str) -> float:
    expected = f"temperature=TAU (a number in (0, {MAX_TEMPERATURE:g}])"
    raw = option_fields(options, ("temperature",), expected)["temperature"]
    return number_field(options, raw, expected, low=0.0, high=MAX_TEMPERATURE)


def _wrap_temperature(model, tau: float, load):
    from .models.lopr import LOPR

    if not isinstance(model, LOPR) or not model.is_stochastic:
        raise ValueError(f"model option temperature= applies to a stochastic LOPR, {getattr(model, 'model_label', '')} "
                         f"is a {'deterministic ' if isinstance(model, LOPR) else ''}{type(model).__name__}")
    return model.with_prediction(sample_temperature=tau)


def _diffusion(options: str):
    from .extras import diffusion_decoder_module
    from .models.refined import parse_refinement

    cfg = parse_refinement(options)
    diffusion_decoder_module()                  # a missing extra fails here, before any data is read
    if not Path(cfg.decoder).exists():
        raise FileNotFoundError(f"diffusion decoder {cfg.decoder} does not exist")
    return cfg


def _refined_label(cfg) -> str:
    from .models.refined import refined_label

    return refined_label("", cfg)


def _wrap_diffusion(model, cfg, load):
    from .extras import diffusion_decoder_module
    from .models.refined import DiffusionRefined

    decoder = load(cfg.decoder)
    if not isinstance(decoder, diffusion_decoder_module().DiffusionDecoder):
        raise ValueError(f"{cfg.decoder} holds a {type(decoder).__name__}, not a diffusion decoder")
    return DiffusionRefined(model, decoder, cfg)


SPEC_OPTIONS: dict[str, SpecOption] = {o.key: o for o in (
    SpecOption("ego", _ego, lambda motion: "+ego:" + ("cv" if motion == "constant_velocity" else "plan"), _wrap_ego),
    SpecOption("decode", _decode, _decode_label, _wrap_decode),
    SpecOption("temperature", _temperature, lambda tau: f"+temp:{tau:g}", _wrap_temperature),
    SpecOption("diffusion", _diffusion, lambda cfg: _refined_label(cfg), _wrap_diffusion),
)}


def spec_option(spec: str, options: str) -> SpecOption:
    """The handler of ``options`` (the part of ``spec`` after ``::``): the one whose key the options
    name, in any order (``sampler=ddim&diffusion=RUN``); a one-line error for none or several."""
    keys = {part.partition("=")[0] for part in options.split("&")}
    found = [o for k, o in SPEC_OPTIONS.items() if k in keys]
    if len(found) != 1:
        known = ", ".join(f"::{k}=..." for k in SPEC_OPTIONS)
        raise ValueError(f"model spec {spec!r}: {'unknown' if not found else 'more than one'} option in {options!r} "
                         f"(one of {known} per '::', or SEEN::fill=FILL)")
    return found[0]
