"""Training throughput of the engine: the VAE-GAN (tiny and paper size) and LOPR (paper size), each with
0 and 2 DataLoader workers, and the tiny VAE-GAN in a 2-process DDP run (torchrun, gloo on CPU).

    python benchmarks/train.py [--store PATH] [--device cpu|cuda] [--steps N] [--cases ...] [--json]

Every case is a real ``train_vaegan`` / ``train_lopr`` run in a temporary run directory (the engine,
its DataLoader, its logging); the figures come from the run's ``log.csv``, whose every row holds the
step's wall time (``sec``, data included) and the time spent waiting for the batch (``data_s``). The
first ``--warmup`` steps (worker start-up, first-touch allocations) are left out. Per case:

* ``samples_per_s``: global batch / median step time;
* ``data_wait_fraction``: sum of ``data_s`` / sum of ``sec`` over the timed steps (0: the model never
  waits for data);
* ``sec_per_step``: the median step time.

* ``train_gflop_per_sample``: floating-point work of one training step (forward and backward of every
  phase but the VAE-GAN's lazy R1, multiply-add = 2 FLOPs, ``torch.utils.flop_counter.FlopCounterMode``) per sample: with a
  device's sustained rate it bounds the GPU's step time (docs/training.md projects an epoch from it);
* ``fetch_samples_per_s``: the family's batch fetcher alone in one process (what one DataLoader
  worker delivers), so the workers a GPU needs follow from its step rate.

The DDP case reports ``ddp_ranks``, ``ddp_samples_per_s`` (global batch / rank 0's median step time)
and the one-process figure of the same configuration at the same global batch.

Without ``--store`` a synthetic nuScenes store is generated (2 scenes x 6 s at 20 Hz, OGM only,
about a minute). The paper-size LOPR trains on latents of a randomly initialised paper-size VAE-GAN
(throughput does not depend on the weights). Each process uses ``--threads`` torch threads (1 by
default: the DataLoader workers need the other core on this 2-core machine).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from _common import cpu_name  # noqa: E402  (benchmarks/ is on sys.path when a script runs)

CASES = ("vaegan_tiny", "vaegan_paper", "lopr_paper", "ddp")
VAEGAN_TINY = REPO / "configs" / "vaegan_tiny.json"
VAEGAN_PAPER = REPO / "configs" / "vaegan_paper.json"
LOPR_PAPER = REPO / "configs" / "lopr_paper.json"


def build_store(root: Path, seconds: float) -> Path:
    from ogmkit.build import BuildConfig, build_store as build
    from ogmkit.sources.base import SourceSpec
    from ogmkit.synth.write_nuscenes import SynthConfig, generate

    generate(root / "nuscenes", SynthConfig(n_scenes=2, seconds=seconds, cameras=False))
    out = root / "data.zarr"
    build(SourceSpec("nuscenes", str(root / "nuscenes"), "v1.0-synth"), out, BuildConfig(cameras=False, maps=False))
    return out


def _config(src: Path, dest: Path, **train) -> Path:
    cfg = json.loads(src.read_text())
    cfg.setdefault("loss", {})
    if "perceptual" in cfg["loss"] or "variant" in cfg:
        cfg["loss"]["perceptual"] = "feature_matching"      # no LPIPS weights here
    cfg["train"] = {**cfg.get("train", {}), "image_every": 0, "log_every": 1, "keep_checkpoints": 1, **train}
    dest.write_text(json.dumps(cfg))
    return dest


def figures(run: Path, batch: int, warmup: int) -> dict:
    import csv

    rows = list(csv.DictReader(open(run / "log.csv")))[warmup:]
    if not rows:
        raise SystemExit(f"{run}: no timed steps (raise --steps above --warmup)")
    sec = [float(r["sec"]) for r in rows]
    wait = [float(r["data_s"]) for r in rows]
    med = statistics.median(sec)
    return {"samples_per_s": batch / med, "sec_per_step": med, "data_wait_fraction": sum(wait) / sum(sec),
            "timed_steps": len(rows), "batch_size": batch}


def work_and_fetch(task, batch: int, device: str, batches: int = 8) -> dict:
    """FLOPs of one training step per sample, and the fetcher's rate in this process."""
    from torch.utils.flop_counter import FlopCounterMode

    from lopr_models.data.samplers import StepBatchSampler
    from lopr_models.training import Trainer

    sampler = StepBatchSampler(len(task), task.epoch_order, batch, total_steps=batches + 1, seed=task.config.seed)
    items = list(sampler)
    t0 = time.perf_counter()
    fetched = [task.fetch(it) for it in items[1:]]      # the first fetch (cold caches) is not timed
    rate = batch * len(fetched) / (time.perf_counter() - t0)
    trainer = Trainer(None, device).attach(task)
    x = task.to_device(fetched[0], 0, 0, sampler.positions(0, 0))
    # Step 1: not a lazy-R1 step of the VAE-GAN (FlopCounterMode cannot follow R1's autograd.grad; R1
    # runs every r1_every-th step, so the figure slightly under-counts the VAE-GAN's average step).
    with FlopCounterMode(display=False) as fc:
        trainer.step_batch(x, 1)
    return {"train_gflop_per_sample": fc.get_total_flops() / 1e9 / batch, "fetch_samples_per_s": rate}


def vaegan_work(store: Path, config: Path, batch: int, device: str) -> dict:
    import dataclasses

    import torch

    from lopr_models import create_model
    from lopr_models.data.frames import FrameDataset
    from lopr_models.training import VAEGANTask, load_vaegan_config

    m, t = load_vaegan_config(config)
    m = dataclasses.replace(m, loss=dataclasses.replace(m.loss, perceptual="feature_matching"))
    torch.manual_seed(0)
    task = VAEGANTask(create_model("vaegan", config=m, device=device), dataclasses.replace(t, batch_size=batch),
                      FrameDataset(store, cache_chunks=2 * t.group_chunks))
    return work_and_fetch(task, batch, device)


def lopr_work(store: Path, latents: Path, vaegan: Path, batch: int, device: str) -> dict:
    import dataclasses

    import torch

    from lopr_models import create_model, load_checkpoint
    from lopr_models.data.latents import LatentWindowDataset
    from lopr_models.models.lopr import LOPRConfig
    from lopr_models.training import LOPRTask, load_lopr_config

    fields, loss, train = load_lopr_config(LOPR_PAPER)
    vae = load_checkpoint(vaegan)
    torch.manual_seed(0)
    model = create_model("lopr", config=LOPRConfig(**fields, vaegan=vae.config), device=device)
    ds = LatentWindowDataset(latents, store, augment=train.augment, seed=0)
    return work_and_fetch(LOPRTask(model, dataclasses.replace(train, batch_size=batch), loss, ds), batch, device)


def vaegan_case(store: Path, work: Path, config: Path, workers: int, steps: int, batch: int, device: str,
                warmup: int) -> dict:
    from lopr_models.training import train_vaegan

    cfg = _config(config, work / f"{config.stem}_{workers}.json", batch_size=batch, steps=steps,
                  checkpoint_every=10 ** 9, num_workers=workers)
    s = train_vaegan(store, work / f"{config.stem}_{workers}", cfg, device=device, progress=False, log=lambda m: None)
    return figures(Path(s["run_dir"]), batch, warmup)


def lopr_case(store: Path, latents: Path, vaegan: Path, work: Path, workers: int, steps: int, batch: int,
              device: str, warmup: int) -> dict:
    from lopr_models.training import train_lopr

    cfg = _config(LOPR_PAPER, work / f"lopr_{workers}.json", batch_size=batch, steps=steps, warmup_steps=1,
                  checkpoint_every=10 ** 9, num_workers=workers)
    s = train_lopr(store, latents, vaegan, work / f"lopr_{workers}", cfg, device=device, progress=False,
                   log=lambda m: None)
    return figures(Path(s["run_dir"]), batch, warmup)


def paper_latents(store: Path, work: Path) -> tuple[Path, Path]:
    import torch

    from lopr_models import create_model, save_checkpoint
    from lopr_models.encode import encode_store
    from lopr_models.training import load_vaegan_config

    m, _ = load_vaegan_config(VAEGAN_PAPER)
    import dataclasses
    m = dataclasses.replace(m, loss=dataclasses.replace(m.loss, perceptual="feature_matching"))
    torch.manual_seed(0)
    ck = save_checkpoint(create_model("vaegan", config=m), work / "vaegan_paper_init")
    lat = work / "latents_paper.zarr"
    encode_store(ck, store, lat, dtype="float16", batch_size=16)
    return lat, ck


def ddp_case(store: Path, work: Path, steps: int, batch: int, warmup: int, threads: int) -> dict:
    cfg = _config(VAEGAN_TINY, work / "ddp.json", batch_size=batch, steps=steps, checkpoint_every=10 ** 9,
                  num_workers=0)
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": str(threads)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m",
           "lopr_models.cli", "train", "vaegan", "--data", str(store), "--config", str(cfg), "--out",
           str(work / "ddp"), "--device", "cpu", "--quiet"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(r.stdout + r.stderr)
    f = figures(work / "ddp", batch, warmup)
    return {"ddp_ranks": 2, "ddp_samples_per_s": f["samples_per_s"], "ddp_sec_per_step": f["sec_per_step"],
            "ddp_data_wait_fraction": f["data_wait_fraction"], "batch_size": batch}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--store", type=Path)
    p.add_argument("--device", default="cpu")
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    p.add_argument("--steps", type=int, default=12, help="steps of the tiny cases (paper size: a third)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    out: dict = {"device": a.device, "cpu": cpu_name(), "threads": a.threads, "torch": torch.__version__}
    if a.device.startswith("cuda") and torch.cuda.is_available():
        out["gpu"] = torch.cuda.get_device_name(0)
    paper_steps = max(a.warmup + 2, a.steps // 3)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        store = a.store or build_store(work, 6.0)
        out["store_s"] = round(time.perf_counter() - t0, 1)
        out["cases"] = {}
        for case in a.cases:
            for workers in ((0, 2) if case != "ddp" else (None,)):
                name = case if workers is None else f"{case}_workers{workers}"
                t0 = time.perf_counter()
                if case == "vaegan_tiny":
                    res = vaegan_case(store, work, VAEGAN_TINY, workers, a.steps, 8, a.device, a.warmup)
                    if workers == 0:
                        res.update(vaegan_work(store, VAEGAN_TINY, 8, a.device))
                elif case == "vaegan_paper":
                    res = vaegan_case(store, work, VAEGAN_PAPER, workers, paper_steps, 8, a.device, a.warmup)
                    if workers == 0:
                        res.update(vaegan_work(store, VAEGAN_PAPER, 8, a.device))
                elif case == "lopr_paper":
                    if "lopr_latents" not in out:
                        lat, ck = paper_latents(store, work)
                        out["lopr_latents"] = str(lat)
                    res = lopr_case(store, lat, ck, work, workers, paper_steps * 2, 16, a.device, a.warmup)
                    if workers == 0:
                        res.update(lopr_work(store, lat, ck, 16, a.device))
                else:
                    res = ddp_case(store, work, a.steps, 8, a.warmup, a.threads)
                    res["one_process_samples_per_s"] = out["cases"].get("vaegan_tiny_workers0", {}).get("samples_per_s")
                res["wall_s"] = round(time.perf_counter() - t0, 1)
                out["cases"][name] = res
                if not a.json:
                    print(f"{name}: " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                                                  for k, v in res.items()), flush=True)
        out.pop("lopr_latents", None)
    if a.json:
        print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
