"""Speed and memory of the diffusion batch decoder: one 15-frame refinement at batch 1, the full DDPM
sampler against the few-step one.

    python benchmarks/diffusion.py [--json] [--threads 2] [--size paper|recipe|tiny] [--few-steps 10]
                                   [--few-sampler ddim|ddpm] [--full-timed-steps 3] [--device auto|cpu|cuda]
                                   [--max-seconds 900]

What is timed (``time.perf_counter``, CUDA synchronised, inside ``torch.inference_mode``), on random
``x_hat`` (1, Delta, 128, 128) and preceding frame (1, 128, 128), with random weights (speed does not
depend on the values):

* ``few``: one call ``decoder.refine(x_hat, x_prev, steps=FEW, sampler="ddim", generator=g)``, the
  whole few-step sampler (``few_seconds``, ``few_hz = 1 / few_seconds``), median of ``--runs`` after a
  warm-up step;
* ``full``: the full DDPM chain (``num_train_timesteps`` steps, 1000 at paper size). When the chain
  would take longer than ``--max-seconds`` (paper size on a CPU: hours) the benchmark times its first
  ``--full-timed-steps`` steps (``refine(..., max_steps=n)``: the same code stopped early) and scales
  by the step count; ``full_extrapolated`` says which. Each step costs the
  same, so the scaling is exact up to timing noise.
* ``speedup = full_seconds / few_seconds``.

Roofline: ``gflop`` is the floating-point work of one few-step refinement (``step_gflop`` per UNet
call, counted by ``torch.utils.flop_counter.FlopCounterMode``, multiply-add = 2; the scheduler's
arithmetic is negligible), ``matmul_gflops`` the rate of a 2048^2 fp32 matrix product on the same
device and threads, and ``bound_hz = matmul_gflops / gflop`` an upper bound on ``few_hz`` here.

Memory (MiB): on CUDA ``torch.cuda.max_memory_allocated`` during one few-step refinement; on the CPU
the weights + inputs plus the peak growth of the resident set size during one UNet step (the
sampler runs its steps one after another, so one step's peak is the refinement's).

Sizes: ``paper`` (``DiffusionDecoderConfig.paper()``: widths 64-256, 34.4 M parameters, 1000 steps),
``recipe`` (the CPU size of ``recipes/diffusion_decoder.json``: widths 16, 32 on 4 x 4 patches, 50
steps) and ``tiny`` (the tests' size, 4-frame windows at 32 x 32; smoke runs).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from _common import add_device_args, chosen_devices, cpu_name, finish, peak_memory_mb, reporter  # noqa: E402  (benchmarks/ on sys.path)
from predict import _sync, count_gflop, matmul_gflops  # noqa: E402


def decoder_config(size: str):
    from lopr_models.models.diffusion_decoder import DiffusionDecoderConfig

    if size == "paper":
        return DiffusionDecoderConfig.paper(), 128
    if size == "tiny":
        return DiffusionDecoderConfig.tiny(), 32
    if size == "recipe":
        recipe = json.loads((REPO / "recipes" / "diffusion_decoder.json").read_text())
        fields = dict(recipe["stages"]["diffusion"]["config"]["model"])
        fields.pop("preset", None)
        return DiffusionDecoderConfig(**fields), 128
    raise SystemExit(f"--size must be paper, recipe or tiny, got {size!r}")


def _timed(fn, device, runs: int) -> list[float]:
    times = []
    for _ in range(max(1, runs)):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return times


def _memory_mb(dec, x_hat, x_prev, few_steps: int, sampler: str, device) -> float:
    g = torch.Generator(device=device).manual_seed(0)
    with torch.inference_mode():
        cond = dec._condition(x_hat, x_prev)
    window_bytes = x_hat.numel() * x_hat.element_size() * 4        # inputs, noisy frames, conditioning
    return peak_memory_mb(dec, device, lambda: dec.refine(x_hat, x_prev, steps=few_steps, sampler=sampler, generator=g),
                          cpu_call=lambda: dec.denoise(x_hat, 0, cond), input_bytes=window_bytes)


def bench_device(device: torch.device, args, say) -> dict:
    from lopr_models.models.diffusion_decoder import DiffusionDecoder

    cfg, side = decoder_config(args.size)
    dec = DiffusionDecoder(cfg).to(device).eval()
    gen = torch.Generator().manual_seed(0)
    x_hat = torch.rand(1, cfg.delta, side, side, generator=gen).to(device)
    x_prev = torch.rand(1, side, side, generator=gen).to(device)
    cond = dec._condition(x_hat, x_prev)
    full_steps = cfg.num_train_timesteps
    few = min(args.few_steps, full_steps)
    res = {"device": device.type, "parameters": dec.parameter_count(), "delta": cfg.delta, "grid": side,
           "full_steps": full_steps, "few_steps": few, "few_sampler": args.few_sampler}
    with torch.inference_mode():
        res["step_gflop"] = count_gflop(lambda: dec.denoise(x_hat, 0, cond))
        t0 = time.perf_counter()
        dec.denoise(x_hat, 0, cond)                                   # warm-up
        _sync(device)
        res["warmup_seconds"] = time.perf_counter() - t0
        step = statistics.median(_timed(lambda: dec.denoise(x_hat, 0, cond), device, 2))
        res["step_seconds"] = step
        say(f"  {device.type}: one UNet step {step:.3f} s ({res['step_gflop']:.1f} GFLOP)")

        def few_call():
            dec.refine(x_hat, x_prev, steps=few, sampler=args.few_sampler, generator=torch.Generator().manual_seed(0))

        res["few_seconds"] = statistics.median(_timed(few_call, device, args.runs))
        res["few_hz"] = 1.0 / res["few_seconds"]
        say(f"  {device.type}: {args.few_sampler}-{few} refinement {res['few_seconds']:.2f} s ({res['few_hz']:.3g} Hz)")

        if step * full_steps <= args.max_seconds:
            def full_call():
                dec.refine(x_hat, x_prev, steps=None, sampler="ddpm", generator=torch.Generator().manual_seed(0))

            res["full_seconds"] = statistics.median(_timed(full_call, device, 1))
            res["full_extrapolated"], res["full_timed_steps"] = False, full_steps
        else:
            n = max(1, min(args.full_timed_steps, full_steps))
            t0 = time.perf_counter()
            dec.refine(x_hat, x_prev, steps=None, sampler="ddpm", generator=torch.Generator().manual_seed(0),
                       max_steps=n)
            _sync(device)
            res["full_seconds"] = (time.perf_counter() - t0) / n * full_steps
            res["full_extrapolated"], res["full_timed_steps"] = True, n
        res["full_hz"] = 1.0 / res["full_seconds"]
        say(f"  {device.type}: full DDPM ({full_steps} steps) {res['full_seconds']:.1f} s"
            + (f" (from {res['full_timed_steps']} timed steps)" if res["full_extrapolated"] else ""))
    res["speedup"] = res["full_seconds"] / res["few_seconds"]
    res["gflop"] = res["step_gflop"] * few
    res["full_gflop"] = res["step_gflop"] * full_steps
    res["matmul_gflops"] = matmul_gflops(device)
    res["bound_hz"] = res["matmul_gflops"] / res["gflop"]
    res["few_gflops"] = res["gflop"] / res["few_seconds"]
    res["peak_memory_mb"] = _memory_mb(dec, x_hat, x_prev, few, args.few_sampler, device)
    say(f"  {device.type}: speed-up {res['speedup']:.1f}x; few-step work {res['gflop']:.1f} GFLOP at "
        f"{res['few_gflops']:.1f} GFLOP/s against {res['matmul_gflops']:.1f} GFLOP/s for a matrix product "
        f"(bound {res['bound_hz']:.3g} Hz); peak memory {res['peak_memory_mb']:.0f} MiB")
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_device_args(ap)
    ap.add_argument("--size", default="paper", choices=("paper", "recipe", "tiny"))
    ap.add_argument("--few-steps", type=int, default=10, help="steps of the few-step sampler (default 10)")
    ap.add_argument("--few-sampler", default="ddim", choices=("ddim", "ddpm"))
    ap.add_argument("--runs", type=int, default=1, help="timed few-step refinements (median; default 1)")
    ap.add_argument("--full-timed-steps", type=int, default=3,
                    help="steps of the full chain timed when running all of it would exceed --max-seconds")
    ap.add_argument("--max-seconds", type=float, default=900.0, help="longest full chain run end to end")
    args = ap.parse_args(argv)
    say = reporter(args.json)
    torch.set_num_threads(args.threads)
    devices = chosen_devices(args.device)
    say(f"diffusion decoder benchmark: one refinement of 15 frames at batch 1, size {args.size}; torch "
        f"{torch.__version__}, CPU {cpu_name()} ({args.threads} threads)")
    results = {d.type: bench_device(d, args, say) for d in devices}
    primary = results.get("cuda") or results["cpu"]
    goals = {f"{d}_speedup_ge_50": r["speedup"] >= 50 for d, r in results.items()}
    if "cuda" in results:
        goals["cuda_few_ge_1hz"] = results["cuda"]["few_hz"] >= 1
    keys = ["full_steps", "full_seconds", "full_hz", "full_extrapolated", "few_steps", "few_seconds", "few_hz",
            "speedup", "peak_memory_mb", "gflop", "step_gflop", "full_gflop", "matmul_gflops", "bound_hz", "parameters"]
    out = {"device": primary["device"], **{k: primary[k] for k in keys}, "size": args.size,
           "few_sampler": args.few_sampler, "threads": args.threads, "cpu": cpu_name(), "torch": torch.__version__,
           "goals": goals, "results": results,
           "timed": "DiffusionDecoder.refine(x_hat (1, Delta, H, W), x_prev) inside inference_mode, random weights; "
                    "full: all train timesteps of DDPM (scaled from its first steps when full_extrapolated)"}
    return finish(out, args.json, say)


if __name__ == "__main__":
    main()
