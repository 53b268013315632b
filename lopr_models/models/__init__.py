"""The model zoo. Importing this package registers every built-in model with the registry."""
from .base import Predictor, check_frozen_dataclass
from .fixed_frame import FixedFrame, FixedFrameConfig
from .vaegan import VAEGAN, VAEGANConfig, VAEGANLossConfig
from . import lopr as _lopr  # noqa: F401  (registers "lopr" and "lopr_deterministic")

__all__ = ["Predictor", "check_frozen_dataclass", "FixedFrame", "FixedFrameConfig", "VAEGAN", "VAEGANConfig",
           "VAEGANLossConfig"]
