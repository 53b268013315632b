"""Optional extras, imported on first use with a one-line error that names the extra to install."""
from __future__ import annotations

import importlib

__all__ = ["MissingExtraError", "diffusion_decoder_module"]


class MissingExtraError(ValueError):
    """A feature needs an optional dependency that is not installed (a user error, not a bug: the
    command-line tools report it in one line)."""


def diffusion_decoder_module():
    """:mod:`lopr_models.models.diffusion_decoder` (which registers the decoder), or
    :class:`MissingExtraError` when diffusers, its optional dependency, is missing."""
    try:
        return importlib.import_module("lopr_models.models.diffusion_decoder")
    except ImportError as e:
        missing = getattr(e, "name", None) or str(e)
        if not str(missing).startswith("diffusers"):
            raise
        raise MissingExtraError(f"the diffusion decoder needs diffusers, which is not installed ({e}); "
                                "install the 'diffusion' extra (pip install 'ogmkit[diffusion]').") from None
