"""TAAConvLSTM (Lange, Itkina & Kochenderfer 2020, "Attention Augmented ConvLSTM for Environment
Prediction", arXiv 2010.09662): PredNet (Lotter et al. 2017, see :mod:`.prednet`) on ego-centric
occupancy grids whose top ConvLSTM is a *Temporal Attention Augmented* ConvLSTM: the recurrent
(hidden-to-gate) convolution of every gate is augmented with attention from the current hidden state
over hidden states of past time steps. (SAAConvLSTM, the paper's self-attention variant, attends over
the current hidden state only; it is not built here.)

Where the facts come from. The abstract (ar5iv.labs.arxiv.org/html/2010.09662) gives the two cells
and the KITTI / Waymo occupancy-grid task; the rest of the paper's text was not reachable here, so the
sizes are those of the authors' code, github.com/sisl/AttentionAugmentedConvLSTM (read for facts, no
code taken): ``configs/PredNet_with_TAAConvLSTM_Kitti.yaml`` (4-layer PredNet on 128 x 128 grids,
stacks (48, 96, 192) above the input, 3 x 3 filters, layer types ``[ConvLSTM, ConvLSTM, ConvLSTM,
TAAConvLSTM]``, ``attention_horizon: 4``, ``Nh: 4``, key/query and value depths ``250`` per mille of
the layer's channels), ``model/TAAConvLSTMCell.py``, ``TAAConv2d.py``, ``SpatioTemporalAttention.py``,
``SpatialAttention.py`` and ``model.py`` (the structure below), ``scripts/train_t_5.py`` (the loss).

Shapes (one time step; ``L`` layers, layer ``l`` at ``H / 2**l x W / 2**l``, ``N`` its positions)::

    PredNet units per layer as in .prednet: A_l, Ahat_l = ReLU(conv(R_l)) (Ahat_0: sigmoid, below),
    E_l = [ReLU(A_l - Ahat_l), ReLU(Ahat_l - A_l)], top-down update of R_l, bottom-up errors.
    plain layer:  R_l, C_l = ConvLSTM([R_l, E_l, up(R_{l+1})], C_l)          sigmoid gates, no peepholes
    TAA layer:    gate_k = W_xk * [E_l, up(R_{l+1})]  +  [W_hk * R_l ; TA_k(R_l, S)]  (+ peephole on C)
                  TA_k: per head, query Wq R_l (B, N, d_k), keys / values Wk S_j, Wv S_j of each of the
                  ``attention_horizon`` attended past states S_j (B, N, d_k / d_v); softmax over the N
                  positions of S_j plus Bello et al.'s relative-position logits; heads -> 1x1 conv to d_v
                  channels; the per-state outputs are summed with learned temporal weights.
                  W_hk gives C_l - d_v channels, TA_k the other d_v (the attention-augmented conv).

with ``d_k = int(key_ratio * C_l)`` and ``d_v = int(value_ratio * C_l)`` per head (the code's 250 per
mille: 48 for the 192-channel top layer), and forget bias 1. The four gates have four attention
modules; here they are evaluated as one with ``4 x num_heads`` heads and a grouped output conv (the
same parameters and arithmetic). The stored states are the layer's last ``history_window`` (10)
hidden states; at each step ``attention_horizon`` (4) of them are attended, at window offsets
``floor(k n / A)``, ``k = 0 .. A-1``, of the ``n <= history_window`` stored (the code's
``np.linspace(max(len - 10, 1), len, A, endpoint=False)``); before the first state exists, the zero
initial state (:meth:`TAAConvLSTM.attended_offsets`).

Forecasting: the observed frames are fed as the truth, then the network's own previous Ahat_0 (the
code's ``extrap_start_time``); Ahat_0 at steps ``T_O ... T_O + horizon - 1`` is the forecast, so any
horizon works and a longer forecast starts with a shorter one. Deterministic (``K`` identical copies).
``H`` and ``W`` must be divisible by ``2 ** (L - 1)``.

Training (:meth:`TAAConvLSTM.training_losses`): the authors trained in "t+5" mode (first frames
teacher-forced, then extrapolated) with ``0.5 * mean |y - Ahat|`` on the extrapolated frames; here the
same roll-out is scored with BCE against the future frames as soft targets (the project's loss).

Deviations, the paper / code being tied to one image size: the peephole weights are per channel
(the code's are ``(1, C, H, W)``), and the relative-position embeddings cover offsets up to
``max_relative_distance`` (15), clipped beyond (the code's are ``2 W - 1`` rows, i.e. 15 for the
16 x 16 top layer of a 128 x 128 grid, where the two agree); the temporal weights start at ``1 / A``
(an average; the code's 1x1 conv starts random). ``Ahat_0`` is ``sigmoid(conv(R_0))`` where the code
has PredNet's ReLU clipped at 1: trained on the BCE alone, the clipped ReLU has no gradient where it is
0 and the tiny model's loss did not move in 150 steps. Single-channel L-OGMs (the code's KITTI grids
had 2). ``attention_layers=()`` gives the code's plain-ConvLSTM PredNet (an ablation).

Cost: per step and sample, 4 gates x ``num_heads`` x ``attention_horizon`` softmaxes over ``N x N``
(``N = 256`` for the 16 x 16 top layer of a 128 x 128 grid): most of a CPU training step of the
4-layer models; the 5-layer ``small`` puts the attention at 8 x 8.

Parameters (independent of the grid size): ``TAAConvLSTMConfig()`` / ``taaconvlstm``, the authors'
128 x 128 network, 7,072,266 (the authors' code would have 7,219,146 for one channel, the difference
being its per-position peepholes; 7.22 M with its 2 KITTI channels; neither the abstract nor the code's
README gives a count); ``.mmnist()`` (OpenSTL's PredNet Moving-MNIST stacks (1, 32, 64, 128, 256) with a
TAA top layer, 10 -> 10 frames; no OpenSTL figure exists for this model) 12,792,970; ``.tiny()`` /
``taaconvlstm_tiny`` (stacks (1, 4, 8, 16)) 50,746; ``.small()`` (five layers, stacks
(1, 4, 8, 16, 32)) 202,714.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..registry import register_model
from .base import Predictor
from .prednet import check_windows, error_units, repeat_samples, single_channel, soft_bce

__all__ = ["TAAConvLSTMConfig", "TAAConvLSTM", "TemporalAttention", "TAAConvLSTMCell"]


def _ints(name: str, values, minimum: int = 1) -> tuple[int, ...]:
    try:
        out = tuple(values)
    except TypeError:
        raise ValueError(f"TAAConvLSTMConfig.{name} must be a sequence of integers, got {values!r}") from None
    if any(isinstance(v, bool) or not isinstance(v, int) or v < minimum for v in out):
        raise ValueError(f"TAAConvLSTMConfig.{name} must hold integers >= {minimum}, got {values!r}")
    return out


@dataclass(frozen=True)
class TAAConvLSTMConfig:
    """PredNet sizes (as :class:`.prednet.PredNetConfig`) plus the temporal attention's."""

    observed: int = 5
    channels: int = 1
    stack_sizes: tuple[int, ...] = (1, 48, 96, 192)
    r_stack_sizes: tuple[int, ...] = (1, 48, 96, 192)
    a_filt_sizes: tuple[int, ...] = (3, 3, 3)
    ahat_filt_sizes: tuple[int, ...] = (3, 3, 3, 3)
    r_filt_sizes: tuple[int, ...] = (3, 3, 3, 3)
    attention_layers: tuple[int, ...] = (-1,)   #: TAAConvLSTM layers (negative: from the top); others plain
    attention_horizon: int = 4                  #: past hidden states attended per step
    history_window: int = 10                    #: the attended states are picked from this many last ones
    num_heads: int = 4
    key_ratio: float = 0.25                     #: d_k per head / layer channels (the code's 250 per mille)
    value_ratio: float = 0.25                   #: d_v per head / layer channels
    max_relative_distance: int = 15
    forget_bias: float = 1.0

    def __post_init__(self):
        for name in ("observed", "channels", "attention_horizon", "history_window", "num_heads",
                     "max_relative_distance"):
            _ints(name, (getattr(self, name),))
        for name in ("stack_sizes", "r_stack_sizes", "a_filt_sizes", "ahat_filt_sizes", "r_filt_sizes"):
            object.__setattr__(self, name, _ints(name, getattr(self, name)))
        n = len(self.stack_sizes)
        if n < 1 or self.stack_sizes[0] != self.channels:
            raise ValueError(f"TAAConvLSTMConfig.stack_sizes must start with channels={self.channels}, "
                             f"got {self.stack_sizes}")
        for name, want in (("r_stack_sizes", n), ("a_filt_sizes", n - 1), ("ahat_filt_sizes", n),
                           ("r_filt_sizes", n)):
            if len(getattr(self, name)) != want:
                raise ValueError(f"TAAConvLSTMConfig.{name} needs {want} entries for {n} layers")
            if any(k % 2 == 0 for k in getattr(self, name)) and name != "r_stack_sizes":
                raise ValueError(f"TAAConvLSTMConfig.{name} must be odd ('same' padding)")
        layers = tuple(sorted({int(l) % n for l in _ints("attention_layers", self.attention_layers, -n)}))
        if any(l >= n for l in self.attention_layers) or len(layers) != len(self.attention_layers):
            raise ValueError(f"TAAConvLSTMConfig.attention_layers must be distinct layer indices in "
                             f"[-{n}, {n}), got {self.attention_layers!r}")
        object.__setattr__(self, "attention_layers", layers)
        if self.attention_horizon > self.history_window:
            raise ValueError("TAAConvLSTMConfig.attention_horizon cannot exceed history_window")
        for name in ("key_ratio", "value_ratio"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 1:
                raise ValueError(f"TAAConvLSTMConfig.{name} must be in (0, 1], got {v!r}")
        for l in layers:
            if min(self.key_depth(l), self.value_depth(l)) < 1:
                raise ValueError(f"TAAConvLSTMConfig: layer {l} has {self.r_stack_sizes[l]} channels, too "
                                 "few for key_ratio / value_ratio (d_k and d_v must be >= 1)")
        if not (isinstance(self.forget_bias, (int, float)) and math.isfinite(self.forget_bias)):
            raise ValueError(f"TAAConvLSTMConfig.forget_bias must be finite, got {self.forget_bias!r}")

    @property
    def num_layers(self) -> int:
        return len(self.stack_sizes)

    def key_depth(self, layer: int) -> int:
        return int(self.key_ratio * self.r_stack_sizes[layer])

    def value_depth(self, layer: int) -> int:
        return int(self.value_ratio * self.r_stack_sizes[layer])

    @classmethod
    def mmnist(cls) -> "TAAConvLSTMConfig":
        """OpenSTL's PredNet Moving-MNIST stacks (10 -> 10, 1 x 64 x 64) with a TAA top layer."""
        s = (1, 32, 64, 128, 256)
        return cls(observed=10, stack_sizes=s, r_stack_sizes=s, a_filt_sizes=(3,) * 4,
                   ahat_filt_sizes=(3,) * 5, r_filt_sizes=(3,) * 5)

    @classmethod
    def tiny(cls) -> "TAAConvLSTMConfig":
        """Stacks (1, 4, 8, 16) (the registered ``taaconvlstm_tiny``), for tests and smoke runs."""
        return cls(**_TINY)

    @classmethod
    def small(cls) -> "TAAConvLSTMConfig":
        """Five layers, stacks (1, 4, 8, 16, 32), TAA top layer at H / 16 (8 x 8 on 128 x 128 grids, where
        the attention costs little; at the tiny's 16 x 16 top layer it dominates): the size proposed for
        the CPU results table."""
        return cls(**_SMALL)


_TINY = dict(stack_sizes=(1, 4, 8, 16), r_stack_sizes=(1, 4, 8, 16))
_SMALL = dict(stack_sizes=(1, 4, 8, 16, 32), r_stack_sizes=(1, 4, 8, 16, 32), a_filt_sizes=(3,) * 4,
              ahat_filt_sizes=(3,) * 5, r_filt_sizes=(3,) * 5)


def _offsets(n: int, r: int, device) -> Tensor:
    """``(n, n)`` indices into ``2 r + 1`` embeddings of the clipped offset ``j - i`` (query ``i``, key ``j``)."""
    i = torch.arange(n, device=device)
    return (i[None, :] - i[:, None]).clamp(-r, r) + r


class TemporalAttention(nn.Module):
    """``gates`` attention modules evaluated together: query the current hidden state, attend over
    each of ``horizon`` past states, fuse the per-state outputs with learned weights (module docstring).

    ``forward(h (B, C, H, W), past (B, A, C, H, W)) -> (B, gates, d_v, H, W)``."""

    def __init__(self, channels: int, gates: int, heads: int, dk: int, dv: int, horizon: int, max_rel: int):
        super().__init__()
        self.gates, self.heads, self.dk, self.dv, self.max_rel = gates, heads, dk, dv, max_rel
        gh = gates * heads
        self.q = nn.Conv2d(channels, gh * dk, 1)
        self.k = nn.Conv2d(channels, gh * dk, 1)
        self.v = nn.Conv2d(channels, gh * dv, 1)
        self.out = nn.Conv2d(gh * dv, gates * dv, 1, groups=gates)
        self.rel_w = nn.Parameter(torch.randn(gates, 2 * max_rel + 1, dk))   # shared by a gate's heads
        self.rel_h = nn.Parameter(torch.randn(gates, 2 * max_rel + 1, dk))
        self.temporal = nn.Parameter(torch.full((gates, horizon), 1.0 / horizon))

    def _qkv(self, h: Tensor, past: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Scaled queries ``(B, 1, GH, N, d_k)``, keys ``(B, A, GH, N, d_k)``, values ``(B, A, GH, N, d_v)``
        and the relative-position logits ``(B, 1, GH, N, N)`` (Bello et al.: ``q_i . r_{x_j - x_i}
        + q_i . r_{y_j - y_i}``, the scaled query, offsets clipped at ``max_rel``)."""
        b, a, c, hh, ww = past.shape
        gh, n = self.gates * self.heads, hh * ww
        q = self.q(h).reshape(b, gh, self.dk, hh, ww).permute(0, 1, 3, 4, 2) * self.dk ** -0.5  # (B,GH,H,W,dk)
        flat = past.reshape(b * a, c, hh, ww)
        k = self.k(flat).reshape(b, a, gh, self.dk, n).transpose(3, 4)
        v = self.v(flat).reshape(b, a, gh, self.dv, n).transpose(3, 4)
        emb_w = self.rel_w.repeat_interleave(self.heads, 0)[:, _offsets(ww, self.max_rel, h.device)]  # (GH,W,W,dk)
        emb_h = self.rel_h.repeat_interleave(self.heads, 0)[:, _offsets(hh, self.max_rel, h.device)]  # (GH,H,H,dk)
        rel_w = torch.einsum("bgyxd,gxjd->bgyxj", q, emb_w)                       # key column j
        rel_h = torch.einsum("bgyxd,gyid->bgyxi", q, emb_h)                       # key row i
        rel = (rel_h[..., :, None] + rel_w[..., None, :]).reshape(b, 1, gh, n, n)
        return q.reshape(b, 1, gh, n, self.dk), k, v, rel

    def attention_weights(self, h: Tensor, past: Tensor) -> Tensor:
        """Softmax weights ``(B, A, gates * heads, N, N)``: query position, key position of past state
        ``a`` (each row sums to 1); what :meth:`forward` applies to the values (it uses a fused kernel)."""
        q, k, _, rel = self._qkv(h, past)
        return torch.softmax(q @ k.transpose(-1, -2) + rel, dim=-1)

    def forward(self, h: Tensor, past: Tensor) -> Tensor:
        b, a, _, hh, ww = past.shape
        q, k, v, rel = self._qkv(h, past)
        per_state = F.scaled_dot_product_attention(q.expand(-1, a, -1, -1, -1), k, v,
                                                   attn_mask=rel.expand(-1, a, -1, -1, -1), scale=1.0)
        per_state = self.out(per_state.transpose(3, 4).reshape(b * a, -1, hh, ww))
        per_state = per_state.reshape(b, a, self.gates, self.dv, hh, ww)
        return torch.einsum("bagdhw,ga->bgdhw", per_state, self.temporal)


class TAAConvLSTMCell(nn.Module):
    """The TAAConvLSTM cell: ``(x, h, c, past) -> (h', c')`` (module docstring)."""

    def __init__(self, c_in: int, hidden: int, k: int, heads: int, dk: int, dv: int, horizon: int,
                 max_rel: int, forget_bias: float):
        super().__init__()
        self.hidden, self.dv, self.forget_bias = hidden, dv, forget_bias
        self.conv_x = nn.Conv2d(c_in, 4 * hidden, k, padding=k // 2)
        self.conv_h = nn.Conv2d(hidden, 4 * (hidden - dv), k, padding=k // 2, bias=False) if dv < hidden else None
        self.attention = TemporalAttention(hidden, 4, heads, dk, dv, horizon, max_rel)
        self.peephole = nn.Parameter(torch.zeros(3, hidden, 1, 1))        # i, f, o on the cell state

    def forward(self, x: Tensor, h: Tensor, c: Tensor, past: Tensor) -> tuple[Tensor, Tensor]:
        b, _, hh, ww = h.shape
        xi, xf, xg, xo = self.conv_x(x).chunk(4, dim=1)
        rec = self.attention(h, past)                                      # (B, 4, dv, H, W)
        if self.conv_h is not None:
            rec = torch.cat([self.conv_h(h).reshape(b, 4, self.hidden - self.dv, hh, ww), rec], dim=2)
        hi, hf, hg, ho = rec.unbind(1)
        i = torch.sigmoid(xi + hi + c * self.peephole[0])
        f = torch.sigmoid(xf + hf + c * self.peephole[1] + self.forget_bias)
        c_new = f * c + i * torch.tanh(xg + hg)
        o = torch.sigmoid(xo + ho + c_new * self.peephole[2])
        return o * torch.tanh(c_new), c_new


class _State(NamedTuple):
    """After a step: per layer R, C and E; Ahat_0; per attention layer its stored hidden states."""

    r: list[Tensor]
    c: list[Tensor]
    e: list[Tensor]
    pred: Tensor
    history: dict[int, list[Tensor]]


@register_model("taaconvlstm", config=TAAConvLSTMConfig)
@register_model("taaconvlstm_tiny", config=TAAConvLSTMConfig, **_TINY)
class TAAConvLSTM(Predictor):
    """PredNet with TAAConvLSTM layers (module docstring). Deterministic."""

    #: the terms :meth:`training_losses` returns, "loss" first (the baseline trainer logs them).
    training_terms = ("loss", "frames_excess")

    def __init__(self, config: TAAConvLSTMConfig):
        super().__init__(config)
        s, r, n = config.stack_sizes, config.r_stack_sizes, config.num_layers
        cells, ahat, target = [], [], []
        for l in range(n):
            above = r[l + 1] if l + 1 < n else 0
            k = config.r_filt_sizes[l]
            if l in config.attention_layers:
                cells.append(TAAConvLSTMCell(2 * s[l] + above, r[l], k, config.num_heads, config.key_depth(l),
                                             config.value_depth(l), config.attention_horizon,
                                             config.max_relative_distance, config.forget_bias))
            else:
                cells.append(nn.Conv2d(r[l] + 2 * s[l] + above, 4 * r[l], k, padding=k // 2))
            ahat.append(nn.Conv2d(r[l], s[l], config.ahat_filt_sizes[l], padding=config.ahat_filt_sizes[l] // 2))
            if l + 1 < n:
                target.append(nn.Conv2d(2 * s[l], s[l + 1], config.a_filt_sizes[l], padding=config.a_filt_sizes[l] // 2))
        self.cells, self.ahat, self.target = nn.ModuleList(cells), nn.ModuleList(ahat), nn.ModuleList(target)

    # ---------------------------------------------------------------------------------- the history
    def attended_offsets(self, stored: int) -> list[int]:
        """Which of ``stored`` (<= ``history_window``) stored states, oldest first, a step attends:
        ``floor(k stored / A)`` for ``k = 0 .. A - 1`` (repeats when fewer than ``A`` are stored);
        empty when none is stored (the step then attends the zero initial state)."""
        a = self.config.attention_horizon
        return [k * stored // a for k in range(a)] if stored else []

    def _past(self, stored: list[Tensor], like: Tensor) -> Tensor:
        """The attended states ``(B, A, C, H, W)`` of a layer's stored ones."""
        picks = self.attended_offsets(len(stored))
        if not picks:
            return like.new_zeros(like.shape[0], self.config.attention_horizon, *like.shape[1:])
        return torch.stack([stored[i] for i in picks], dim=1)

    # ---------------------------------------------------------------------------------- one step
    def _zero_state(self, like: Tensor) -> _State:
        b, _, h, w = like.shape
        cfg = self.config
        z = lambda ch, l: like.new_zeros(b, ch, h >> l, w >> l)     # noqa: E731
        return _State([z(cfg.r_stack_sizes[l], l) for l in range(cfg.num_layers)],
                      [z(cfg.r_stack_sizes[l], l) for l in range(cfg.num_layers)],
                      [z(2 * cfg.stack_sizes[l], l) for l in range(cfg.num_layers)],
                      like.new_zeros(like.shape), {l: [] for l in cfg.attention_layers})

    def _top_down(self, state: _State) -> tuple[list[Tensor], list[Tensor], dict[int, list[Tensor]]]:
        """New R and C of every layer, top first, and the histories with the new R appended (capped)."""
        n, window = self.config.num_layers, self.config.history_window
        r, c, history = [None] * n, [None] * n, {}
        for l in reversed(range(n)):
            up = [F.interpolate(r[l + 1], scale_factor=2, mode="nearest")] if l + 1 < n else []
            if l in state.history:
                x = torch.cat([state.e[l]] + up, 1)
                r[l], c[l] = self.cells[l](x, state.r[l], state.c[l], self._past(state.history[l], state.r[l]))
                history[l] = (state.history[l] + [r[l]])[-window:]
            else:
                i, f, g, o = self.cells[l](torch.cat([state.r[l], state.e[l]] + up, 1)).chunk(4, dim=1)
                c[l] = torch.sigmoid(f) * state.c[l] + torch.sigmoid(i) * torch.tanh(g)
                r[l] = torch.sigmoid(o) * torch.tanh(c[l])
        return r, c, history

    def _step(self, state: _State, a: Tensor | None) -> _State:
        """One time step; ``a`` is the input frame ``(B, C, H, W)`` (``None``: the previous Ahat_0)."""
        r, c, history = self._top_down(state)
        pred = torch.sigmoid(self.ahat[0](r[0]))
        a = state.pred if a is None else a
        errors = []
        for l in range(self.config.num_layers):
            errors.append(error_units(a, pred if l == 0 else F.relu(self.ahat[l](r[l]))))
            if l < len(self.target):
                a = F.max_pool2d(F.relu(self.target[l](errors[-1])), 2)
        return _State(r, c, errors, pred, history)

    def _check_frames(self, frames: Tensor) -> None:
        n, ch = self.config.num_layers, self.config.channels
        if frames.ndim != 5 or frames.shape[2] != ch or frames.shape[1] < 1:
            raise ValueError(f"TAAConvLSTM frames must be (B, T >= 1, {ch}, H, W), got {tuple(frames.shape)}")
        f = 2 ** (n - 1)
        if frames.shape[-2] % f or frames.shape[-1] % f:
            raise ValueError(f"TAAConvLSTM with {n} layers needs H and W divisible by 2 ** {n - 1} = {f}, "
                             f"got {frames.shape[-2]} x {frames.shape[-1]}")

    def rollout(self, observed: Tensor, steps: int) -> tuple[Tensor, _State]:
        """Feed ``observed`` ``(B, T_O, C, H, W)`` as the truth, then ``steps`` more steps fed the
        previous Ahat_0; returns the Ahat_0 of those ``steps`` steps ``(B, steps, C, H, W)`` (the
        forecast; the prediction of step ``t`` is made from the inputs before ``t``) and the final state."""
        self._check_frames(observed)
        state = self._zero_state(observed[:, 0])
        for t in range(observed.shape[1]):
            state = self._step(state, observed[:, t])
        preds = []
        for _ in range(steps):
            state = self._step(state, None)
            preds.append(state.pred)
        return torch.stack(preds, 1), state

    def _single_channel(self, x: Tensor, what: str) -> Tensor:
        return single_channel(x, self.config.channels, "TAAConvLSTM", what, "rollout")

    def _predict(self, observed: Tensor, horizon: int, num_samples: int, conditioning: dict,
                 generator: torch.Generator | None) -> Tensor:
        return repeat_samples(self.rollout(self._single_channel(observed, "predict"), horizon)[0][:, :, 0], num_samples)

    # ---------------------------------------------------------------------------------- training
    def training_losses(self, observed: Tensor, future: Tensor, step: int,
                        generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """On windows ``observed`` ``(B, T_O, H, W)`` and ``future`` ``(B, T_F, H, W)`` (probabilities
        in [0, 1]): the forecast of :meth:`predict` (observed frames as the truth, then its own
        outputs; the authors' "t+5" mode) scored by the binary cross-entropy of its ``T_F`` frames
        against the future frames as soft targets, per cell (``"loss"``); ``step`` and ``generator``
        are unused. ``"frames_excess"`` (logged) is that BCE minus the mean binary entropy of the
        targets (the KL divergence from the truth; 0 for an exact forecast), as in :mod:`.prednet`."""
        check_windows(observed, future)
        preds, _ = self.rollout(self._single_channel(observed, "training_losses"), future.shape[1])
        loss, excess = soft_bce(preds[:, :, 0], future)
        return {"loss": loss, "frames_excess": excess}
