"""Training: reusable run-directory / checkpoint / resume / logging helpers, and the VAE-GAN loop.

Generic parts (meant for every trainer of the zoo, LOPR's included):

* :class:`RunDir`: the layout of a run directory::

      RUN_DIR/run.json                    model / training configuration, data, sessions
      RUN_DIR/log.csv                     one row per optimisation step (losses, lr, seconds)
      RUN_DIR/events.log                  human-readable notes (choices made, resumes)
      RUN_DIR/images/step_00001000.png    image grids
      RUN_DIR/checkpoints/step_00001000/  registry checkpoints (config.json, model.safetensors,
                                          training_state.pt)
      RUN_DIR/checkpoints/latest          name of the newest complete checkpoint

* :func:`capture_rng_state` / :func:`restore_rng_state`: torch (CPU and CUDA), NumPy and Python
  RNG states plus named ``torch.Generator`` s, as a ``weights_only``-safe dict;
* :class:`CSVLogger` (truncates rows past the resumed step), :class:`Progress` (a dependency-free
  progress line), :class:`MixedPrecision` (autocast + grad scaling on CUDA only),
  :func:`resolve_device`, :func:`save_image_grid`.

VAE-GAN: :class:`VAEGANTrainConfig`, :func:`load_vaegan_config` (the JSON config files of
``configs/``), :class:`VAEGANTrainer` (one optimisation step; used directly by the tests) and
:func:`train_vaegan` (the resumable loop behind ``lopr train vaegan``).

Resume is exact: the data order is a function of (seed, epoch) plus a cursor, posterior noise and
augmentation have their own generators, dropout uses torch's global RNG; all are in the
checkpoint, so ``N`` steps + resume + ``N`` steps gives the weights of ``2 N`` uninterrupted steps
(bitwise on CPU in the tests).
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import random
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import torch

from . import registry as R

__all__ = [
    "resolve_device", "RunDir", "CSVLogger", "Progress", "MixedPrecision", "capture_rng_state",
    "restore_rng_state", "save_image_grid", "atomic_write_text", "seed_everything",
    "VAEGANTrainConfig", "load_vaegan_config", "VAEGANTrainer", "train_vaegan", "ConfigMismatch",
]


# ==================================================================================================
# Generic helpers
# ==================================================================================================

def resolve_device(device: str | torch.device | None = "auto") -> torch.device:
    """``"auto"``/None: CUDA when available, else CPU; otherwise ``torch.device(device)`` (a CUDA
    device that is not available raises with a clear message)."""
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {device!r} requested but CUDA is not available (torch "
                           f"{torch.__version__}); use --device cpu")
    return dev


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(text)
    os.replace(tmp, path)


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def capture_rng_state(generators: Mapping[str, torch.Generator] | None = None) -> dict:
    """Every RNG state a training loop may touch, as tensors / numbers only (a
    ``torch.load(weights_only=True)``-safe dict): torch CPU, each CUDA device (when initialised),
    NumPy's global state, Python's ``random``, and the named generators."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "cuda": [s for s in torch.cuda.get_rng_state_all()] if torch.cuda.is_available() and
        torch.cuda.is_initialized() else [],
        "numpy": {"name": str(np_state[0]), "keys": torch.from_numpy(np.asarray(np_state[1], np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": {"version": int(py_state[0]), "internal": torch.tensor(py_state[1], dtype=torch.int64),
                   "gauss_next": py_state[2]},
        "generators": {k: g.get_state() for k, g in (generators or {}).items()},
    }
    return state


def restore_rng_state(state: Mapping, generators: Mapping[str, torch.Generator] | None = None) -> None:
    """Undo :func:`capture_rng_state` (generators are matched by name; a missing one raises)."""
    torch.set_rng_state(state["torch"].cpu())
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["internal"].tolist()), p["gauss_next"]))
    saved = state.get("generators", {})
    for k, g in (generators or {}).items():
        if k not in saved:
            raise KeyError(f"the checkpoint has no state for generator {k!r} (has {sorted(saved)})")
        g.set_state(saved[k].cpu())


class RunDir:
    """A run directory (see the module docstring for the layout)."""

    CHECKPOINT_PREFIX = "step_"

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    @property
    def images(self) -> Path:
        return self.path / "images"

    @property
    def log_csv(self) -> Path:
        return self.path / "log.csv"

    @property
    def events(self) -> Path:
        return self.path / "events.log"

    @property
    def run_json(self) -> Path:
        return self.path / "run.json"

    def create(self) -> "RunDir":
        for d in (self.path, self.checkpoints, self.images):
            d.mkdir(parents=True, exist_ok=True)
        return self

    def checkpoint_path(self, step: int) -> Path:
        return self.checkpoints / f"{self.CHECKPOINT_PREFIX}{int(step):08d}"

    def list_checkpoints(self) -> list[tuple[int, Path]]:
        """Complete checkpoints (those with a ``config.json``), oldest first."""
        out = []
        if self.checkpoints.is_dir():
            for d in self.checkpoints.iterdir():
                if d.is_dir() and d.name.startswith(self.CHECKPOINT_PREFIX) and (d / R.CONFIG_FILE).is_file():
                    try:
                        out.append((int(d.name[len(self.CHECKPOINT_PREFIX):]), d))
                    except ValueError:
                        continue
        return sorted(out)

    def latest_checkpoint(self) -> Path | None:
        """The checkpoint named by ``checkpoints/latest`` if complete, else the newest complete one."""
        f = self.checkpoints / "latest"
        if f.is_file():
            d = self.checkpoints / f.read_text().strip()
            if (d / R.CONFIG_FILE).is_file():
                return d
        ck = self.list_checkpoints()
        return ck[-1][1] if ck else None

    def mark_latest(self, ckpt: Path) -> None:
        atomic_write_text(self.checkpoints / "latest", ckpt.name + "\n")

    def prune(self, keep: int) -> None:
        """Delete all but the ``keep`` newest checkpoints (``keep <= 0``: keep all)."""
        if keep <= 0:
            return
        for _, d in self.list_checkpoints()[:-keep]:
            shutil.rmtree(d, ignore_errors=True)

    def has_state(self) -> bool:
        return self.run_json.exists() or bool(self.list_checkpoints()) or self.log_csv.exists()

    def reset(self) -> None:
        """Remove everything a previous run wrote (checkpoints, logs, images)."""
        for p in (self.checkpoints, self.images):
            shutil.rmtree(p, ignore_errors=True)
        for f in (self.log_csv, self.events, self.run_json):
            if f.exists():
                f.unlink()

    def note(self, message: str) -> None:
        """Append a timestamped line to ``events.log``."""
        self.path.mkdir(parents=True, exist_ok=True)
        with open(self.events, "a") as fh:
            fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")

    def read_run_info(self) -> dict | None:
        return json.loads(self.run_json.read_text()) if self.run_json.is_file() else None

    def write_run_info(self, info: dict) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.run_json, json.dumps(info, indent=2) + "\n")

    @staticmethod
    def resolve_checkpoint(path: str | os.PathLike) -> Path:
        """A checkpoint directory, or a run directory (its latest checkpoint)."""
        p = Path(path)
        if (p / R.CONFIG_FILE).is_file():
            return p
        latest = RunDir(p).latest_checkpoint()
        if latest is None:
            raise FileNotFoundError(f"{p} is neither a checkpoint (no {R.CONFIG_FILE}) nor a run directory "
                                    "with checkpoints")
        return latest


class CSVLogger:
    """Rows of numbers to a CSV file with a fixed header.

    With ``resume_step`` the existing file is kept up to that step (rows with ``step >
    resume_step``, written after the checkpoint being resumed, are dropped); otherwise it is
    started afresh. Missing values are written empty; unknown keys raise.
    """

    def __init__(self, path: str | os.PathLike, fields: Sequence[str], resume_step: int | None = None,
                 flush_every: int = 50):
        self.path = Path(path)
        self.fields = list(fields)
        if "step" not in self.fields:
            self.fields.insert(0, "step")
        kept: list[dict] = []
        if resume_step is not None and self.path.is_file():
            with open(self.path, newline="") as fh:
                for row in csv.DictReader(fh):
                    try:
                        if int(row["step"]) <= resume_step:
                            kept.append({k: row.get(k, "") for k in self.fields})
                    except (KeyError, ValueError):
                        continue
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.partial")
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=self.fields)
            w.writeheader()
            w.writerows(kept)
        os.replace(tmp, self.path)
        self._fh = open(self.path, "a", newline="")
        self._w = csv.DictWriter(self._fh, fieldnames=self.fields)
        self._pending = 0
        self.flush_every = flush_every

    def log(self, row: Mapping[str, Any]) -> None:
        unknown = set(row) - set(self.fields)
        if unknown:
            raise KeyError(f"CSVLogger: unknown column(s) {sorted(unknown)}; columns are {self.fields}")
        out = {}
        for k in self.fields:
            v = row.get(k, "")
            if isinstance(v, float):
                v = f"{v:.6g}"
            out[k] = v
        self._w.writerow(out)
        self._pending += 1
        if self._pending >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        self._fh.flush()
        self._pending = 0

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    @staticmethod
    def read(path: str | os.PathLike) -> list[dict]:
        with open(path, newline="") as fh:
            return list(csv.DictReader(fh))


class Progress:
    """A progress line with the latest losses, without dependencies.

    On a terminal it redraws one line (``\\r``); otherwise (logs, CI, CliRunner) it prints a line
    every ``every`` steps and at the end. ``enabled=False`` prints nothing.
    """

    def __init__(self, total: int, start: int = 0, every: int = 10, enabled: bool = True,
                 stream=None, width: int = 24):
        self.total, self.start, self.every, self.enabled = int(total), int(start), max(int(every), 1), enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.width = width
        self.t0 = time.perf_counter()
        self._last = None

    def _line(self, step: int, metrics: Mapping[str, float]) -> str:
        frac = step / self.total if self.total else 1.0
        fill = int(round(frac * self.width))
        el = time.perf_counter() - self.t0
        done = step - self.start
        rate = el / done if done > 0 else float("nan")
        eta = rate * (self.total - step) if done > 0 else float("nan")
        m = " ".join(f"{k}={v:.4g}" for k, v in metrics.items())
        return (f"[{'#' * fill}{'.' * (self.width - fill)}] {step}/{self.total} "
                f"{rate:.3f}s/step eta {_fmt_s(eta)} {m}")

    def update(self, step: int, metrics: Mapping[str, float]) -> None:
        if not self.enabled:
            return
        if self.tty:
            print("\r" + self._line(step, metrics), end="", file=self.stream, flush=True)
        elif step % self.every == 0 or step == self.total:
            print(self._line(step, metrics), file=self.stream, flush=True)
        self._last = (step, dict(metrics))

    def close(self) -> None:
        if self.enabled and self.tty:
            print(file=self.stream, flush=True)


def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(s)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class MixedPrecision:
    """Autocast and gradient scaling on CUDA only (bfloat16 where supported, else float16 with a
    ``GradScaler`` per optimiser); a no-op on other devices or with ``enabled=False``."""

    def __init__(self, device: torch.device, enabled: bool = True):
        self.device = torch.device(device)
        self.enabled = bool(enabled) and self.device.type == "cuda"
        self.dtype = None
        if self.enabled:
            self.dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16

    @property
    def needs_scaler(self) -> bool:
        return self.enabled and self.dtype == torch.float16

    def autocast(self):
        if not self.enabled:
            return contextlib.nullcontext()
        return torch.autocast(device_type="cuda", dtype=self.dtype)

    def make_scaler(self):
        return torch.amp.GradScaler("cuda") if self.needs_scaler else None

    @staticmethod
    def step(loss: torch.Tensor, optimizer: torch.optim.Optimizer, scaler=None,
             params: Iterable[torch.nn.Parameter] | None = None, clip: float = 0.0) -> float | None:
        """Backward, optional gradient-norm clipping, optimiser step; returns the grad norm when clipped."""
        norm = None
        if scaler is not None:
            scaler.scale(loss).backward()
            if clip > 0:
                scaler.unscale_(optimizer)
                norm = float(torch.nn.utils.clip_grad_norm_(list(params), clip))
            scaler.step(optimizer)
            scaler.update()
        else:
            loss.backward()
            if clip > 0:
                norm = float(torch.nn.utils.clip_grad_norm_(list(params), clip))
            optimizer.step()
        return norm


def save_image_grid(path: str | os.PathLike, rows: Sequence[np.ndarray], labels: Sequence[str] | None = None,
                    zoom: int = 2) -> Path:
    """Write a PNG of occupancy grids: ``rows[r]`` is ``(N, H, W)`` probabilities, drawn left to
    right with the :mod:`ogmkit.viz` colours (free white, occupied black, unknown 0.5 pale blue),
    rows separated by a white gap; ``labels`` are drawn at the left of each row."""
    from PIL import Image

    from ogmkit.schema import encode_ogm
    from ogmkit.viz import draw_text, ogm_lut

    lut = ogm_lut()
    gap = 4
    strips = []
    for r, frames in enumerate(rows):
        frames = np.asarray(frames, np.float32)
        tiles = []
        for f in frames:
            rgb = lut[encode_ogm(np.clip(f, 0, 1))]
            rgb = np.repeat(np.repeat(rgb, zoom, 0), zoom, 1)
            tiles.append(rgb)
            tiles.append(np.full((rgb.shape[0], gap, 3), 255, np.uint8))
        strip = np.concatenate(tiles[:-1], 1)
        if labels is not None and r < len(labels):
            strip = draw_text(strip, labels[r], xy=(3, 2), size=12)
        strips.append(strip)
        strips.append(np.full((gap, strip.shape[1], 3), 255, np.uint8))
    img = np.concatenate(strips[:-1], 0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial.png")
    Image.fromarray(img).save(tmp)
    os.replace(tmp, path)
    return path


class ConfigMismatch(ValueError):
    """Resuming a run with a configuration that differs from the checkpoint's."""


def _diff(a: Mapping, b: Mapping, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += _diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return out


# ==================================================================================================
# VAE-GAN
# ==================================================================================================

@dataclass(frozen=True)
class VAEGANTrainConfig:
    """Optimisation, data and bookkeeping settings of :func:`train_vaegan` (the ``"train"`` section
    of a config file)."""

    steps: int = 100_000
    batch_size: int = 16
    lr: float = 4e-4           #: AdamW learning rate of the encoder + decoder
    d_lr: float = 4e-4         #: AdamW learning rate of the discriminator
    betas: tuple[float, float] = (0.5, 0.99)
    weight_decay: float = 0.01
    warmup_steps: int = 0      #: linear learning-rate warm-up (both optimisers)
    grad_clip: float = 0.0     #: max gradient norm of the encoder + decoder (0: off)
    augment: str = "mirror_rot90"   #: none | mirror | rot90 | mirror_rot90 (see lopr_models.frames)
    seed: int = 0
    frame_stride: int = 1      #: train on every n-th store frame
    group_chunks: int = 8      #: time chunks shuffled together (see lopr_models.frames)
    amp: bool = True           #: mixed precision (CUDA only; ignored on CPU)
    deterministic: bool = False  #: torch.use_deterministic_algorithms during training
    log_every: int = 10        #: progress line interval (the CSV gets every step)
    image_every: int = 500     #: reconstruction grid interval (0: never)
    num_images: int = 8
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3  #: newest checkpoints kept (0: all)

    def __post_init__(self):
        from .frames import AUGMENT_MODES

        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        if self.augment not in AUGMENT_MODES:
            raise ValueError(f"augment must be one of {AUGMENT_MODES}, got {self.augment!r}")
        if self.steps < 0 or self.batch_size < 1 or self.checkpoint_every < 1 or self.log_every < 1:
            raise ValueError("steps >= 0, batch_size >= 1, checkpoint_every >= 1 and log_every >= 1 needed")
        if self.lr <= 0 or self.d_lr <= 0 or len(self.betas) != 2:
            raise ValueError("lr and d_lr must be > 0 and betas a pair")


#: train fields that may change when resuming (bookkeeping only; they do not alter the weights).
_RESUME_MUTABLE = {"steps", "log_every", "image_every", "num_images", "checkpoint_every", "keep_checkpoints"}


def load_vaegan_config(path: str | os.PathLike | None = None, **train_overrides: Any):
    """Read a VAE-GAN config file: a JSON object with optional sections ``"model"`` (fields of
    :class:`~lopr_models.models.vaegan.VAEGANConfig`), ``"loss"`` (fields of
    :class:`~lopr_models.models.vaegan.VAEGANLossConfig`, also accepted as ``model.loss``),
    ``"variant"`` (a Table 1 name: ``recon``, ``recon_kl``, ``recon_adv``, ``recon_kl_adv``; sets
    ``use_kl`` / ``use_adversarial``) and ``"train"`` (fields of :class:`VAEGANTrainConfig`). A key
    starting with ``_`` is a comment. ``None`` gives the defaults.

    Returns ``(VAEGANConfig, VAEGANTrainConfig)``.
    """
    from .models.vaegan import VARIANTS, VAEGANConfig, VAEGANLossConfig

    data: dict = {}
    if path is not None:
        data = json.loads(Path(path).read_text())
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a config file is a JSON object")
    data = {k: v for k, v in data.items() if not k.startswith("_")}
    unknown = set(data) - {"model", "loss", "train", "variant"}
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {sorted(unknown)}; sections are model, loss, variant, train")
    strip = lambda d: {k: v for k, v in (d or {}).items() if not k.startswith("_")}  # noqa: E731
    model = strip(data.get("model"))
    loss = {**strip(model.pop("loss", None)), **strip(data.get("loss"))}
    variant = data.get("variant", loss.pop("variant", None))
    if variant is not None:
        if variant not in VARIANTS:
            raise ValueError(f"{path}: variant must be one of {sorted(VARIANTS)}, got {variant!r}")
        kl, adv = VARIANTS[variant]
        for k, v in (("use_kl", kl), ("use_adversarial", adv)):
            if k in loss and bool(loss[k]) != v:
                raise ValueError(f"{path}: variant {variant!r} sets {k}={v}, but the loss section says {loss[k]}")
            loss[k] = v
    loss_cfg = R.config_from_dict(VAEGANLossConfig, loss)
    model_cfg = R.config_from_dict(VAEGANConfig, {**model, "loss": R.config_to_dict(loss_cfg)})
    train = {**strip(data.get("train")), **train_overrides}
    train_cfg = R.config_from_dict(VAEGANTrainConfig, train)
    return model_cfg, train_cfg


class VAEGANTrainer:
    """Optimisers and one training step of a :class:`~lopr_models.models.vaegan.VAEGAN`.

    Order of a step: the encoder/decoder step (discriminator frozen), then, when the adversarial
    term is active, the discriminator step on the detached reconstruction and, every ``r1_every``
    steps, the lazy R1 step. Without the adversarial term the discriminator has no optimiser and
    never changes.

    Args:
        model: the VAE-GAN, on ``device``; ``model.config.loss.perceptual`` must be resolved.
        train_cfg: :class:`VAEGANTrainConfig`.
        lpips: the LPIPS network when the perceptual term is LPIPS.
        noise_generator: source of the posterior noise (on the model's device); a seeded one is
            made from ``train_cfg.seed`` when omitted.
    """

    def __init__(self, model, train_cfg: VAEGANTrainConfig, lpips=None, noise_generator: torch.Generator | None = None):
        from .objectives.vaegan import VAEGANLoss

        self.model, self.cfg = model, train_cfg
        self.device = model.device
        self.loss = VAEGANLoss(model.config.loss, lpips)
        self.mp = MixedPrecision(self.device, train_cfg.amp)
        gen_params = model.generator_parameters()
        self.opt_g = torch.optim.AdamW(gen_params, lr=train_cfg.lr, betas=train_cfg.betas,
                                       weight_decay=train_cfg.weight_decay)
        self.opt_d = None
        if model.config.loss.use_adversarial:
            self.opt_d = torch.optim.AdamW(model.discriminator_parameters(), lr=train_cfg.d_lr,
                                           betas=train_cfg.betas, weight_decay=train_cfg.weight_decay)
        self.scaler_g, self.scaler_d = self.mp.make_scaler(), self.mp.make_scaler() if self.opt_d else None
        if model.discriminator is not None:
            model.discriminator.requires_grad_(False)
        if noise_generator is None:
            noise_generator = torch.Generator(device=self.device)
            noise_generator.manual_seed(train_cfg.seed + 1)
        self.noise = noise_generator

    def _set_lr(self, step: int) -> float:
        f = min(1.0, (step + 1) / self.cfg.warmup_steps) if self.cfg.warmup_steps > 0 else 1.0
        for g in self.opt_g.param_groups:
            g["lr"] = self.cfg.lr * f
        if self.opt_d is not None:
            for g in self.opt_d.param_groups:
                g["lr"] = self.cfg.d_lr * f
        return self.cfg.lr * f

    def step(self, x: torch.Tensor, step: int) -> dict[str, float]:
        """One optimisation step on frames ``x`` (``(B, 1, H, W)`` or ``(B, H, W)``, on the
        device) at 0-based step index ``step``; returns the logged values (floats)."""
        model, loss_cfg = self.model, self.model.config.loss
        model.train()
        if x.ndim == 3:
            x = x[:, None]
        logs: dict[str, float] = {"lr": self._set_lr(step)}

        # ---- encoder / decoder
        self.opt_g.zero_grad(set_to_none=True)
        with self.mp.autocast():
            out = model(x, sample=loss_cfg.use_kl, generator=self.noise)
            terms = self.loss.generator(model, x, out, step)
        norm = self.mp.step(terms["total"], self.opt_g, self.scaler_g, model.generator_parameters(), self.cfg.grad_clip)
        logs["g_total"] = float(terms["total"].detach())
        for k in ("mse", "perceptual", "recon", "kl", "kl_weighted", "g_adv"):
            if k in terms:
                logs[k] = float(terms[k].detach())
        if norm is not None:
            logs["g_grad_norm"] = norm

        # ---- discriminator
        if self.loss.adversarial_active(step):
            disc = model.discriminator
            disc.requires_grad_(True)
            try:
                self.opt_d.zero_grad(set_to_none=True)
                with self.mp.autocast():
                    d = self.loss.discriminator(model, x, out["recon"].detach())
                self.mp.step(d["d_loss"], self.opt_d, self.scaler_d)
                logs.update({k: float(v.detach()) for k, v in d.items()})
                if step % loss_cfg.r1_every == 0 and loss_cfg.r1_gamma > 0:
                    self.opt_d.zero_grad(set_to_none=True)
                    r1 = self.loss.r1(model, x)   # float32, outside autocast
                    self.mp.step(r1["r1_loss"], self.opt_d, self.scaler_d)
                    logs["r1"] = float(r1["r1"].detach())
            finally:
                disc.requires_grad_(False)
        return logs

    def state_dict(self) -> dict:
        return {
            "optimizer_g": self.opt_g.state_dict(),
            "optimizer_d": self.opt_d.state_dict() if self.opt_d is not None else None,
            "scaler_g": self.scaler_g.state_dict() if self.scaler_g is not None else None,
            "scaler_d": self.scaler_d.state_dict() if self.scaler_d is not None else None,
        }

    def load_state_dict(self, state: Mapping) -> None:
        self.opt_g.load_state_dict(state["optimizer_g"])
        if self.opt_d is not None:
            if state.get("optimizer_d") is None:
                raise ValueError("the checkpoint has no discriminator optimiser state")
            self.opt_d.load_state_dict(state["optimizer_d"])
        for name in ("scaler_g", "scaler_d"):
            sc = getattr(self, name)
            if sc is not None and state.get(name) is not None:
                sc.load_state_dict(state[name])


CSV_FIELDS = ["step", "epoch", "lr", "g_total", "mse", "perceptual", "recon", "kl", "kl_weighted", "g_adv",
              "d_loss", "d_real", "d_fake", "r1", "g_grad_norm", "sec"]
_PROGRESS_KEYS = ("g_total", "mse", "kl", "g_adv", "d_loss")


def _ensure_vaegan_registered() -> None:
    from .models import vaegan  # noqa: F401  (registers "vaegan")


def train_vaegan(data: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike,
                 config: str | os.PathLike | None = None, *, model_config=None, train_config=None,
                 device: str | torch.device = "auto", steps: int | None = None, resume: bool = True,
                 split: str | None = None, scenes: Sequence[str] | None = None,
                 lpips_weights: str | None = None, progress: bool = True,
                 log: Callable[[str], None] | None = None, stop_after: int | None = None) -> dict:
    """Train (or resume training) a VAE-GAN on the frames of one or more stores.

    Args:
        data: store path(s).
        out: the run directory (see :class:`RunDir`).
        config: a JSON config file (:func:`load_vaegan_config`); or give ``model_config`` /
            ``train_config`` objects. Neither: the defaults (paper size).
        device: ``auto``, ``cpu``, ``cuda``, ``cuda:1``...
        steps: total number of optimisation steps to reach (overrides ``train.steps``; steps of
            earlier sessions count).
        resume: continue from the run directory's latest checkpoint when there is one (a given
            config must then match the checkpoint's, bookkeeping fields aside); ``False`` wipes the
            run directory and starts over.
        split, scenes: which scenes to train on (see :class:`lopr_models.frames.FrameDataset`).
        lpips_weights: sets ``loss.lpips_weights`` (local LPIPS weight file).
        progress: print a progress line to stderr.
        log: receives the notes written to ``events.log`` (default: stderr when ``progress``).
        stop_after: stop after this many steps of this session (testing aid), after a checkpoint.

    Returns:
        A summary dict: ``step``, ``checkpoint`` (path), ``run_dir``, ``seconds``, ``sec_per_step``
        (median over this session), ``last`` (the last step's logged values), ``perceptual``.
    """
    _ensure_vaegan_registered()
    from .frames import FrameDataset, FrameSampler, augment_frames
    from .objectives.vaegan import load_lpips, resolve_perceptual

    dev = resolve_device(device)
    run = RunDir(out)
    stores = [str(Path(p).resolve()) for p in ([data] if isinstance(data, (str, os.PathLike)) else data)]

    def note(msg: str) -> None:
        run.note(msg)
        if log is not None:
            log(msg)
        elif progress:
            print(msg, file=sys.stderr, flush=True)

    # ---- configuration (from a file / objects, or from the checkpoint being resumed)
    given = None
    if config is not None or model_config is not None or train_config is not None:
        m_cfg, t_cfg = load_vaegan_config(config) if config is not None else load_vaegan_config(None)
        m_cfg = model_config if model_config is not None else m_cfg
        t_cfg = train_config if train_config is not None else t_cfg
        given = (m_cfg, t_cfg)

    def with_lpips(cfg, path=None):
        path = str(Path(path if path is not None else lpips_weights).resolve())   # absolute: resumable elsewhere
        return dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, lpips_weights=path))

    if lpips_weights is not None and given is not None:
        given = (with_lpips(given[0]), given[1])

    ckpt = run.latest_checkpoint() if resume else None
    if not resume and run.has_state():
        note(f"--no-resume: clearing the previous run in {run.path}")
        run.reset()
    run.create()

    if ckpt is not None:
        state = R.load_training_state(ckpt, device="cpu")
        if state is None or state.get("kind") != "vaegan":
            raise ValueError(f"{ckpt} has no VAE-GAN training state; cannot resume (use --no-resume or "
                             "another --out)")
        meta = R.read_checkpoint_config(ckpt)
        from .models.vaegan import VAEGANConfig
        m_cfg = R.config_from_dict(VAEGANConfig, meta["config"])
        t_cfg = R.config_from_dict(VAEGANTrainConfig, state["train_config"])
        if lpips_weights is not None:      # the weight file may have moved; the choice may not change
            if m_cfg.loss.perceptual != "lpips":
                raise ConfigMismatch(f"{run.path} was trained with perceptual={m_cfg.loss.perceptual!r}; "
                                     "--lpips-weights cannot change that on resume (use --no-resume)")
            m_cfg = with_lpips(m_cfg)
        if given is not None:
            g_m, g_t = given
            if g_m.loss.lpips_weights:
                g_m = with_lpips(g_m, g_m.loss.lpips_weights)
            if g_m.loss.perceptual == "auto":
                g_m = dataclasses.replace(g_m, loss=dataclasses.replace(g_m.loss, perceptual=resolve_perceptual(g_m.loss)[0]))
            diffs = _diff(R.config_to_dict(m_cfg), R.config_to_dict(g_m), "model.")
            tg, tc = R.config_to_dict(g_t), R.config_to_dict(t_cfg)
            diffs += _diff({k: v for k, v in tc.items() if k not in _RESUME_MUTABLE},
                           {k: v for k, v in tg.items() if k not in _RESUME_MUTABLE}, "train.")
            if diffs:
                raise ConfigMismatch(f"{run.path} was trained with another configuration; to resume, give the "
                                     "same config (or none); otherwise use --no-resume or another --out. "
                                     "Differences (checkpoint -> given): " + "; ".join(diffs))
            t_cfg = dataclasses.replace(t_cfg, **{k: getattr(g_t, k) for k in _RESUME_MUTABLE})
        if state["data"]["stores"] != stores:
            note(f"warning: resuming with data {stores}, the run was trained on {state['data']['stores']}")
    else:
        state = None
        m_cfg, t_cfg = given if given is not None else load_vaegan_config(None)
        if lpips_weights is not None:
            m_cfg = with_lpips(m_cfg)
        elif m_cfg.loss.lpips_weights:
            m_cfg = with_lpips(m_cfg, m_cfg.loss.lpips_weights)
        choice, why = resolve_perceptual(m_cfg.loss)
        m_cfg = dataclasses.replace(m_cfg, loss=dataclasses.replace(m_cfg.loss, perceptual=choice))
        note(why)
    if steps is not None:
        t_cfg = dataclasses.replace(t_cfg, steps=int(steps))
    total = t_cfg.steps

    # ---- data
    ds = FrameDataset(stores, split=split, scenes=scenes, frame_stride=t_cfg.frame_stride,
                      cache_chunks=2 * t_cfg.group_chunks)
    sampler = FrameSampler(ds, t_cfg.batch_size, seed=t_cfg.seed, group_chunks=t_cfg.group_chunks)
    grid_hw = tuple(ds.grid["shape"]) if isinstance(ds.grid, Mapping) and "shape" in ds.grid else None
    if grid_hw is not None and tuple(grid_hw) != (m_cfg.image_size, m_cfg.image_size):
        raise ValueError(f"the stores' grids are {tuple(grid_hw)}, the model expects "
                         f"{m_cfg.image_size} x {m_cfg.image_size} (set model.image_size)")

    # ---- model, trainer, RNG
    prev_det = torch.are_deterministic_algorithms_enabled()
    if t_cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        if ckpt is None:
            seed_everything(t_cfg.seed)
            model = R.create_model("vaegan", config=m_cfg, device=dev)
        else:
            model = R.load_checkpoint(ckpt, device=dev).train()
            model.config = m_cfg             # same architecture; records a relocated LPIPS file
        lpips = load_lpips(m_cfg.loss.lpips_weights, dev) if m_cfg.loss.perceptual == "lpips" else None
        trainer = VAEGANTrainer(model, t_cfg, lpips=lpips)
        aug_gen = torch.Generator()
        aug_gen.manual_seed(t_cfg.seed + 2)
        gens = {"noise": trainer.noise, "augment": aug_gen}
        step = 0
        if state is not None:
            trainer.load_state_dict(state)
            restore_rng_state(state["rng"], gens)
            sampler.load_state_dict(state["data"]["sampler"])
            step = int(state["step"])
            note(f"resumed from {ckpt} at step {step}")

        info = run.read_run_info() or {}
        sessions = list(info.get("sessions", [])) + [{"started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                                      "from_step": step, "device": str(dev),
                                                      "torch": torch.__version__}]
        run.write_run_info({
            "model": "vaegan", "variant": m_cfg.loss.variant, "perceptual": m_cfg.loss.perceptual,
            "model_config": R.config_to_dict(m_cfg), "train_config": R.config_to_dict(t_cfg),
            "data": {"stores": stores, "split": split, "scenes": list(scenes) if scenes else None,
                     "frames": len(ds)},
            "parameters": {"encoder": _count(model.encoder), "decoder": _count(model.decoder),
                           "discriminator": _count(model.discriminator)},
            "sessions": sessions,
        })
        logger = CSVLogger(run.log_csv, CSV_FIELDS, resume_step=step if state is not None else None)
        bar = Progress(total, start=step, every=t_cfg.log_every, enabled=progress)

        def save(step_now: int) -> Path:
            ts = {
                "kind": "vaegan", "version": 1, "step": step_now,
                **trainer.state_dict(),
                "rng": capture_rng_state(gens),
                "data": {"stores": stores, "split": split, "scenes": list(scenes) if scenes else None,
                         "sampler": sampler.state_dict()},
                "train_config": R.config_to_dict(t_cfg),
            }
            path = R.save_checkpoint(model, run.checkpoint_path(step_now), training_state=ts)
            run.mark_latest(path)
            run.prune(t_cfg.keep_checkpoints)
            logger.flush()
            return path

        def next_batch(_step: int):
            epoch = sampler.epoch
            x = torch.from_numpy(sampler.next_batch())[:, None]
            return epoch, augment_frames(x, t_cfg.augment, aug_gen).to(dev, non_blocking=True)

        loop = run_loop(step, total, next_batch, trainer.step, save, logger, bar, dev, note,
                        checkpoint_every=t_cfg.checkpoint_every, image_every=t_cfg.image_every,
                        write_images=lambda n, x: _write_images(model, x[: t_cfg.num_images],
                                                                run.images / f"step_{n:08d}.png"),
                        progress_keys=_PROGRESS_KEYS, stop_after=stop_after, last_checkpoint=ckpt)
        return {"step": loop.step, "checkpoint": str(loop.checkpoint), "run_dir": str(run.path),
                "seconds": loop.seconds, "sec_per_step": loop.sec_per_step, "last": loop.last,
                "perceptual": m_cfg.loss.perceptual, "variant": m_cfg.loss.variant}
    finally:
        torch.use_deterministic_algorithms(prev_det)


@dataclass
class LoopResult:
    """What :func:`run_loop` did: the final step, the last checkpoint written, the session's wall time,
    the median step time and the first and last step's logged values."""

    step: int
    checkpoint: Path | None
    seconds: float
    sec_per_step: float
    first: dict
    last: dict


def run_loop(step: int, total: int, next_batch: Callable[[int], tuple[int, Any]],
             train_step: Callable[[Any, int], dict], save: Callable[[int], Path], logger: "CSVLogger",
             bar: "Progress", device: torch.device, note: Callable[[str], None], *, checkpoint_every: int,
             image_every: int = 0, write_images: Callable[[int, Any], None] | None = None,
             progress_keys: Sequence[str] = (), stop_after: int | None = None,
             last_checkpoint: Path | None = None) -> LoopResult:
    """The bookkeeping shared by the trainers: step from ``step`` to ``total`` (``next_batch(step)``
    gives ``(epoch, batch)``, ``train_step(batch, step)`` the logged floats), stop on a non-finite loss
    (naming the last checkpoint), log a CSV row and the progress bar per step, write images every
    ``image_every`` steps, checkpoint (``save(step)``) every ``checkpoint_every`` steps, at the end and
    after ``stop_after`` steps of this session; with nothing to train, still leave a checkpoint.
    Closes ``bar`` and ``logger`` and notes the session's figures."""
    t_session = time.perf_counter()
    times: list[float] = []
    first: dict = {}
    last: dict = {}
    done_here = 0
    try:
        while step < total:
            t0 = time.perf_counter()
            epoch, batch = next_batch(step)
            logs = train_step(batch, step)
            if not all(math.isfinite(v) for v in logs.values()):
                bad = {k: v for k, v in logs.items() if not math.isfinite(v)}
                note(f"non-finite loss at step {step + 1}: {bad}; stopping (last checkpoint: {last_checkpoint})")
                raise FloatingPointError(f"non-finite loss at step {step + 1}: {bad}")
            step += 1
            done_here += 1
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            dt = time.perf_counter() - t0
            times.append(dt)
            first = first or logs
            last = logs
            logger.log({"step": step, "epoch": epoch, **logs, "sec": dt})
            bar.update(step, {k: logs[k] for k in progress_keys if k in logs})
            if write_images is not None and image_every and (step % image_every == 0 or step == total):
                write_images(step, batch)
            stop = stop_after is not None and done_here >= stop_after
            if step % checkpoint_every == 0 or step == total or stop:
                last_checkpoint = save(step)
            if stop:
                break
        if last_checkpoint is None:   # nothing to train (steps = 0): still leave a checkpoint
            last_checkpoint = save(step)
    finally:
        bar.close()
        logger.close()
    elapsed = time.perf_counter() - t_session
    med = float(np.median(times)) if times else float("nan")
    note(f"session done: step {step}/{total}, {done_here} steps in {elapsed:.1f} s "
         f"({med:.3f} s/step median), checkpoint {last_checkpoint}")
    return LoopResult(step, last_checkpoint, elapsed, med, first, last)


def _count(module) -> int:
    return 0 if module is None else int(sum(p.numel() for p in module.parameters()))


def _write_images(model, x: torch.Tensor, path: Path) -> None:
    """Inputs (top) and reconstructions from the posterior mean (bottom). Eval mode, no RNG used."""
    was = model.training
    model.eval()
    try:
        with torch.no_grad():
            rec = model.decode(model.encode(x)[0])
    finally:
        model.train(was)
    save_image_grid(path, [x[:, 0].float().cpu().numpy(), rec[:, 0].float().cpu().numpy()],
                    labels=["input", "reconstruction"])
