"""The ``key=value&key=value`` fields of a model spec's option (``lopr_models.spec_options``).

A module of its own, importing nothing of the package, so that the models' own option parsers
(``parse_decode_option``, ``parse_refinement``) and the option table can share it without a circle.
"""
from __future__ import annotations

from typing import Sequence

__all__ = ["option_fields", "number_field", "MAX_TEMPERATURE"]

#: the largest prior temperature a LOPR takes (``LOPRConfig.sample_temperature``, ``RUN::temperature=TAU``)
MAX_TEMPERATURE = 100.0


def option_fields(options: str, keys: Sequence[str], expected: str) -> dict[str, str]:
    """``"k=v&k2=v2"`` -> ``{"k": "v", "k2": "v2"}``. ``ValueError`` naming the offending part and what is
    ``expected`` for a part without ``=``, a key not in ``keys`` or a key given twice."""
    fields: dict[str, str] = {}
    for part in options.split("&"):
        key, sep, value = part.partition("=")
        if not sep or key not in keys or key in fields:
            raise ValueError(f"model option {part!r}: expected {expected}")
        fields[key] = value
    return fields


def number_field(options: str, raw: str, expected: str, low: float | None = None, high: float | None = None) -> float:
    """The number ``raw`` of a field of ``options``, in ``(low, high]`` where given; otherwise a
    ``ValueError`` naming the options and what is ``expected``."""
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"model option {options!r}: expected {expected}") from None
    if value != value or (low is not None and not value > low) or (high is not None and not value <= high):
        raise ValueError(f"model option {options!r}: expected {expected}")
    return value
