"""The model zoo. Importing this package registers every built-in model with the registry."""
from .base import Predictor, check_frozen_dataclass
from .fixed_frame import FixedFrame, FixedFrameConfig

__all__ = ["Predictor", "check_frozen_dataclass", "FixedFrame", "FixedFrameConfig"]
