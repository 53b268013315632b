"""Speed and memory of one prediction (the Hz and Memory columns of the results table).

Speed and memory: one prediction of ``speed_horizon`` (15) frames, one sample, batch 1, on a real
observed window, after ``warmup`` runs. Hz = 1 / median wall time of ``speed_runs`` runs
(``time.perf_counter``; CUDA synchronised), after a warm-up of at least 2 runs and 1 s. Memory, in MiB (2^20 bytes):

* CUDA: ``torch.cuda.max_memory_allocated`` during one prediction after
  ``reset_peak_memory_stats`` (weights, input, activations and output: everything allocated by
  torch's caching allocator);
* CPU: the bytes of the model's parameters and buffers and of the input, plus the peak growth of
  the process's resident set size during one prediction: the kernel's high-water mark ``VmHWM``,
  reset through ``/proc/self/clear_refs`` just before the call, minus ``VmRSS`` then, with glibc
  told to serve blocks of 64 KiB and more by fresh ``mmap`` for the call so that tensors are new
  pages, not reused heap (Linux only; NaN elsewhere). Linux updates RSS counters lazily, so the
  figure is good to about 0.25 MB per thread; smaller allocations served from the heap are missed.
"""
from __future__ import annotations

import math
import statistics
import time
from typing import Any, Callable

import torch

__all__ = ["measure_speed", "measure_memory"]


def _status_bytes(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _libc():
    import ctypes
    import ctypes.util
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def _cpu_peak_growth(fn: Callable[[], Any]) -> int | None:
    """Peak growth of the resident set size (bytes) while ``fn`` runs, from the kernel's high-water
    mark (``/proc/self/clear_refs`` = 5 resets VmHWM, Linux >= 4.0). During the call glibc is told to
    serve blocks >= 64 KiB by fresh ``mmap`` (``mallopt(M_MMAP_THRESHOLD)``) after ``malloc_trim``, so
    that tensors show as new resident pages rather than reused heap; afterwards the threshold goes
    back to glibc's 128 KiB default. Linux counts RSS per thread lazily (up to 64 pages, 256 KiB, of
    error per thread). None where this is not available."""
    libc = _libc()
    try:
        if libc is not None:
            libc.mallopt(-3, 1 << 16)          # M_MMAP_THRESHOLD
            libc.malloc_trim(0)
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        base = _status_bytes("VmRSS:")
        out = fn()
        peak = _status_bytes("VmHWM:")
        del out
    except OSError:
        return None
    finally:
        if libc is not None:
            libc.mallopt(-3, 128 * 1024)
    if base is None or peak is None:
        return None
    return max(0, peak - base)


def _prepare(model, observed: torch.Tensor):
    device = torch.device(model.device) if hasattr(model, "device") else observed.device
    x = observed.to(device)
    cuda = device.type == "cuda"
    g = torch.Generator(device=device).manual_seed(0)
    return device, x, cuda, g


def _on(conditioning: dict | None, device) -> dict | None:
    if not conditioning:
        return None
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in conditioning.items()}


def measure_speed(model, observed: torch.Tensor, horizon: int = 15, runs: int = 10, warmup: int = 2,
                  warmup_s: float = 1.0, conditioning: dict | None = None) -> dict:
    """Hz of one ``horizon``-frame, one-sample prediction of ``observed`` (1, T_O, H, W) on the model's
    device: 1 / median of ``runs`` timed runs after a warm-up of at least ``warmup`` runs *and*
    ``warmup_s`` seconds (on a loaded CPU torch's thread pool needs a moment to settle: the first
    dozen calls of a sub-millisecond model can take 50 ms each). ``conditioning``: the inputs of one
    window for models that need them (batch 1). Returns dict(hz, seconds, runs, warmup_runs)."""
    device, x, cuda, g = _prepare(model, observed)
    cond = _on(conditioning, device)
    with torch.inference_mode():
        n_warm, t0 = 0, time.perf_counter()
        while n_warm < max(0, warmup) or (time.perf_counter() - t0 < warmup_s and n_warm < 100_000):
            model.predict(x, horizon, 1, conditioning=cond, generator=g)
            if cuda:
                torch.cuda.synchronize(device)
            n_warm += 1
        times = []
        for _ in range(max(1, runs)):
            t0 = time.perf_counter()
            model.predict(x, horizon, 1, conditioning=cond, generator=g)
            if cuda:
                torch.cuda.synchronize(device)
            times.append(time.perf_counter() - t0)
    sec = statistics.median(times)
    return dict(hz=1.0 / sec if sec > 0 else math.inf, seconds=sec, runs=len(times), warmup_runs=n_warm)


def measure_memory(model, observed: torch.Tensor, horizon: int = 15, warmup: int = 1,
                   conditioning: dict | None = None) -> dict:
    """Peak memory (MiB) of one ``horizon``-frame, one-sample prediction at batch 1, after warm-up;
    see the module docstring. Returns dict(memory_mb, memory_kind)."""
    device, x, cuda, g = _prepare(model, observed)
    cond = _on(conditioning, device)
    with torch.inference_mode():
        for _ in range(max(0, warmup)):
            model.predict(x, horizon, 1, conditioning=cond, generator=g)
        if cuda:
            torch.cuda.synchronize(device)
            torch.cuda.reset_peak_memory_stats(device)
            out = model.predict(x, horizon, 1, conditioning=cond, generator=g)
            torch.cuda.synchronize(device)
            mem = torch.cuda.max_memory_allocated(device)
            del out
            return dict(memory_mb=mem / 2**20,
                        memory_kind="torch.cuda.max_memory_allocated (weights, input, activations, output)")
        static = sum(t.numel() * t.element_size() for t in list(model.parameters()) + list(model.buffers()))
        static += x.numel() * x.element_size()
        growth = _cpu_peak_growth(lambda: model.predict(x, horizon, 1, conditioning=cond, generator=g))
        if growth is None:
            return dict(memory_mb=math.nan, memory_kind="not measurable here (needs Linux /proc/self/clear_refs)")
        return dict(memory_mb=(static + growth) / 2**20,
                    memory_kind="parameters + buffers + input + peak growth of the resident set size during "
                                "one prediction (kernel high-water mark, CPU)")
