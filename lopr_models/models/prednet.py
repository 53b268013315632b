"""PredNet (Lotter, Kreiman & Cox 2017, "Deep Predictive Coding Networks for Video Prediction and
Unsupervised Learning", ICLR), the recurrent predictive-coding network that Itkina et al. 2019
("Dynamic Environment Prediction in Urban Scenes using Recurrent Representation Learning") trained
on ego-centric occupancy grids.

A stack of ``L`` layers; layer ``l`` works at ``H / 2**l x W / 2**l`` and holds four kinds of units
(the code is this project's; the structure is the paper's and OpenSTL's)::

    A_l    target:     the input frame (l = 0), else maxpool2(ReLU(conv(E_{l-1})))    (B, stack_l, .., ..)
    Ahat_l prediction: ReLU(conv(R_l)), clipped at pixel_max for l = 0               (B, stack_l, .., ..)
    E_l    error:      [ReLU(A_l - Ahat_l), ReLU(Ahat_l - A_l)]                      (B, 2 stack_l, .., ..)
    R_l    ConvLSTM:   of [E_l(t-1), R_l(t-1), upsample2(R_{l+1}(t))], top layer first (B, r_stack_l, .., ..)

Each time step first updates every ``R_l`` top-down (the ConvLSTM gates use the hard sigmoid
``clip(0.2 x + 0.5, 0, 1)``, cell and output ``tanh``, as Lotter's Keras code), then computes
``Ahat_l`` and ``E_l`` bottom-up. ``Ahat_0`` at step ``t`` is the network's prediction of frame ``t``
made from frames ``0 ... t-1`` (at ``t = 0`` it only sees zero states, hence the zero time weight of
the first frame in the loss).

Forecasting (``predict``): the ``T_O`` observed frames are fed as the truth; from step ``T_O`` on the
input ``A_0`` is the network's own prediction of the previous step (Lotter's ``extrap_start_time``,
OpenSTL's ``extrapolation=True``), and the outputs ``Ahat_0`` at steps ``T_O ... T_O + horizon - 1``
are the forecast. The recurrence simply continues, so any horizon works and a longer forecast starts
with the shorter one. Deterministic: ``K`` samples are ``K`` identical copies. ``H`` and ``W`` must
be divisible by ``2 ** (L - 1)``. The observed frames can be any number (>= 1); ``observed`` is the
number the model is trained and evaluated with.

Training (:meth:`PredNet.training_losses`): the paper's loss, the weighted mean error-unit
activation while the network reads the true frames, plus a BCE term on its extrapolated forecast
(see the method).

Sizes:

* ``PredNetConfig()`` / ``prednet``: Lotter's KITTI and Itkina's 128 x 128 occupancy-grid network,
  stacks (1, 48, 96, 192) of 3 x 3 filters, 4 layers (6.91 M parameters for one channel);
* ``PredNetConfig.mmnist()``: OpenSTL's Moving-MNIST setting (``configs/mmnist/PredNet.py``: 10 -> 10
  frames of 1 x 64 x 64, stacks (1, 32, 64, 128, 256)): 12.51 M parameters, OpenSTL's model zoo
  says 12.5 M (checked in ``tests/test_prednet.py``);
* ``PredNetConfig.tiny()`` / ``prednet_tiny``: stacks (1, 4, 8, 16) (48 k parameters), for tests and smoke runs
  (5 -> 15 on 128 x 128 in about 0.1 s on one CPU thread).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..registry import register_model
from .base import Predictor

__all__ = ["PredNetConfig", "PredNet", "error_units"]

#: the BCE of the ``frames`` term reads ``eps + (1 - 2 eps) * Ahat_0``: finite where Ahat_0 is 0 or 1.
BCE_EPS = 1e-4


def _positive_ints(name: str, values) -> tuple[int, ...]:
    try:
        out = tuple(values)
    except TypeError:
        raise ValueError(f"PredNetConfig.{name} must be a sequence of positive integers, got {values!r}") from None
    for v in out:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v or v < 1:
            raise ValueError(f"PredNetConfig.{name} must hold positive integers, got {values!r}")
    return tuple(int(v) for v in out)


def _weights(name: str, values) -> tuple[float, ...]:
    try:
        out = tuple(values)
    except TypeError:
        raise ValueError(f"PredNetConfig.{name} must be a sequence of numbers, got {values!r}") from None
    for v in out:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 or v == float("inf"):
            raise ValueError(f"PredNetConfig.{name} must hold finite numbers >= 0, got {values!r}")
    return tuple(float(v) for v in out)


@dataclass(frozen=True)
class PredNetConfig:
    """Sizes and loss weights of PredNet (the names of Lotter's / OpenSTL's arguments, in snake case).

    ``stack_sizes[l]`` is the number of A / Ahat channels of layer ``l`` (``stack_sizes[0]`` is the
    input's ``channels``), ``r_stack_sizes[l]`` that of its ConvLSTM ``R_l``; ``a_filt_sizes`` (one
    fewer) are the kernels making ``A_{l+1}`` from ``E_l``, ``ahat_filt_sizes`` those making
    ``Ahat_l`` from ``R_l`` and ``r_filt_sizes`` those of the ConvLSTM gates (odd sizes, "same"
    padding). The number of layers is ``len(stack_sizes)``.
    """

    observed: int = 5
    channels: int = 1
    stack_sizes: tuple[int, ...] = (1, 48, 96, 192)
    r_stack_sizes: tuple[int, ...] = (1, 48, 96, 192)
    a_filt_sizes: tuple[int, ...] = (3, 3, 3)
    ahat_filt_sizes: tuple[int, ...] = (3, 3, 3, 3)
    r_filt_sizes: tuple[int, ...] = (3, 3, 3, 3)
    #: Ahat_0 is clipped at this value; <= 1 because it is an occupancy probability here.
    pixel_max: float = 1.0
    #: weight of each layer's mean error activation in the ``errors`` term ("L_0": layer 0 only;
    #: Lotter's "L_all" is (1, 0.1, 0.1, ...)).
    layer_loss_weights: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)
    #: weight of time step ``t`` in the ``errors`` term: ``time_loss_weights[min(t, len - 1)]``,
    #: normalised to sum to 1 over the window. The default is the paper's: 0 for the first frame
    #: (predicted from nothing), equal weights after.
    time_loss_weights: tuple[float, ...] = (0.0, 1.0)
    #: ``loss = errors_weight * errors + frames_weight * frames`` (see PredNet.training_losses).
    errors_weight: float = 1.0
    frames_weight: float = 1.0

    def __post_init__(self):
        for name in ("observed", "channels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v or v < 1:
                raise ValueError(f"PredNetConfig.{name} must be a positive integer, got {v!r}")
        for name in ("stack_sizes", "r_stack_sizes", "a_filt_sizes", "ahat_filt_sizes", "r_filt_sizes"):
            object.__setattr__(self, name, _positive_ints(name, getattr(self, name)))
        for name in ("layer_loss_weights", "time_loss_weights"):
            object.__setattr__(self, name, _weights(name, getattr(self, name)))
        n = len(self.stack_sizes)
        if n < 1:
            raise ValueError("PredNetConfig.stack_sizes needs at least one layer")
        if self.stack_sizes[0] != self.channels:
            raise ValueError(f"PredNetConfig.stack_sizes[0] is the input's channels ({self.channels}), "
                             f"got {self.stack_sizes[0]}")
        for name, want in (("r_stack_sizes", n), ("a_filt_sizes", n - 1), ("ahat_filt_sizes", n),
                           ("r_filt_sizes", n), ("layer_loss_weights", n)):
            got = len(getattr(self, name))
            if got != want:
                raise ValueError(f"PredNetConfig.{name} needs {want} entries for {n} layers "
                                 f"(len(stack_sizes){' - 1' if want == n - 1 else ''}), got {got}")
        for name in ("a_filt_sizes", "ahat_filt_sizes", "r_filt_sizes"):
            if any(k % 2 == 0 for k in getattr(self, name)):
                raise ValueError(f"PredNetConfig.{name} must be odd ('same' padding), got {getattr(self, name)}")
        if not self.time_loss_weights or self.time_loss_weights[-1] <= 0:
            raise ValueError("PredNetConfig.time_loss_weights must end with a positive weight (it applies to "
                             f"every later step), got {self.time_loss_weights}")
        if not (isinstance(self.pixel_max, (int, float)) and 0 < self.pixel_max <= 1):
            raise ValueError(f"PredNetConfig.pixel_max must be in (0, 1] (Ahat_0 is a probability), "
                             f"got {self.pixel_max!r}")
        for name in ("errors_weight", "frames_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < float("inf"):
                raise ValueError(f"PredNetConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.errors_weight == 0 and self.frames_weight == 0:
            raise ValueError("PredNetConfig.errors_weight and frames_weight cannot both be 0")

    @property
    def num_layers(self) -> int:
        return len(self.stack_sizes)

    @classmethod
    def mmnist(cls) -> "PredNetConfig":
        """OpenSTL's Moving-MNIST configuration (``configs/mmnist/PredNet.py``; 10 -> 10, 1 x 64 x 64)."""
        s = (1, 32, 64, 128, 256)
        return cls(observed=10, channels=1, stack_sizes=s, r_stack_sizes=s, a_filt_sizes=(3,) * 4,
                   ahat_filt_sizes=(3,) * 5, r_filt_sizes=(3,) * 5, layer_loss_weights=(1.0, 0.0, 0.0, 0.0, 0.0))

    @classmethod
    def tiny(cls) -> "PredNetConfig":
        """Small channels (the registered ``prednet_tiny``)."""
        return cls(**_TINY)


_TINY = dict(stack_sizes=(1, 4, 8, 16), r_stack_sizes=(1, 4, 8, 16))


def _hard_sigmoid(x: Tensor) -> Tensor:
    """Keras' hard sigmoid, the gate activation of Lotter's ConvLSTM."""
    return (0.2 * x + 0.5).clamp(0.0, 1.0)


def error_units(a: Tensor, ahat: Tensor) -> Tensor:
    """PredNet's error units ``[ReLU(A - Ahat), ReLU(Ahat - A)]``, concatenated on the channels
    (dim 1): ``(B, C, H, W)`` twice -> ``(B, 2C, H, W)``; the first half is where the target exceeds
    the prediction, the second where the prediction exceeds it. Zero where ``A == Ahat``."""
    return torch.cat([F.relu(a - ahat), F.relu(ahat - a)], dim=1)


def check_windows(observed: Tensor, future: Tensor) -> None:
    """``observed`` ``(B, T_O, H, W)`` and ``future`` ``(B, T_F, H, W)``, each with a frame, agree."""
    if observed.ndim != 4 or future.ndim != 4 or observed.shape[0] != future.shape[0] \
            or observed.shape[2:] != future.shape[2:]:
        raise ValueError(f"observed (B, T_O, H, W) and future (B, T_F, H, W) must agree, got "
                         f"{tuple(observed.shape)} and {tuple(future.shape)}")
    if observed.shape[1] < 1 or future.shape[1] < 1:
        raise ValueError("training_losses needs at least one observed and one future frame")


def soft_bce(preds: Tensor, future: Tensor) -> tuple[Tensor, Tensor]:
    """The binary cross-entropy of forecast probabilities ``preds`` against the true frames ``future``
    as soft targets, per cell, and its excess over the targets' mean binary entropy (detached: the KL
    divergence of the forecast from the truth, 0 for an exact forecast; soft targets give BCE a floor
    that is not zero)."""
    p = BCE_EPS + (1 - 2 * BCE_EPS) * preds
    target = future.to(p.dtype)
    bce = F.binary_cross_entropy(p, target)
    with torch.no_grad():
        t = target.clamp(BCE_EPS, 1 - BCE_EPS)
        entropy = -(target * t.log() + (1 - target) * (1 - t).log()).mean()
    return bce, bce.detach() - entropy


def single_channel(x: Tensor, channels: int, model: str, what: str, frames_api: str) -> Tensor:
    """``(B, T, H, W)`` L-OGMs as the ``(B, T, 1, H, W)`` frames of a model with ``channels`` input
    channels; a one-line error naming ``frames_api`` (the model's multi-channel entry) otherwise."""
    if channels != 1:
        raise ValueError(f"{model} has {channels} input channels; {what} takes (B, T, H, W) "
                         f"single-channel L-OGMs (use {frames_api} with (B, T, C, H, W))")
    return x[:, :, None]


def repeat_samples(forecast: Tensor, num_samples: int) -> Tensor:
    """A deterministic forecast ``(B, T, H, W)`` as ``num_samples`` identical samples ``(B, K, T, H, W)``."""
    return forecast[:, None].expand(-1, num_samples, -1, -1, -1).clone()


class _State(NamedTuple):
    """The recurrent state after a step: per layer R, the ConvLSTM cells C and the errors E; and
    Ahat_0 (what the next step reads when it extrapolates)."""

    r: list[Tensor]
    c: list[Tensor]
    e: list[Tensor]
    pred: Tensor


class _Layer(nn.Module):
    """One layer's convolutions: the ConvLSTM gates (i, f, g, o in one conv), Ahat and, below the
    top, the conv making the next layer's target from the errors."""

    def __init__(self, a_ch: int, r_ch: int, r_above: int, a_next: int, r_filt: int, ahat_filt: int,
                 a_filt: int):
        super().__init__()
        self.gates = nn.Conv2d(2 * a_ch + r_ch + r_above, 4 * r_ch, r_filt, padding=r_filt // 2)
        self.ahat = nn.Conv2d(r_ch, a_ch, ahat_filt, padding=ahat_filt // 2)
        self.target = nn.Conv2d(2 * a_ch, a_next, a_filt, padding=a_filt // 2) if a_next else None


@register_model("prednet", config=PredNetConfig)
@register_model("prednet_tiny", config=PredNetConfig, **_TINY)
class PredNet(Predictor):
    """PredNet (module docstring). Deterministic."""

    #: the terms :meth:`training_losses` returns, "loss" first (the baseline trainer logs them).
    training_terms = ("loss", "errors", "frames", "frames_excess")

    def __init__(self, config: PredNetConfig):
        super().__init__(config)
        s, r, n = config.stack_sizes, config.r_stack_sizes, config.num_layers
        self.layers = nn.ModuleList(
            _Layer(s[l], r[l], r[l + 1] if l + 1 < n else 0, s[l + 1] if l + 1 < n else 0, config.r_filt_sizes[l],
                   config.ahat_filt_sizes[l], config.a_filt_sizes[l] if l + 1 < n else 1)
            for l in range(n))
        for conv in self.modules():            # zero biases, as Lotter's Keras layers and OpenSTL
            if isinstance(conv, nn.Conv2d):
                nn.init.zeros_(conv.bias)

    # ---------------------------------------------------------------------------------- one step
    def _check_frames(self, frames: Tensor) -> None:
        n, c = self.config.num_layers, self.config.channels
        if frames.ndim != 5 or frames.shape[2] != c:
            raise ValueError(f"PredNet frames must be (B, T, {c}, H, W), got {tuple(frames.shape)}")
        h, w = frames.shape[-2:]
        f = 2 ** (n - 1)
        if h % f or w % f:
            raise ValueError(f"PredNet with {n} layers needs H and W divisible by 2 ** {n - 1} = {f}, "
                             f"got {h} x {w}")

    def _zero_state(self, like: Tensor) -> _State:
        """Zero R, C, E for frames shaped like ``like`` ``(B, C, H, W)``."""
        b, _, h, w = like.shape
        cfg = self.config
        z = lambda ch, l: like.new_zeros(b, ch, h >> l, w >> l)     # noqa: E731
        r = [z(cfg.r_stack_sizes[l], l) for l in range(cfg.num_layers)]
        c = [z(cfg.r_stack_sizes[l], l) for l in range(cfg.num_layers)]
        e = [z(2 * cfg.stack_sizes[l], l) for l in range(cfg.num_layers)]
        return _State(r, c, e, like.new_zeros(like.shape))

    def _top_down(self, state: _State) -> tuple[list[Tensor], list[Tensor], Tensor]:
        """The ConvLSTMs, top layer first: new R and C per layer, and Ahat_0 from the new R_0."""
        n = self.config.num_layers
        r, c = [None] * n, [None] * n
        for l in reversed(range(n)):
            inputs = [state.e[l], state.r[l]]
            if l + 1 < n:
                inputs.append(F.interpolate(r[l + 1], scale_factor=2, mode="nearest"))
            i, f, g, o = self.layers[l].gates(torch.cat(inputs, 1)).chunk(4, dim=1)
            c[l] = _hard_sigmoid(f) * state.c[l] + _hard_sigmoid(i) * torch.tanh(g)
            r[l] = _hard_sigmoid(o) * torch.tanh(c[l])
        pred = F.relu(self.layers[0].ahat(r[0])).clamp(max=self.config.pixel_max)
        return r, c, pred

    def _bottom_up(self, a: Tensor, r: list[Tensor], pred: Tensor) -> list[Tensor]:
        """The error units of every layer given the input ``a`` (layer 0's target) and the new R."""
        errors = []
        for l, layer in enumerate(self.layers):
            ahat = pred if l == 0 else F.relu(layer.ahat(r[l]))
            errors.append(error_units(a, ahat))
            if layer.target is not None:
                a = F.max_pool2d(F.relu(layer.target(errors[-1])), 2)
        return errors

    def unroll(self, frames: Tensor | None = None, free_steps: int = 0, state: _State | None = None,
               errors_of_last: bool = True) -> tuple[Tensor, list[Tensor], _State | None]:
        """Run the recurrence: first over ``frames`` ``(B, T, C, H, W)`` fed as the truth, then
        ``free_steps`` more steps, each fed the previous step's Ahat_0.

        Args:
            frames: true frames (``None``: none, then ``state`` is required).
            free_steps: extrapolation steps after them.
            state: the state to continue from (``None``: zeros, the start of a sequence).
            errors_of_last: compute the error units of the last step (a forecast does not need them;
                then the returned state is ``None``).

        Returns:
            ``(preds, layer_errors, state)``: the Ahat_0 of every step ``(B, steps, C, H, W)``, per
            step the mean error-unit activation of each layer ``(B, L)``, and the final state.
        """
        if frames is None and state is None:
            raise ValueError("PredNet.unroll needs frames or a state to continue from")
        if frames is not None:
            self._check_frames(frames)
            if state is None:
                state = self._zero_state(frames[:, 0])
        inputs = ([frames[:, t] for t in range(frames.shape[1])] if frames is not None else []) + [None] * free_steps
        preds, layer_errors = [], []
        for k, a in enumerate(inputs):
            r, c, pred = self._top_down(state)
            preds.append(pred)
            if k == len(inputs) - 1 and not errors_of_last:
                return torch.stack(preds, 1), layer_errors, None
            e = self._bottom_up(state.pred if a is None else a, r, pred)
            layer_errors.append(torch.stack([x.mean(dim=(1, 2, 3)) for x in e], 1))
            state = _State(r, c, e, pred)
        if not preds:
            return state.pred.new_zeros(state.pred.shape[0], 0, *state.pred.shape[1:]), layer_errors, state
        return torch.stack(preds, 1), layer_errors, state

    def forecast(self, observed: Tensor, horizon: int) -> Tensor:
        """``(B, T_O, C, H, W)`` observed frames -> ``(B, horizon, C, H, W)`` extrapolated Ahat_0."""
        _, _, state = self.unroll(observed)
        preds, _, _ = self.unroll(None, horizon, state, errors_of_last=False)
        return preds

    def _single_channel(self, x: Tensor, what: str) -> Tensor:
        return single_channel(x, self.config.channels, "PredNet", what, "unroll / forecast")

    def _predict(self, observed: Tensor, horizon: int, num_samples: int, conditioning: dict,
                 generator: torch.Generator | None) -> Tensor:
        return repeat_samples(self.forecast(self._single_channel(observed, "predict"), horizon)[:, :, 0], num_samples)

    # ---------------------------------------------------------------------------------- training
    def time_weights(self, steps: int, device=None) -> Tensor:
        """The ``errors`` term's weights of ``steps`` time steps (``time_loss_weights``, normalised)."""
        tw = self.config.time_loss_weights
        w = torch.tensor([tw[min(t, len(tw) - 1)] for t in range(steps)], dtype=torch.float32, device=device)
        return w / w.sum() if float(w.sum()) > 0 else w

    def training_losses(self, observed: Tensor, future: Tensor, step: int,
                        generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """PredNet's objective on windows ``observed`` ``(B, T_O, H, W)`` and ``future``
        ``(B, T_F, H, W)`` (probabilities in [0, 1]); ``step`` and ``generator`` are unused (no
        curriculum, no randomness).

        The observed frames are read once; from the state they leave, two branches run ``T_F`` steps:

        * ``errors`` (the paper's loss; Lotter's "error" output mode, OpenSTL's training loss): the
          network reads the true future frames; the mean activation of each layer's error units,
          weighted by ``layer_loss_weights`` and, over all ``T_O + T_F`` steps, by the normalised
          ``time_loss_weights`` (0 for the first frame, equal after), averaged over the batch.
          Step ``t``'s errors compare the prediction made from frames ``< t`` with frame ``t``: it is
          next-frame prediction with teacher forcing.
        * ``frames``: the network extrapolates as in :meth:`predict` (fed its own Ahat_0 after
          ``T_O``); the binary cross-entropy of its ``T_F`` forecast frames against the true future
          frames as soft targets, per cell. The project evaluates multi-step forecasts, which the
          teacher-forced errors never exercise (what a network fed its own outputs does drifts away
          from what it learnt on true frames); Itkina et al. trained their t+5 occupancy models on
          extrapolated frames for the same reason.

        ``loss = errors_weight * errors + frames_weight * frames`` (both weights 1 by default).
        ``frames_excess`` (logged, not optimised separately) is ``frames`` minus the mean binary
        entropy of the targets, i.e. the KL divergence of the forecast from the truth: soft targets
        give BCE a floor that is not zero, the excess goes to zero when the forecast is exact.
        """
        check_windows(observed, future)
        cfg = self.config
        obs, fut = self._single_channel(observed, "training_losses"), self._single_channel(future, "training_losses")
        t_o, t_f = obs.shape[1], fut.shape[1]
        _, err_obs, state = self.unroll(obs)
        _, err_fut, _ = self.unroll(fut, state=state)
        per_step = torch.stack(err_obs + err_fut, 1)                      # (B, T_O + T_F, L)
        layer_w = per_step.new_tensor(cfg.layer_loss_weights)
        errors = ((per_step * layer_w).sum(-1) * self.time_weights(t_o + t_f, per_step.device)).sum(-1).mean()
        preds, _, _ = self.unroll(None, t_f, state, errors_of_last=False)  # (B, T_F, 1, H, W)
        frames, excess = soft_bce(preds[:, :, 0], future)
        loss = cfg.errors_weight * errors + cfg.frames_weight * frames
        return {"loss": loss, "errors": errors.detach(), "frames": frames.detach(), "frames_excess": excess}
