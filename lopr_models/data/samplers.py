"""The batch order of training: a pure function of the step, so that resuming needs nothing but the step.

An epoch ``e`` serves the dataset indices in the order ``order(e)`` (a permutation of ``0 .. n-1``
that depends only on the seed and ``e``), epochs follow each other without a break, and global step
``k`` consumes positions ``k G .. (k + 1) G - 1`` of that endless stream (``G`` the global batch).
Position ``p`` is item ``order(p // n)[p % n]`` of epoch ``p // n``.

With ``W`` ranks and ``A`` accumulation micro-steps the global batch is cut into ``W A``
micro-batches of ``B = G / (W A)``: micro-step ``m`` of rank ``r`` gets positions
``k G + (m W + r) B .. + B - 1``. One process at batch ``G`` therefore sees exactly the samples
that ``W`` processes see together, and the state of a run's data order is its step alone
(:meth:`StepBatchSampler.state_dict` records the rest only to check a resume).

:class:`StepBatchSampler` is a ``torch.utils.data.Sampler`` for ``DataLoader(batch_sampler=...)``:
it yields this rank's micro-batches as lists of ``(index, epoch)`` pairs from ``start_step`` to
``total_steps``, so a DataLoader with workers and prefetching serves them in order.
"""
from __future__ import annotations

import math
from typing import Callable, Iterator

import numpy as np
from torch.utils.data import Sampler

__all__ = ["StepBatchSampler", "permutation_order"]


class permutation_order:  # noqa: N801  (used like a function: order = permutation_order(n, seed); order(epoch))
    """``order(epoch)``: a fresh permutation of ``0 .. n-1`` per epoch, ``default_rng([seed, epoch])``
    (picklable)."""

    def __init__(self, n: int, seed: int):
        self.n, self.seed = int(n), int(seed)

    def __call__(self, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.seed, int(epoch)]).permutation(self.n)


class StepBatchSampler(Sampler):
    """This rank's micro-batches of ``(index, epoch)`` pairs, step by step (module docstring).

    Args:
        n: dataset length.
        order: ``order(epoch)`` -> permutation of ``0 .. n-1``.
        global_batch: ``G``, samples per optimisation step over all ranks and micro-steps.
        rank, world_size, accumulate: this process's place in the global batch.
        start_step, total_steps: the steps to serve (resume from ``start_step``).
        seed: recorded in the state (the order already depends on it).
    """

    def __init__(self, n: int, order: Callable[[int], np.ndarray], global_batch: int, *, rank: int = 0,
                 world_size: int = 1, accumulate: int = 1, start_step: int = 0, total_steps: int = 0,
                 seed: int = 0):
        if n < 1:
            raise ValueError("the dataset is empty")
        if global_batch < 1 or accumulate < 1 or world_size < 1:
            raise ValueError("global_batch, accumulate and world_size must be >= 1")
        parts = world_size * accumulate
        if global_batch % parts:
            raise ValueError(f"the batch size {global_batch} is not divisible by world size x accumulation "
                             f"= {world_size} x {accumulate}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.n, self.order, self.global_batch = int(n), order, int(global_batch)
        self.rank, self.world_size, self.accumulate = int(rank), int(world_size), int(accumulate)
        self.micro_batch = self.global_batch // parts
        self.start_step, self.total_steps, self.seed = int(start_step), int(total_steps), int(seed)
        self._cache: dict[int, np.ndarray] = {}

    @property
    def steps_per_epoch(self) -> int:
        return int(math.ceil(self.n / self.global_batch))

    def _epoch(self, e: int) -> np.ndarray:
        o = self._cache.get(e)
        if o is None:
            o = np.asarray(self.order(e), np.int64)
            if o.shape != (self.n,):
                raise ValueError(f"order({e}) has shape {o.shape}, expected ({self.n},)")
            self._cache = {k: v for k, v in self._cache.items() if k >= e - 1}
            self._cache[e] = o
        return o

    def positions(self, step: int, micro: int) -> np.ndarray:
        """Stream positions of micro-step ``micro`` of this rank at ``step``."""
        first = step * self.global_batch + (micro * self.world_size + self.rank) * self.micro_batch
        return np.arange(first, first + self.micro_batch, dtype=np.int64)

    def items(self, step: int, micro: int) -> list[tuple[int, int]]:
        """``[(index, epoch), ...]`` of micro-step ``micro`` of this rank at ``step``."""
        out = []
        for p in self.positions(step, micro):
            e = int(p // self.n)
            out.append((int(self._epoch(e)[p % self.n]), e))
        return out

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for step in range(self.start_step, self.total_steps):
            for micro in range(self.accumulate):
                yield self.items(step, micro)

    def __len__(self) -> int:
        return max(0, self.total_steps - self.start_step) * self.accumulate

    def state_dict(self) -> dict:
        return {"n": self.n, "seed": self.seed, "global_batch": self.global_batch}

    def check_resume(self, state: dict) -> None:
        """Refuse a resume whose data order would differ (another dataset size, seed or batch)."""
        now = self.state_dict()
        for k, v in now.items():
            if k in state and int(state[k]) != v:
                what = {"n": "number of samples", "global_batch": "batch size"}.get(k, k)
                raise ValueError(f"cannot resume the data order: {what} was {int(state[k])}, now {v} "
                                 "(resume needs the same data, seed and batch size)")
