"""The training engine every model family plugs into.

A family is a :class:`TrainTask`: it builds (or resumes) its model, says which samples make its
dataset and in which order an epoch serves them, turns a micro-batch into loss terms per
:class:`Phase` (one phase for most families; the VAE-GAN has a generator, a discriminator and an R1
phase), names its optimisers and draws its pictures. :class:`Trainer` owns everything else, once:

* data: a ``torch.utils.data.DataLoader`` (workers, persistent workers, pinned memory on CUDA,
  prefetch) over a :class:`~lopr_models.data.samplers.StepBatchSampler`, whose order is a function
  of the step alone, so resume needs no data cursor and workers give the same batches as none;
* distribution: ``torchrun`` ranks (:mod:`~lopr_models.training.distributed`), the global batch cut
  over ranks and accumulation micro-steps, gradients averaged by ``DistributedDataParallel`` (one
  phase) or by one flat all-reduce per optimiser (several phases), rank-0 logs and checkpoints,
  per-rank RNG streams saved for every rank;
* optimisation: AdamW per optimiser group, ``LambdaLR`` warm-up + constant / cosine schedules,
  gradient accumulation, clipping, mixed precision (bfloat16, or float16 with a ``GradScaler`` per
  optimiser, on CUDA), optional EMA weights (``torch.optim.swa_utils.AveragedModel``), optional
  ``torch.compile``;
* bookkeeping: ``log.csv``, TensorBoard, ``rich`` progress, image grids, checkpoints every
  ``checkpoint_every`` steps with the whole training state, exact resume (bit-identical on CPU),
  a stop on non-finite losses that names the last good checkpoint;
* one writer per run directory: :meth:`Trainer.lock` (rank 0 holds :class:`RunDirLock` until
  :meth:`Trainer.close`), and nothing is written before :meth:`Trainer.begin_writing`: a family
  reads and checks every input first (configs, checkpoints, data), so a run that fails on one
  leaves its run directory as it was (the notes made meanwhile are held, then written).

Losses are read back from the device only every ``log_every`` steps (and before each checkpoint),
so a GPU is not synchronised every step.
"""
from __future__ import annotations

import contextlib
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np
import torch
from torch import nn

from ..checkpoint import load_training_state, save_checkpoint
from ..data.samplers import StepBatchSampler
from .config import EngineConfig
from .distributed import DistContext, all_reduce_gradients, init_distributed
from .logs import RunLog, TensorBoardLogger
from .rng import capture_rng_state, restore_rng_state
from .run_dir import RunDir, RunDirLock, RunDirLocked

__all__ = ["Phase", "OptimizerSpec", "TrainTask", "Trainer", "TrainResult", "STATE_VERSION"]

STATE_VERSION = 2
_STATE_KEYS = ("step", "optimizers", "schedulers", "scalers", "rng", "data", "train_config", "task")


class Phase(NamedTuple):
    """One optimiser step of a training step (``name`` prefixes its logged gradient norm,
    ``{name}_grad_norm``, or ``grad_norm`` when empty): ``loss(batch, ctx)`` returns a dict of tensors whose
    ``"loss"`` is back-propagated (the other entries are logged under their names; ``ctx`` is a dict
    per micro-batch shared by the phases of a step). ``enter`` / ``exit`` run around the phase
    (e.g. to let a discriminator take gradients); ``autocast=False`` keeps it in float32."""

    name: str
    optimizer: str
    loss: Callable[[Any, dict], dict]
    enter: Callable[[], None] | None = None
    exit: Callable[[], None] | None = None
    autocast: bool = True


@dataclass
class OptimizerSpec:
    """An optimiser group of a family: its parameters, learning rate and gradient clipping."""

    params: list
    lr: float
    clip: float = 0.0
    betas: tuple[float, float] | None = None       #: default: the train config's
    weight_decay: float | None = None


class TrainTask:
    """What a model family gives the engine (see the module docstring). Subclasses set the attributes
    in ``__init__`` and implement the methods; the defaults cover the common case."""

    kind: str = ""                            #: checkpoints of one kind resume only as that kind
    model: nn.Module                          #: the registered model being trained
    config: EngineConfig                      #: the train config (a family subclass of EngineConfig)
    csv_fields: Sequence[str] = ()            #: logged values (besides step, epoch, lr, sec, data_s)
    progress_keys: Sequence[str] = ()         #: values shown by the progress display
    data_info: dict = {}                      #: what the run trains on (stores, split...), kept in checkpoints

    def __len__(self) -> int:
        """Number of samples of the training set."""
        raise NotImplementedError

    def epoch_order(self, epoch: int) -> np.ndarray:
        """Permutation of the sample indices served in ``epoch`` (a function of the seed and epoch)."""
        raise NotImplementedError

    def fetcher(self) -> Callable[[list[tuple[int, int]]], Any]:
        """A picklable callable: ``[(index, epoch), ...]`` -> the collated CPU batch. DataLoader workers
        run it, so it must not hold the model (it is pickled to each worker)."""
        raise NotImplementedError

    def fetch(self, items: list[tuple[int, int]]) -> Any:
        return self.fetcher()(items)

    def to_device(self, batch: Any, step: int, micro: int, positions: np.ndarray) -> Any:
        """The batch on the training device (main process); ``positions`` are the micro-batch's
        places in the global batch (for draws that must not depend on the number of ranks)."""
        raise NotImplementedError

    def optimizers(self) -> dict[str, OptimizerSpec]:
        raise NotImplementedError

    def phases(self, step: int) -> list[Phase]:
        raise NotImplementedError

    def begin_step(self, step: int) -> dict[str, float]:
        """Called before the phases of ``step``; returns values to log (e.g. a KL weight)."""
        return {}

    def generators(self) -> dict[str, torch.Generator]:
        """The task's own generators (checkpointed with the global RNG states)."""
        return {}

    def write_images(self, step: int, batch: Any) -> list | None:
        """Rows of frames for the step's picture (``(rows, labels)``), or None."""
        return None

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: Mapping) -> None:
        pass

    def run_info(self) -> dict:
        """What ``run.json`` records of the task (model, data, parameters...)."""
        return {}


class _LossGraph(nn.Module):
    """The task's phase losses as one module, so that DistributedDataParallel and torch.compile wrap
    a ``forward``; its parameters are the model's."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, phase: Phase, batch: Any, ctx: dict) -> dict:
        return phase.loss(batch, ctx)


def _fetch(batch):
    return batch


class _TaskData(torch.utils.data.Dataset):
    """Map-style view of a task's fetcher for the DataLoader: one fetch per micro-batch (``__getitems__``)."""

    def __init__(self, fetch: Callable, n: int):
        self.fetch, self.n = fetch, int(n)

    def __len__(self) -> int:
        return self.n

    def __getitems__(self, items: list[tuple[int, int]]):
        return self.fetch(items)

    def __getitem__(self, item):
        return self.fetch([item])


def _no_buffer_sync() -> dict:
    """DDP keyword that stops the per-forward buffer broadcast (buffers are equal on every rank):
    ``forward_sync_buffers`` where torch has it, ``broadcast_buffers`` (deprecated since) before."""
    import inspect

    params = inspect.signature(nn.parallel.DistributedDataParallel.__init__).parameters
    return {"forward_sync_buffers": False} if "forward_sync_buffers" in params else {"broadcast_buffers": False}


class Precision:
    """Autocast and gradient scaling: on CUDA with ``amp`` (bfloat16 where supported, else float16
    with a ``GradScaler`` per optimiser); on CPU only with an explicit ``amp_dtype="bfloat16"``."""

    def __init__(self, device: torch.device, amp: bool, amp_dtype: str):
        self.device = device
        self.dtype = None
        if amp and device.type == "cuda":
            if amp_dtype == "auto":
                self.dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
            else:
                self.dtype = getattr(torch, amp_dtype)
        elif amp and device.type == "cpu" and amp_dtype == "bfloat16":
            self.dtype = torch.bfloat16

    @property
    def name(self) -> str:
        return "float32" if self.dtype is None else str(self.dtype).replace("torch.", "")

    def autocast(self, enabled: bool = True):
        if self.dtype is None or not enabled:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.dtype)

    def scaler(self):
        return torch.amp.GradScaler("cuda") if self.dtype == torch.float16 else None


@dataclass
class TrainResult:
    """What :meth:`Trainer.fit` did."""

    step: int
    checkpoint: Path | None
    seconds: float
    sec_per_step: float          #: median wall time of a step in this session
    data_wait_fraction: float    #: share of the session's step time spent waiting for batches
    first: dict
    last: dict
    run_dir: Path


class Trainer:
    """Train a :class:`TrainTask` in a run directory (module docstring).

    Without a run directory (``run=None``) it only steps: :meth:`attach` a task, then
    :meth:`step_batch` runs one optimisation step on a batch you give (tests, notebooks).

    Args:
        run: the run directory (created; only rank 0 writes to it), or None.
        device: the requested device (``cuda`` becomes ``cuda:LOCAL_RANK`` under torchrun).
        progress: show progress (rank 0).
        log: receives the notes written to ``events.log`` (rank 0).
    """

    def __init__(self, run: str | Path | None, device: torch.device | str = "cpu", progress: bool = True,
                 log: Callable[[str], None] | None = None, dist: DistContext | None = None):
        self.run = RunDir(run) if run is not None else None
        self.dist = dist if dist is not None else init_distributed(torch.device(device))
        self.device = self.dist.device
        self.progress = progress and self.dist.is_main
        self._log = log
        self._lock: RunDirLock | None = None       #: rank 0's
        self._locked = False
        self._held: list[tuple[float, str]] | None = [] if run is not None else None  #: notes not yet written

    # ------------------------------------------------------------------------------ housekeeping
    def note(self, msg: str) -> None:
        """Tell the user (``log`` or stderr) and ``events.log`` (held until :meth:`begin_writing`)."""
        if not self.dist.is_main:
            return
        if self._held is not None:
            self._held.append((time.time(), msg))
        elif self.run is not None:
            self.run.note(msg)
        if self._log is not None:
            self._log(msg)
        elif self.progress:
            print(msg, file=sys.stderr, flush=True)

    def lock(self) -> "Trainer":
        """Rank 0 takes the run directory's writer lock (creating the directory), held until :meth:`close`;
        :class:`RunDirLocked` on every rank when another training run holds it."""
        if self.run is None or self._locked:
            return self
        why = None
        if self.dist.is_main:
            self._made_dir = not self.run.path.exists()
            try:
                self._lock = RunDirLock(self.run.path).__enter__()
            except Exception as e:
                why = e
        msg = self.dist.broadcast_object(None if why is None else str(why))
        if why is not None:
            raise why
        if msg is not None:
            raise RunDirLocked(msg)
        self._locked = True
        return self

    def prepare(self, resume: bool) -> Path | None:
        """The run directory's latest checkpoint when resuming (rank 0 looks; every rank gets it), else
        None. Reads only: ``resume=False`` wipes the directory later, in :meth:`begin_writing`."""
        self.lock()
        ckpt = self.run.latest_checkpoint() if self.dist.is_main and resume else None
        ckpt = self.dist.broadcast_object(str(ckpt) if ckpt is not None else None)
        return Path(ckpt) if ckpt is not None else None

    def begin_writing(self, resume: bool) -> None:
        """The first write of the session, once every input is checked: rank 0 wipes the run directory
        (``resume=False``), creates it and writes the notes held so far."""
        if self._held is None:
            return
        self.lock()
        held, self._held = self._held, None
        if not self.dist.is_main:
            return
        if resume:
            self.run.read_run_info()        # a damaged run.json fails before anything is written
        elif self.run.has_state():
            self.run.reset()
            held.insert(0, (time.time(), f"--no-resume: cleared the previous run in {self.run.path}"))
        self.run.create()
        for when, msg in held:
            self.run.note(msg, when)

    def load_state(self, ckpt: Path | None, kind: str) -> dict | None:
        """The training state of ``ckpt`` after checking it belongs to a ``kind`` run of this engine;
        :class:`~lopr_models.checkpoint.CheckpointError` naming the file otherwise."""
        if ckpt is None:
            return None
        from ..checkpoint import TRAINING_STATE_FILE, CheckpointError

        f = ckpt / TRAINING_STATE_FILE
        state = load_training_state(ckpt, device="cpu")
        if state is None:
            raise CheckpointError(f"{f}: missing, so {ckpt} cannot be resumed (use --no-resume or another --out)")
        if state.get("kind") != kind:
            raise CheckpointError(f"{f}: the state of a {state.get('kind')!r} run, not {kind}; cannot resume "
                                  "(use --no-resume or another --out)")
        if int(state.get("version", 1)) < STATE_VERSION:
            raise CheckpointError(f"{f}: written by an older trainer (training state version "
                                  f"{state.get('version', 1)}); resume is not possible: use --no-resume or "
                                  "another --out")
        missing = [k for k in _STATE_KEYS if k not in state]
        if missing or not isinstance(state["data"], dict) or "sampler" not in state["data"]:
            raise CheckpointError(f"{f}: damaged training state (no {', '.join(missing) or 'data.sampler'})")
        return state

    # ------------------------------------------------------------------------------------- setup
    def attach(self, task: TrainTask, state: dict | None = None) -> "Trainer":
        """Build the optimisers, schedulers, scalers, EMA and the (distributed / compiled) loss graph of
        ``task``, and restore ``state`` (a resumed training state) when given."""
        cfg, dev = task.config, self.device
        self.task, self.cfg = task, cfg
        self.precision = Precision(dev, cfg.amp, cfg.amp_dtype)
        specs = task.optimizers()
        trainable = {id(p) for s in specs.values() for p in s.params}
        for p in task.model.parameters():          # what no optimiser steps takes no gradient (and no DDP sync)
            if id(p) not in trainable:
                p.requires_grad_(False)
        self.specs = specs
        self.optimizers = {
            name: torch.optim.AdamW(s.params, lr=s.lr, betas=s.betas or cfg.betas,
                                    weight_decay=cfg.weight_decay if s.weight_decay is None else s.weight_decay)
            for name, s in specs.items()}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.schedulers = {name: torch.optim.lr_scheduler.LambdaLR(opt, cfg.lr_factor)
                               for name, opt in self.optimizers.items()}
        self.scalers = {name: self.precision.scaler() for name in self.optimizers}
        self.ema = None
        if cfg.ema_decay > 0:
            from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

            self.ema = AveragedModel(task.model, multi_avg_fn=get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=False)
        self.multi_phase = len(specs) > 1
        graph: nn.Module = _LossGraph(task.model)
        if self.dist.distributed and not self.multi_phase:
            ids = [dev.index] if dev.type == "cuda" else None
            graph = nn.parallel.DistributedDataParallel(graph, device_ids=ids, find_unused_parameters=True,
                                                        **_no_buffer_sync())
        if cfg.compile:
            graph = torch.compile(graph, backend=cfg.compile_backend)
        self.graph = graph
        self.step = 0
        if state is not None:
            self._restore(state)
        return self

    def _restore(self, state: dict) -> None:
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
            self.schedulers[name].load_state_dict(state["schedulers"][name])
            sc = self.scalers[name]
            if sc is not None and state["scalers"].get(name) is not None:
                sc.load_state_dict(state["scalers"][name])
        if self.ema is not None:
            if state.get("ema") is None:
                raise ValueError("the checkpoint has no EMA state, but train.ema_decay is set")
            self.ema.load_state_dict(state["ema"])
        self.task.load_state_dict(state.get("task", {}))
        rngs = state["rng"]
        if len(rngs) == self.dist.world_size:
            restore_rng_state(rngs[self.dist.rank], self.task.generators())
        else:
            self.note(f"warning: the run was trained on {len(rngs)} process(es), now {self.dist.world_size}: "
                      "the data order is kept, the random streams start afresh (resume is not bit-exact)")
            self._reseed(int(state["step"]))
        self.step = int(state["step"])

    def _reseed(self, step: int) -> None:
        seed = int(np.random.SeedSequence([self.cfg.seed, step, self.dist.rank]).generate_state(1)[0])
        torch.manual_seed(seed)
        for i, g in enumerate(self.task.generators().values()):
            g.manual_seed(seed + 1 + i)

    def _training_state(self, step: int, sampler: StepBatchSampler) -> dict:
        from ..registry import config_to_dict

        rng = self.dist.all_gather_object(capture_rng_state(self.task.generators()))
        return {
            "kind": self.task.kind, "version": STATE_VERSION, "step": step,
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "schedulers": {k: s.state_dict() for k, s in self.schedulers.items()},
            "scalers": {k: (s.state_dict() if s is not None else None) for k, s in self.scalers.items()},
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "rng": rng, "world_size": self.dist.world_size,
            "data": {**self.task.data_info, "sampler": sampler.state_dict()},
            "train_config": config_to_dict(self.cfg),
            "task": self.task.state_dict(),
        }

    def _loader(self, sampler: StepBatchSampler):
        workers = self.cfg.num_workers
        kw = dict(persistent_workers=True, prefetch_factor=self.cfg.prefetch_factor) if workers > 0 else {}
        # A generator of its own: the loader's base seed must not consume the global RNG (dropout's).
        gen = torch.Generator().manual_seed(self.cfg.seed)
        return torch.utils.data.DataLoader(_TaskData(self.task.fetcher(), len(self.task)), batch_sampler=sampler,
                                           num_workers=workers,
                                           collate_fn=_fetch, pin_memory=self.device.type == "cuda",
                                           generator=gen, **kw)

    # -------------------------------------------------------------------------------------- step
    def _phase(self, phase: Phase, batches: list, ctxs: list[dict], acc: dict) -> None:
        opt, scaler = self.optimizers[phase.optimizer], self.scalers[phase.optimizer]
        spec = self.specs[phase.optimizer]
        n = len(batches)
        opt.zero_grad(set_to_none=True)
        if phase.enter is not None:
            phase.enter()
        try:
            for m, (b, ctx) in enumerate(zip(batches, ctxs)):
                no_sync = isinstance(self.graph, nn.parallel.DistributedDataParallel) and m < n - 1
                with (self.graph.no_sync() if no_sync else contextlib.nullcontext()), \
                        self.precision.autocast(phase.autocast):
                    terms = self.graph(phase, b, ctx)
                loss = terms["loss"] if n == 1 else terms["loss"] / n
                (scaler.scale(loss) if scaler is not None else loss).backward()
                for k, v in terms.items():
                    if k != "loss":
                        v = v.detach().float()
                        acc[k] = v / n if k not in acc else acc[k] + v / n
            if self.multi_phase:
                all_reduce_gradients(spec.params, self.dist.world_size)
            if scaler is not None and spec.clip > 0:
                scaler.unscale_(opt)
            if spec.clip > 0:
                key = f"{phase.name}_grad_norm" if phase.name else "grad_norm"
                acc[key] = torch.nn.utils.clip_grad_norm_(spec.params, spec.clip).detach()
            if scaler is not None:
                scaler.step(opt)
                scaler.update()
            else:
                opt.step()
        finally:
            if phase.exit is not None:
                phase.exit()

    def step_batch(self, batch: Any, step: int) -> dict[str, float]:
        """One optimisation step of the attached task on ``batch`` (already on the device, not
        augmented again) at 0-based step ``step``; returns the logged values as floats."""
        logs = self._optimise([batch], step)
        return {k: float(v) for k, v in logs.items()}

    def _train_step(self, micros: list, step: int, sampler: StepBatchSampler) -> dict:
        batches = [self.task.to_device(b, step, m, sampler.positions(step, m)) for m, b in enumerate(micros)]
        return self._optimise(batches, step)

    def _optimise(self, batches: list, step: int) -> dict:
        task = self.task
        task.model.train()
        logs: dict[str, Any] = {"lr": self.optimizers[next(iter(self.optimizers))].param_groups[0]["lr"]}
        logs.update(task.begin_step(step))
        ctxs: list[dict] = [{} for _ in batches]
        for phase in task.phases(step):
            self._phase(phase, batches, ctxs, logs)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")     # an optimiser that did not step yet (a GAN before adv_start)
            for s in self.schedulers.values():
                s.step()
        if self.ema is not None:
            self.ema.update_parameters(task.model)
        return logs

    # -------------------------------------------------------------------------------------- loop
    def fit(self, task: TrainTask, state: dict | None, last_checkpoint: Path | None = None,
            stop_after: int | None = None) -> TrainResult:
        """Train ``task`` from ``state`` (a resumed training state, or None) to ``task.config.steps``."""
        if self.run is None:
            raise ValueError("Trainer.fit needs a run directory")
        self.begin_writing(resume=True)         # a no-op after the family's own call
        self.attach(task, state)
        cfg, step, total = self.cfg, self.step, self.cfg.steps
        sampler = StepBatchSampler(len(task), task.epoch_order, cfg.batch_size, rank=self.dist.rank,
                                   world_size=self.dist.world_size, accumulate=cfg.accumulate, start_step=step,
                                   total_steps=total, seed=cfg.seed)
        if state is not None:
            sampler.check_resume(state["data"]["sampler"])
        log = RunLog(self.run, task.csv_fields, total, step, state is not None, self.dist.is_main, cfg.tensorboard,
                     self.progress, task.progress_keys, task.kind, self.note)
        prev_det = torch.are_deterministic_algorithms_enabled()
        if cfg.deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        t_session, done_here = time.perf_counter(), 0
        try:
            loader = iter(self._loader(sampler)) if step < total else None
            while step < total:
                t0 = time.perf_counter()
                micros = [next(loader) for _ in range(cfg.accumulate)]
                wait = time.perf_counter() - t0
                logs = self._train_step(micros, step, sampler)
                epoch = int(sampler.positions(step, 0)[0] // sampler.n)
                step, done_here = step + 1, done_here + 1
                log.add(step, epoch, logs, time.perf_counter() - t0, wait)
                stop = stop_after is not None and done_here >= stop_after
                if step % cfg.log_every == 0 or step == total:
                    log.flush(last_checkpoint)
                if self.dist.is_main and cfg.image_every and (step % cfg.image_every == 0 or step == total):
                    self._images(step, micros[0], log.tb)
                if step % cfg.checkpoint_every == 0 or step == total or stop:
                    last_checkpoint = self._save(step, sampler, log, last_checkpoint)
                if stop:
                    break
            log.flush(last_checkpoint)
            if last_checkpoint is None:        # nothing to train (steps = 0): still leave a checkpoint
                last_checkpoint = self._save(step, sampler, log, None)
        finally:
            torch.use_deterministic_algorithms(prev_det)
            log.close()
        elapsed = time.perf_counter() - t_session
        self.note(f"session done: step {step}/{total}, {done_here} steps in {elapsed:.1f} s ({log.median_step_s:.3f} "
                  f"s/step median, {100 * log.data_wait_fraction:.1f} % waiting for data), checkpoint {last_checkpoint}")
        return TrainResult(step, last_checkpoint, elapsed, log.median_step_s, log.data_wait_fraction, log.first,
                           log.last, self.run.path)

    def _save(self, step: int, sampler: StepBatchSampler, log: RunLog, last_checkpoint) -> Path:
        """Checkpoint ``step`` (every rank gives its RNG state; rank 0 writes), after the logs are read back."""
        log.flush(last_checkpoint)
        ts = self._training_state(step, sampler)
        if self.dist.is_main:
            ema = self.ema.module if self.ema is not None else None
            path = save_checkpoint(self.task.model, self.run.checkpoint_path(step), training_state=ts, ema=ema)
            self.run.mark_latest(path)
            self.run.prune(self.cfg.keep_checkpoints)
        self.dist.barrier()
        return self.run.checkpoint_path(step)

    def _images(self, step: int, batch: Any, tb: TensorBoardLogger) -> None:
        from .images import image_grid, save_image_grid

        rows = self.task.write_images(step, batch)
        if rows is None:
            return
        frames, labels = rows
        save_image_grid(self.run.images / f"step_{step:08d}.png", frames, labels=labels)
        tb.image("train/images", step, image_grid(frames, labels))

    def close(self) -> None:
        """End the session: release the run directory's lock and the process group."""
        if self._lock is not None:
            self._lock.__exit__(None, None, None)
            self._lock = None
            if getattr(self, "_made_dir", False) and self._held is not None:   # failed before writing:
                with contextlib.suppress(OSError):                            # leave no empty run directory
                    (self.run.path / RunDirLock.lock_name).unlink()
                    self.run.path.rmdir()
        self._locked = False
        self.dist.close()
