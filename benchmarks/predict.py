"""Speed and memory of LOPR forecasts: one 15-frame prediction from 5 observed frames at batch 1.

    python benchmarks/predict.py [--json] [--threads 2] [--vaegan paper|tiny|CKPT] [--runs 5]
                                 [--device auto|cpu|cuda] [--max-seconds 60]
                                 [--conditioning none|map_traj|all] [--ego-frame constant_velocity|planned]
                                 [--decode residual [--threshold T]] [--temperature TAU] [--fill]

What is timed (``time.perf_counter``, CUDA synchronised, inside ``torch.inference_mode``): one call
``model.predict(observed, horizon=15, num_samples=K, conditioning={"location": one-hot},
generator=g)`` on ``observed`` of shape (1, 5, 128, 128), i.e. the whole OGM -> OGM forecast:
argument checks, the VAE-GAN encoder on the 5 observed frames (posterior means), the latent
roll-out of 15 steps (posterior on the context, prior + decoder per step, K samples in one batch),
and the VAE-GAN decoder on the 15 * K predicted latents. Hz = forecasts per second = 1 / median
wall time over the timed runs (after one warm-up run; runs stop early once a case has used
``--max-seconds``). Cases:

* ``deterministic``: ``lopr_deterministic``, K = 1;
* ``stochastic``: ``lopr``, K = 1, key/value cache on; ``stochastic_nocache``: the same with
  ``model.kv_cache = False`` (the whole sequence recomputed at every step; identical outputs);
* ``stochastic_10_samples``: ``lopr``, K = 10 in one batch (``--samples K``: another K, the figures then
  named ``*_K_samples*``; the recipes' tiny sizes use K = 2, a smoke run).

``--conditioning map_traj|all`` builds the models with the map / planned-trajectory (/ camera)
conditioning of :mod:`lopr_models.models.conditioning` at paper size (DINOv2 ViT-S/14 with random
weights) and passes those inputs (:func:`conditioning_inputs`); the conditioning encoder runs
once per forecast, inside the timed call.

The same cases are also timed on the latent roll-out alone (``*_latent_hz``: ``model.rollout`` on
normalised latents, no VAE-GAN), since that is the only part the cache changes: ``cache_speedup``
is ``stochastic_latent_hz / stochastic_latent_nocache_hz``; ``cache_speedup_end_to_end`` is the
ratio of the whole forecasts. ``codec_seconds`` is the VAE-GAN's share (encode 5 + decode 15).

Roofline of that share: ``codec_gflop`` is its floating-point work (multiply-add = 2 FLOPs, counted by
``torch.utils.flop_counter.FlopCounterMode``), ``codec_gflops`` the rate it ran at, and
``matmul_gflops`` the rate of a large fp32 matrix product on the same device and threads (what the
device can sustain). ``codec_bound_hz = matmul_gflops / codec_gflop`` is an upper bound on the whole
forecast's rate with this VAE-GAN on this device: even a codec at matrix-product speed and a free
roll-out cannot go faster.

Memory (MiB): on CUDA ``torch.cuda.max_memory_allocated`` during one stochastic K = 1 forecast
after ``reset_peak_memory_stats`` (weights, input, activations, output); on the CPU the
parameters + buffers + input plus the peak growth of the resident set size during one forecast
(:func:`lopr_models.evaluation.measure_memory`). ``peak_memory_10_samples_mb`` is the same for K = 10.

Models are paper size (``LOPRConfig()``: 3 x 6 layers, 6 heads, d_model 264, about 15.5 M
parameters) with random weights: speed does not depend on the values. The VAE-GAN is the paper-size
one (``--vaegan paper``, 44.9 M parameters in the encoder + decoder), the tiny one of
``configs/vaegan_tiny.json`` (``--vaegan tiny``), or a trained checkpoint. The CPU runs use
``torch.set_num_threads(--threads)`` (2 by default); CUDA is measured too when available.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


# benchmarks/ is on sys.path when a script runs
from _common import add_device_args, chosen_devices, cpu_name, finish, peak_memory_mb, reporter  # noqa: E402

def vaegan_config(spec: str):
    from lopr_models.models.vaegan import VAEGANConfig
    from lopr_models.training import load_vaegan_config

    if spec == "paper":
        return VAEGANConfig(), None
    if spec == "tiny":
        return load_vaegan_config(REPO / "configs" / "vaegan_tiny.json")[0], None
    from lopr_models.encode import load_vaegan
    model, path = load_vaegan(spec)
    return model.config, model


#: ``--conditioning`` choices: the modalities switched on (paper-size encoders, random DINOv2 weights)
CONDITIONING = {
    "none": None,
    "map_traj": {"use_map": True, "use_trajectory": True, "use_cameras": False},
    "all": {"use_map": True, "use_trajectory": True, "use_cameras": True},
}


def build(stochastic: bool, vae_cfg, vae_model, device, conditioning: str = "none", size: str = "paper",
          ego_frame: str = "none", decode: str = "full", change_threshold: float = 0.0, temperature: float = 1.0):
    from lopr_models import create_model
    from lopr_models.models.lopr import TINY_FIELDS, LOPRConfig

    torch.manual_seed(0)
    name = "lopr" if stochastic else "lopr_deterministic"
    fields = {k: v for k, v in TINY_FIELDS.items() if k != "vaegan"} if size == "tiny" else {}
    model = create_model(name, config=LOPRConfig(stochastic=stochastic, vaegan=vae_cfg, ego_frame=ego_frame,
                                                   decode=decode, change_threshold=change_threshold,
                                                   sample_temperature=temperature if stochastic else 1.0,
                                                   conditioning=CONDITIONING[conditioning], **fields))
    with torch.no_grad():                      # a moving roll-out (the head is zero-initialised)
        model.out_head.weight.normal_(0, 0.02)
    if vae_model is not None:
        model.load_vaegan_weights(vae_model)
    return model.to(device).eval()


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_call(fn, device, runs: int, max_seconds: float) -> dict:
    with torch.inference_mode():
        t0 = time.perf_counter()
        fn()                                   # warm-up
        _sync(device)
        warm = time.perf_counter() - t0
        times = []
        spent = 0.0
        for _ in range(max(1, runs)):
            t0 = time.perf_counter()
            fn()
            _sync(device)
            dt = time.perf_counter() - t0
            times.append(dt)
            spent += dt
            if spent > max_seconds:
                break
    sec = statistics.median(times)
    return {"hz": 1.0 / sec, "seconds": sec, "runs": len(times), "warmup_seconds": warm}


def memory_mb(model, obs, k: int, cond, device) -> float:
    g = torch.Generator(device=device).manual_seed(0)
    with torch.inference_mode():
        model.predict(obs, 15, k, conditioning=cond, generator=g)          # warm-up
    return peak_memory_mb(model, device, lambda: model.predict(obs, 15, k, conditioning=cond, generator=g),
                          input_bytes=obs.numel() * obs.element_size())


def conditioning_inputs(name: str, device, ego_frame: str = "none") -> dict:
    """The ``conditioning`` dict of one forecast: the location, plus for conditioned models the map
    raster of the observed and future frames (1, 20, 3, 128, 128), the poses (1, 20, 4, 4) of a
    straight drive at 10 m/s (the planned trajectory follows from them) and six 224 x 224 camera
    views of the 5 observed frames (1, 5, 6, 3, 224, 224). A LOPR forecasting in the last observed ego
    frame (``ego_frame``) gets the poses too."""
    gen = torch.Generator().manual_seed(1)
    cond = {"location": torch.eye(12)[[0]]}
    flags = CONDITIONING[name] or {"use_map": False, "use_trajectory": False, "use_cameras": False}
    if flags["use_map"]:
        cond["map"] = (torch.rand(1, 20, 3, 128, 128, generator=gen) > 0.7).float()
    if flags["use_trajectory"] or ego_frame != "none":
        pose = torch.eye(4).repeat(1, 20, 1, 1)
        pose[0, :, 0, 3] = torch.arange(20) * 1.0 - 4.0          # in the last observed (5th) frame
        cond["pose"] = pose
    if flags["use_cameras"]:
        cond["camera"] = torch.randint(0, 256, (1, 5, 6, 3, 224, 224), generator=gen, dtype=torch.uint8)
    return {k: v.to(device) for k, v in cond.items()}


def matmul_gflops(device, n: int = 2048, runs: int = 5) -> float:
    """Sustained fp32 rate (GFLOP/s) of an ``n x n`` by ``n x n`` product on ``device``."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    with torch.inference_mode():
        a @ b
        _sync(device)
        best = float("inf")
        for _ in range(runs):
            t0 = time.perf_counter()
            a @ b
            _sync(device)
            best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e9


def count_gflop(fn) -> float:
    """Floating-point work of one call of ``fn`` (GFLOP; multiply-add = 2)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def bench_device(device: torch.device, args, vae_cfg, vae_model, say) -> dict:
    variant = dict(ego_frame=args.ego_frame, decode=args.decode, change_threshold=args.threshold,
                   temperature=args.temperature)
    stoch = build(True, vae_cfg, vae_model, device, args.conditioning, args.lopr, **variant)
    det = build(False, vae_cfg, vae_model, device, args.conditioning, args.lopr, **variant)
    g = torch.Generator(device=device)
    obs = torch.rand(1, 5, 128, 128, generator=torch.Generator().manual_seed(0)).to(device)
    cond = conditioning_inputs(args.conditioning, device, args.ego_frame)
    with torch.inference_mode():
        z_obs = stoch.normalize(stoch.encode_observed(obs))
    k_many = args.samples
    res: dict = {"device": str(device), "parameters": stoch.parameter_counts(), "conditioning": args.conditioning,
                 "deterministic_parameters": det.parameter_counts()["predictor"]}
    if device.type == "cpu":
        res["threads"] = torch.get_num_threads()
    else:
        res["gpu"] = torch.cuda.get_device_name(device)

    def forecast(model, k, cache=True):
        def fn():
            model.kv_cache = cache
            g.manual_seed(0)
            model.predict(obs, 15, k, conditioning=cond, generator=g)
        return fn

    def latent(model, k, cache=True):
        zk = z_obs.repeat_interleave(k, 0)
        loc = cond["location"].repeat_interleave(k, 0)
        extra = {key: v for key, v in cond.items() if key != "location"} or None

        def fn():
            g.manual_seed(0)
            model.rollout(zk, 15, loc, generator=g, use_cache=cache, conditioning=extra, repeats=k)
        return fn

    def codec():
        with torch.inference_mode():
            z = stoch.encode_observed(obs)
            stoch.decode_latents(z[:, -1:].expand(1, 15, *z.shape[2:]).contiguous())

    cases = [
        ("deterministic", forecast(det, 1)),
        ("stochastic", forecast(stoch, 1)),
        ("stochastic_nocache", forecast(stoch, 1, cache=False)),
        (f"stochastic_{k_many}_samples", forecast(stoch, k_many)),
        ("deterministic_latent", latent(det, 1)),
        ("stochastic_latent", latent(stoch, 1)),
        ("stochastic_latent_nocache", latent(stoch, 1, cache=False)),
        (f"stochastic_{k_many}_samples_latent", latent(stoch, k_many)),
        (f"stochastic_{k_many}_samples_latent_nocache", latent(stoch, k_many, cache=False)),
    ]
    filled = None
    if args.fill:        # the ego-frame LOPR with the entering cells from an own-frame LOPR (SEEN::fill=FILL)
        from lopr_models.models.ego_fill import EgoFillConfig, EgoFilled

        own = build(True, vae_cfg, vae_model, device, args.conditioning, args.lopr)
        filled = EgoFilled(stoch, own, EgoFillConfig(motion=args.ego_frame)).eval()
        cases += [("filled_stochastic", forecast(filled, 1)),
                  (f"filled_stochastic_{k_many}_samples", forecast(filled, k_many))]
    for name, fn in cases:
        t = time_call(fn, device, args.runs, args.max_seconds)
        res[f"{name}_hz"] = t["hz"]
        res[f"{name}_runs"] = t["runs"]
        say(f"  {device.type}: {name:38s} {t['hz']:9.2f} Hz  ({t['seconds'] * 1000:8.1f} ms, {t['runs']} runs)")
    stoch.kv_cache = True
    res["codec_seconds"] = time_call(codec, device, args.runs, args.max_seconds)["seconds"]
    res["codec_gflop"] = count_gflop(codec)
    res["codec_gflops"] = res["codec_gflop"] / res["codec_seconds"]
    res["matmul_gflops"] = matmul_gflops(device)
    res["codec_bound_hz"] = res["matmul_gflops"] / res["codec_gflop"]
    res["cache_speedup"] = res["stochastic_latent_hz"] / res["stochastic_latent_nocache_hz"]
    res[f"cache_speedup_{k_many}_samples"] = (res[f"stochastic_{k_many}_samples_latent_hz"]
                                              / res[f"stochastic_{k_many}_samples_latent_nocache_hz"])
    res["cache_speedup_end_to_end"] = res["stochastic_hz"] / res["stochastic_nocache_hz"]
    res["peak_memory_mb"] = memory_mb(stoch, obs, 1, cond, device)
    res[f"peak_memory_{k_many}_samples_mb"] = memory_mb(stoch, obs, k_many, cond, device)
    if filled is not None:
        res["filled_peak_memory_mb"] = memory_mb(filled, obs, 1, cond, device)
        res[f"filled_peak_memory_{k_many}_samples_mb"] = memory_mb(filled, obs, k_many, cond, device)
        say(f"  {device.type}: filled (ego-frame + own-frame LOPR): peak memory {res['filled_peak_memory_mb']:.1f} MiB "
            f"(K=1), {res[f'filled_peak_memory_{k_many}_samples_mb']:.1f} MiB (K={k_many})")
    say(f"  {device.type}: VAE-GAN share (encode 5 + decode 15): {res['codec_seconds'] * 1000:.1f} ms; cache speed-up "
        f"{res['cache_speedup']:.2f}x (latent roll-out, K=1), {res[f'cache_speedup_{k_many}_samples']:.2f}x (K={k_many}), "
        f"{res['cache_speedup_end_to_end']:.2f}x end to end; peak memory {res['peak_memory_mb']:.1f} MiB (K=1), "
        f"{res[f'peak_memory_{k_many}_samples_mb']:.1f} MiB (K={k_many})")
    say(f"  {device.type}: VAE-GAN share = {res['codec_gflop']:.1f} GFLOP, run at {res['codec_gflops']:.1f} GFLOP/s; "
        f"a 2048^2 matrix product runs at {res['matmul_gflops']:.1f} GFLOP/s, so no forecast with this VAE-GAN "
        f"can exceed {res['codec_bound_hz']:.2f} Hz here")
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_device_args(ap)
    ap.add_argument("--vaegan", default="paper", help="paper | tiny | a VAE-GAN checkpoint directory")
    ap.add_argument("--lopr", default="paper", choices=("paper", "tiny"),
                    help="the transformer's size: paper (default) or the lopr_tiny variant (smoke runs)")
    ap.add_argument("--runs", type=int, default=5, help="timed runs per case (after one warm-up)")
    ap.add_argument("--samples", type=int, default=10, help="K of the many-sample cases (default 10)")
    ap.add_argument("--max-seconds", type=float, default=30.0, help="stop a case's runs after this much time")
    ap.add_argument("--conditioning", default="none", choices=sorted(CONDITIONING),
                    help="none | map_traj | all (maps, planned trajectory and six cameras; paper-size encoders)")
    ap.add_argument("--ego-frame", default="none", choices=("none", "constant_velocity", "planned"),
                    help="LOPRConfig.ego_frame: forecast in the last observed ego frame (issue 22)")
    ap.add_argument("--decode", default="full", choices=("full", "residual"),
                    help="LOPRConfig.decode: residual adds the decoded change to the last observed frame (needs --ego-frame)")
    ap.add_argument("--threshold", type=float, default=0.0,
                    help="LOPRConfig.change_threshold: with --decode residual, changes under it are dropped")
    ap.add_argument("--temperature", type=float, default=1.0,
                    help="LOPRConfig.sample_temperature of the stochastic model (the prior's spread at prediction time)")
    ap.add_argument("--fill", action="store_true",
                    help="also time the ego-frame LOPR with the entering cells filled by an own-frame LOPR (needs --ego-frame)")
    args = ap.parse_args(argv)
    if (args.decode != "full" or args.fill) and args.ego_frame == "none":
        ap.error("--decode residual and --fill complete a forecast made in the last observed ego frame: give --ego-frame")
    if args.threshold and args.decode != "residual":
        ap.error("--threshold drops small decoded changes: give --decode residual")
    say = reporter(args.json)
    torch.set_num_threads(args.threads)
    vae_cfg, vae_model = vaegan_config(args.vaegan)
    devices = chosen_devices(args.device)
    say(f"LOPR forecast benchmark: 5 observed -> 15 predicted frames, batch 1, VAE-GAN {args.vaegan}, "
        f"conditioning {args.conditioning}; "
        f"torch {torch.__version__}, CPU {cpu_name()} ({args.threads} threads)")
    results = {}
    for dev in devices:
        results[dev.type] = bench_device(dev, args, vae_cfg, vae_model, say)
    primary = results.get("cuda") or results["cpu"]
    k = args.samples
    keys = ["deterministic_hz", "stochastic_hz", "stochastic_nocache_hz", "cache_speedup", f"stochastic_{k}_samples_hz",
            "peak_memory_mb", f"peak_memory_{k}_samples_mb", "deterministic_latent_hz", "stochastic_latent_hz",
            "stochastic_latent_nocache_hz", f"stochastic_{k}_samples_latent_hz", f"cache_speedup_{k}_samples",
            "cache_speedup_end_to_end", "codec_seconds", "codec_gflop", "codec_gflops", "matmul_gflops",
            "codec_bound_hz"]
    if args.fill:
        keys += ["filled_stochastic_hz", f"filled_stochastic_{k}_samples_hz", "filled_peak_memory_mb",
                 f"filled_peak_memory_{k}_samples_mb"]
    cpu = results["cpu"] if "cpu" in results else None
    goals = {}
    if cpu is not None:
        goals["cpu_cache_speedup_ge_3"] = cpu["cache_speedup"] >= 3
        goals["cpu_stochastic_ge_5hz"] = cpu["stochastic_hz"] >= 5
        goals["cpu_stochastic_latent_ge_5hz"] = cpu["stochastic_latent_hz"] >= 5
    if "cuda" in results:
        goals["cuda_stochastic_ge_100hz"] = results["cuda"]["stochastic_hz"] >= 100
    out = {"device": primary["device"], **{k: primary[k] for k in keys},
           **{k: getattr(args, k) for k in ("vaegan", "conditioning", "ego_frame", "decode", "threshold", "temperature",
                                             "fill", "threads")},
           "cpu": cpu_name(), "torch": torch.__version__,
           "parameters": primary["parameters"], "goals": goals, "results": results,
           "timed": "model.predict(observed (1, 5, 128, 128), horizon=15, num_samples=K) inside inference_mode: "
                    "VAE-GAN encode of 5 frames + latent roll-out + VAE-GAN decode of 15 * K frames; "
                    "*_latent_hz: model.rollout on latents only; Hz = 1 / median wall time"}
    return finish(out, args.json, say)


if __name__ == "__main__":
    main()
