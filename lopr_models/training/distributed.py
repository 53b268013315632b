"""Data-parallel training across processes, launched by ``torchrun``.

    torchrun --standalone --nproc_per_node=8 -m lopr_models.cli train lopr ...          # one machine
    torchrun --nnodes=4 --node_rank=$R --rdzv_backend=c10d --rdzv_endpoint=$HOST:29400 \\
             --nproc_per_node=8 -m lopr_models.cli train lopr ...                       # several

torchrun sets ``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE`` (and the rendezvous); :func:`init_distributed`
reads them, joins the process group (NCCL on CUDA, gloo on CPU) and picks ``cuda:LOCAL_RANK``. A plain
``python -m lopr_models.cli ...`` is a world of one and touches no process group.

Gradients are averaged across ranks in one of two ways (:class:`lopr_models.training.engine.Trainer`):
families with one optimiser step per batch are wrapped in ``DistributedDataParallel`` (bucketed
all-reduce overlapped with the backward pass); families with several phases per step (the VAE-GAN's
generator / discriminator / R1 steps on disjoint parameter sets) average each optimiser's
gradients with :func:`all_reduce_gradients` before it steps, as StyleGAN2-ADA does.
"""
from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any, Iterable

import torch

__all__ = ["DistContext", "init_distributed", "all_reduce_gradients"]


@dataclass
class DistContext:
    """Rank, world size and the device of this process."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None
    owns_group: bool = False            #: this context initialised the process group (and ends it)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def barrier(self) -> None:
        if self.distributed:
            torch.distributed.barrier()

    def broadcast_object(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank."""
        if not self.distributed:
            return obj
        box = [obj]
        torch.distributed.broadcast_object_list(box, src=0)
        return box[0]

    def all_gather_object(self, obj: Any) -> list:
        """Every rank's ``obj``, in rank order."""
        if not self.distributed:
            return [obj]
        out: list = [None] * self.world_size
        torch.distributed.all_gather_object(out, obj)
        return out

    def close(self) -> None:
        if self.owns_group and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
            self.owns_group = False


def init_distributed(device: torch.device, timeout_s: float = 1800.0) -> DistContext:
    """The distributed context of this process from torchrun's environment (a world of one without
    it). ``device`` is the requested device: with CUDA each rank takes ``cuda:LOCAL_RANK``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext(device=device)
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
        backend = "nccl"
    else:
        backend = "gloo"
    owns = False
    if not torch.distributed.is_initialized():
        kwargs = {"device_id": device} if backend == "nccl" else {}
        torch.distributed.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout_s), **kwargs)
        owns = True
    return DistContext(rank=rank, world_size=world, local_rank=local, device=device, backend=backend,
                       owns_group=owns)


def all_reduce_gradients(params: Iterable[torch.nn.Parameter], world_size: int) -> None:
    """Average the gradients of ``params`` over the ranks, in one flat buffer per dtype (parameters
    without a gradient on every rank stay without one)."""
    if world_size <= 1:
        return
    grads = [p.grad for p in params if p.grad is not None]
    by_dtype: dict = {}
    for g in grads:
        by_dtype.setdefault(g.dtype, []).append(g)
    for group in by_dtype.values():
        flat = torch.cat([g.reshape(-1) for g in group])
        torch.distributed.all_reduce(flat)
        flat.div_(world_size)
        offset = 0
        for g in group:
            n = g.numel()
            g.copy_(flat[offset:offset + n].view_as(g))
            offset += n
