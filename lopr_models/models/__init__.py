"""The model zoo. Importing this package registers every built-in family with the registry, so the
lookups re-exported here (and from :mod:`lopr_models`) always see them."""
from ..registry import create_model, get_model_entry, list_models
from .base import Predictor
from . import fixed_frame, ego_warp, simvp, prednet, predrnn, vaegan, lopr, occworld, e3dlstm, taaconvlstm, map_fill  # noqa: F401  (each module registers its names)

__all__ = ["Predictor", "create_model", "get_model_entry", "list_models"]
