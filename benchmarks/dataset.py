"""Throughput of lopr_models.data.OGMSequenceDataset through a DataLoader, against a tiny model's step.

    python benchmarks/dataset.py [--store PATH] [--workers 2] [--batch-size 8] [--batches 40]
                                 [--camera-codec jpeg|zstd|...] [--json]

Without ``--store`` it generates a synthetic nuScenes dataroot (2 scenes x 10 s at 20 Hz, cameras at
12 Hz) and builds it into a store in a temporary folder (about 1-2 minutes). Windows are 5 + 15
frames at 10 Hz (stride 2), shuffled, batch 8, ``num_workers=2``. Three configurations: OGM only;
OGM + the six cameras of each observed frame; everything (OGM, cameras, maps, trajectory, location)
with all 16 augmentations. The first batch (worker start-up) is not timed. ``--camera-codec`` builds
the synthetic store with another camera codec (the output's ``camera_codec`` names the store's).

In the same run it times one training step (forward, BCE loss, backward, Adam) of a tiny
three-layer conv predictor (5 observed frames in, 15 future frames out, 32 channels) at batch 8 on
the CPU, so the loader's rate can be read against what a small model consumes.
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch import nn


from _common import cpu_name  # noqa: E402  (benchmarks/ is on sys.path when a script runs)

def build_synthetic(root: Path, seconds: float, camera_codec: str | None = None) -> tuple[Path, float]:
    from ogmkit.build import BuildConfig, build_store
    from ogmkit.sources.base import SourceSpec
    from ogmkit.synth.write_nuscenes import SynthConfig, generate

    t0 = time.perf_counter()
    generate(root / "nuscenes", SynthConfig(n_scenes=2, seconds=seconds))
    out = root / "data.zarr"
    cfg = BuildConfig() if camera_codec is None else BuildConfig(camera_codec=camera_codec)
    reports = build_store(SourceSpec("nuscenes", str(root / "nuscenes"), "v1.0-synth"), out, cfg)
    bad = [r for r in reports if r.status == "failed"]
    if bad:
        raise SystemExit(f"build failed: {bad}")
    return out, time.perf_counter() - t0


def _camera_codec(store: Path) -> str:
    """How the store's first scene keeps its camera images (``zstd``: raw pixels)."""
    for meta in sorted(Path(store).glob("scenes/*/camera/zarr.json")):
        first = json.loads(meta.read_text())["codecs"][0]
        if first["name"] == "ogmkit.image":
            return f"{first['configuration']['format']} q{first['configuration']['quality']}"
        return "zstd (raw pixels)"
    return "no cameras"


def loader_rate(store: Path, batches: int, batch_size: int, workers: int, **kw) -> dict:
    from lopr_models.data import OGMSequenceDataset

    ds = OGMSequenceDataset(store, rate_hz=10.0, **kw)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=workers,
                                         drop_last=True, generator=torch.Generator().manual_seed(0))
    n = 0
    t0 = None
    nbytes = 0
    while n < batches:
        for b in loader:
            if t0 is None:         # first batch: worker start-up, not timed
                t0 = time.perf_counter()
                continue
            nbytes += sum(v.numel() * v.element_size() for v in b.values() if isinstance(v, torch.Tensor))
            n += 1
            if n >= batches:
                break
    dt = time.perf_counter() - t0
    return dict(samples_per_s=n * batch_size / dt, batches=n, windows=len(ds), mb_per_s=nbytes / dt / 2**20)


class TinyConv(nn.Module):
    def __init__(self, t_in: int = 5, t_out: int = 15, ch: int = 32):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(t_in, ch, 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(ch, ch, 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(ch, t_out, 3, padding=1))

    def forward(self, x):
        return self.net(x)


def step_time(batch_size: int, size: int = 128, steps: int = 10, warmup: int = 3) -> dict:
    model = TinyConv()
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    loss_fn = nn.BCEWithLogitsLoss()
    g = torch.Generator().manual_seed(0)
    x = torch.rand(batch_size, 5, size, size, generator=g)
    y = torch.rand(batch_size, 15, size, size, generator=g)
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(model(x), y)
        loss.backward()
        opt.step()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    s = statistics.median(times)
    return dict(step_s=s, samples_per_s=batch_size / s, parameters=sum(p.numel() for p in model.parameters()))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", type=Path, help="an existing store (default: build a synthetic one)")
    p.add_argument("--seconds", type=float, default=10.0, help="length of the synthetic scenes")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--batches", type=int, default=40, help="timed batches per configuration")
    p.add_argument("--camera-codec", help="how the synthetic store keeps its images (default: the build's)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)

    tmp = None
    build_s = None
    store = a.store
    if store is None:
        tmp = tempfile.TemporaryDirectory(prefix="lopr-bench-")
        store, build_s = build_synthetic(Path(tmp.name), a.seconds, a.camera_codec)
    try:
        codec = _camera_codec(store)
        configs = {
            "ogm": dict(),
            "cameras": dict(cameras=True),
            "all": dict(cameras=True, maps=True, trajectory=True, location=True, augment=True, seed=0),
        }
        rates = {k: loader_rate(store, a.batches, a.batch_size, a.workers, **kw) for k, kw in configs.items()}
        step = step_time(a.batch_size)
    finally:
        if tmp is not None:
            tmp.cleanup()
    res = dict(
        benchmark="dataset", date=time.strftime("%Y-%m-%d"), cpu=cpu_name(), torch_threads=torch.get_num_threads(),
        store=str(a.store) if a.store else f"synthetic 2 scenes x {a.seconds:g} s (built in {build_s:.0f} s)",
        camera_codec=codec,
        workers=a.workers, batch_size=a.batch_size, window="5 + 15 frames at 10 Hz",
        samples_per_s=rates["ogm"]["samples_per_s"], samples_per_s_cameras=rates["cameras"]["samples_per_s"],
        samples_per_s_all=rates["all"]["samples_per_s"], detail=rates,
        tiny_model_step_s=step["step_s"], tiny_model_samples_per_s=step["samples_per_s"],
        tiny_model_parameters=step["parameters"],
    )
    res["loader_over_model"] = {k: v["samples_per_s"] / step["samples_per_s"] for k, v in rates.items()}
    if a.json:
        print(json.dumps(res, indent=2))
        return res
    print(f"{res['cpu']}; torch threads {res['torch_threads']}; store: {res['store']}")
    print(f"DataLoader, num_workers={a.workers}, batch {a.batch_size}, {res['window']}:")
    for k, v in rates.items():
        print(f"  {k:8s} {v['samples_per_s']:8.1f} samples/s  ({v['mb_per_s']:.0f} MB/s of tensors, "
              f"{v['windows']} windows)")
    print(f"tiny conv predictor ({step['parameters']} parameters), one training step at batch {a.batch_size}: "
          f"{step['step_s'] * 1e3:.0f} ms = {step['samples_per_s']:.1f} samples/s")
    for k, r in res["loader_over_model"].items():
        print(f"  loader / model ({k}): {r:.1f}x")
    return res


if __name__ == "__main__":
    main()
