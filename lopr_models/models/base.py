"""The common predictor interface of the model zoo.

Every forecasting model is a :class:`Predictor`: a ``torch.nn.Module`` built from one frozen
dataclass config (``model.config``) that turns ``T_O`` observed L-OGM frames into ``K`` sampled
futures of ``horizon`` frames::

    out = model.predict(observed, horizon=10, num_samples=10, generator=g)
    # observed: (B, T_O, H, W) occupancy probabilities in [0, 1]
    # out:      (B, K, horizon, H, W) occupancy probabilities in [0, 1]

Subclasses implement :meth:`Predictor._predict`; :meth:`Predictor.predict` validates the arguments
and the result so every model honours the same contract. Devices are never hard-coded: a model
lives where ``model.to(device)`` put it (:attr:`Predictor.device`, which also works for models
without parameters), and outputs are on the device of ``observed``. Gradients are left to the
caller: wrap evaluation in ``torch.inference_mode()``.
"""
from __future__ import annotations

import abc
import dataclasses
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["Predictor", "check_frozen_dataclass", "require_predictor", "conditioning_for", "use_grid"]


def check_frozen_dataclass(config: Any) -> None:
    """Raise ``TypeError`` unless ``config`` is an instance of a frozen dataclass."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"a model config must be a dataclass instance, got {type(config).__name__}")
    if not type(config).__dataclass_params__.frozen:
        raise TypeError(f"model config {type(config).__name__} must be a frozen dataclass "
                        "(@dataclass(frozen=True))")


def check_training_window(name: str, observed, future, built_for: int) -> tuple[int, int]:
    """The training contract's inputs: ``observed`` ``(B, T_O, H, W)`` with ``T_O == built_for`` and
    ``future`` ``(B, T_F >= 1, H, W)`` of the same B, H, W. Returns ``(T_O, T_F)``; one-line errors
    naming the model."""
    if observed.ndim != 4 or future.ndim != 4:
        raise ValueError(f"{name}: observed and future must be (B, T, H, W), got {tuple(observed.shape)} "
                         f"and {tuple(future.shape)}")
    if observed.shape[0] != future.shape[0] or observed.shape[2:] != future.shape[2:]:
        raise ValueError(f"{name}: observed {tuple(observed.shape)} and future {tuple(future.shape)} must "
                         "share B, H and W")
    t_obs, t_fut = observed.shape[1], future.shape[1]
    if t_obs != built_for:
        raise ValueError(f"{name} was built for {built_for} observed frames, got {t_obs}")
    if t_fut < 1:
        raise ValueError(f"{name}: training needs at least one future frame")
    return t_obs, t_fut


def conditioning_for(model: Any, conditioning: dict | None) -> dict:
    """The entries of ``conditioning`` that ``model`` declares in its ``conditioning_keys`` (what a
    wrapper passes on to the model inside it)."""
    keys = getattr(model, "conditioning_keys", ())
    return {k: v for k, v in (conditioning or {}).items() if k in keys}


def require_predictor(model: Any, name: str = "") -> "Predictor":
    """``model`` when it is a :class:`Predictor`; a ``TypeError`` saying what it is otherwise."""
    if not isinstance(model, Predictor):
        raise TypeError(f"{name or type(model).__name__} holds a {type(model).__name__}, which does not forecast "
                        "(a Predictor is needed)")
    return model


class Predictor(nn.Module, abc.ABC):
    """Abstract L-OGM sequence forecaster.

    Attributes:
        config: the frozen dataclass the model was built from (all a checkpoint needs besides the
            weights; see :mod:`lopr_models.registry`).
        registry_name: the name under which :func:`lopr_models.create_model` built it
            (``None`` for a model constructed directly; saving then looks the class up).
        conditioning_keys: the conditioning inputs it reads (see below).
    """

    config: Any
    registry_name: str | None = None
    #: the conditioning inputs the model reads from ``predict(..., conditioning=...)``: a subset of
    #: ``camera``, ``map``, ``trajectory``, ``pose``, ``location``. The evaluation harness and
    #: ``lopr predict`` load exactly these modalities. Set it per instance when it depends on the config.
    conditioning_keys: tuple[str, ...] = ()

    def __init__(self, config: Any):
        super().__init__()
        check_frozen_dataclass(config)
        self.config = config
        # Empty, non-persistent: follows .to(device) so that parameterless models know their
        # device, and never appears in the state dict.
        self.register_buffer("_device_anchor", torch.empty(0), persistent=False)

    # ---------------------------------------------------------------------------------------------
    @property
    def is_stochastic(self) -> bool:
        """True when different samples (and generators) give different forecasts."""
        return False

    @property
    def device(self) -> torch.device:
        return self._device_anchor.device

    # ---------------------------------------------------------------------------------------------
    def predict(self, observed: Tensor, horizon: int, num_samples: int = 1,
                conditioning: dict | None = None, generator: torch.Generator | None = None) -> Tensor:
        """Forecast ``horizon`` frames, ``num_samples`` times.

        Args:
            observed: ``(B, T_O, H, W)`` floating tensor of occupancy probabilities in ``[0, 1]``.
            horizon: number of future frames (>= 1).
            num_samples: K, the number of sampled futures (>= 1). Deterministic models return K
                identical copies.
            conditioning: optional extra inputs (e.g. camera features, ego actions), model specific;
                models ignore keys they do not use.
            generator: source of randomness for stochastic models (on the sampling device); with
                the same generator state a model must return the same samples.

        Returns:
            ``(B, K, horizon, H, W)`` probabilities in ``[0, 1]``, on ``observed``'s device.
        """
        if not isinstance(observed, Tensor):
            raise TypeError(f"observed must be a torch.Tensor, got {type(observed).__name__}")
        if observed.ndim != 4:
            raise ValueError(f"observed must have shape (B, T_O, H, W), got {tuple(observed.shape)}")
        if not observed.is_floating_point():
            raise TypeError(f"observed must be floating point probabilities, got {observed.dtype}")
        if observed.shape[1] < 1:
            raise ValueError("need at least one observed frame")
        if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        if isinstance(num_samples, bool) or int(num_samples) != num_samples or num_samples < 1:
            raise ValueError(f"num_samples must be a positive integer, got {num_samples!r}")
        if observed.numel() and bool(((observed < 0) | (observed > 1) | observed.isnan()).any()):
            raise ValueError("observed must hold probabilities in [0, 1]")
        horizon, num_samples = int(horizon), int(num_samples)
        out = self._predict(observed, horizon, num_samples, conditioning or {}, generator)
        b, _, h, w = observed.shape
        expected = (b, num_samples, horizon, h, w)
        if tuple(out.shape) != expected:
            raise RuntimeError(f"{type(self).__name__}._predict returned shape {tuple(out.shape)}, "
                               f"expected {expected}")
        return out

    @abc.abstractmethod
    def _predict(self, observed: Tensor, horizon: int, num_samples: int, conditioning: dict,
                 generator: torch.Generator | None) -> Tensor:
        """Model-specific forecast; arguments already validated (``conditioning`` is a dict)."""

    def forward(self, observed: Tensor, horizon: int, num_samples: int = 1,
                conditioning: dict | None = None, generator: torch.Generator | None = None) -> Tensor:
        return self.predict(observed, horizon, num_samples, conditioning, generator)

    def extra_repr(self) -> str:
        return repr(self.config)


def use_grid(model: nn.Module, grid) -> nn.Module:
    """Give every part of ``model`` that moves grids with the ego (the ego warps, ``MODEL::ego=``,
    ``::fill=``, a LOPR with ``ego_frame``) the geometry of the store it forecasts: ``grid``, an
    :class:`ogmkit.grid.GridSpec` (cell size, ego offset). Without it those parts assume the build's
    default grid (1/3 m cells, ego at the centre), which for a store built otherwise moves every
    cell by the wrong distance. Parts without geometry are left alone. Returns ``model``."""
    for part in model.modules():
        adopt = getattr(part, "adopt_grid", None)
        if adopt is not None:
            adopt(grid)
    return model

