"""Helpers shared by the benchmark scripts (importable because a script's own folder is on sys.path)."""
from __future__ import annotations

import platform


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo, else what :mod:`platform` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def add_device_args(ap, threads: int = 2) -> None:
    """The options every model benchmark takes: ``--json``, ``--threads``, ``--device``."""
    ap.add_argument("--json", action="store_true", help="print one JSON object (and nothing else on stdout)")
    ap.add_argument("--threads", type=int, default=threads, help=f"torch CPU threads (default {threads})")
    ap.add_argument("--device", default="auto", help="auto (CPU, and CUDA when available) | cpu | cuda")


def reporter(as_json: bool):
    """Progress lines: to stderr when stdout carries the JSON object."""
    import sys

    return (lambda m: print(m, file=sys.stderr, flush=True)) if as_json else (lambda m: print(m, flush=True))


def chosen_devices(choice: str) -> list:
    """``auto``: the CPU, and CUDA when available; ``cpu``; ``cuda`` (exits when there is none)."""
    import torch

    if choice == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: CUDA is not available")
    devices = [torch.device("cpu")] if choice in ("auto", "cpu") else []
    if choice in ("auto", "cuda") and torch.cuda.is_available():
        devices.append(torch.device("cuda"))
    return devices


def finish(out: dict, as_json: bool, say) -> dict:
    """Print the JSON object (``--json``) or the goals line; return ``out``."""
    import json

    if as_json:
        print(json.dumps(out, indent=2))
    else:
        say("goals: " + ", ".join(f"{k}={'yes' if v else 'NO'}" for k, v in out["goals"].items()))
    return out


def peak_memory_mb(module, device, call, cpu_call=None, input_bytes: int = 0) -> float:
    """Peak memory (MiB) of ``call()``: on CUDA ``torch.cuda.max_memory_allocated`` over the call; on
    the CPU the module's weights and buffers plus ``input_bytes`` plus the peak growth of the resident
    set size during ``cpu_call()`` (default ``call``; a caller passes one step of a loop whose steps run
    one after another). NaN where the resident set cannot be read."""
    import math

    import torch

    from lopr_models.evaluation.profiling import _cpu_peak_growth

    with torch.inference_mode():
        if device.type == "cuda":
            torch.cuda.synchronize(device)
            torch.cuda.reset_peak_memory_stats(device)
            call()
            torch.cuda.synchronize(device)
            return torch.cuda.max_memory_allocated(device) / 2 ** 20
        static = sum(t.numel() * t.element_size() for t in list(module.parameters()) + list(module.buffers()))
        growth = _cpu_peak_growth(cpu_call or call)
    return math.nan if growth is None else (static + input_bytes + growth) / 2 ** 20
