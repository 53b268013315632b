"""The stage kinds of a recipe: each runs in the process that executes it and returns its output
(JSON-serialisable), which ``OUT/<stage>/stage.json`` keeps."""
from __future__ import annotations

import copy
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

from .spec import DONE, RecipeError

__all__ = ["run_stage"]


def _scenes(spec: Any) -> list[str] | None:
    if spec is None or isinstance(spec, list):
        return spec
    if isinstance(spec, dict) and "synthetic_range" in spec:
        a, b = spec["synthetic_range"]
        return [f"synth-{i:04d}" for i in range(int(a), int(b))]
    raise RecipeError(f"scenes must be a list of names or {{'synthetic_range': [a, b]}}, got {spec!r}")



def _synthetic_store(st: dict, out: Path) -> str:
    from ogmkit.build import BuildConfig, LocalExecutor, build_store
    from ogmkit.sources.base import SourceSpec
    from ogmkit.synth.write_nuscenes import SynthConfig, generate

    store, root = out / "data.zarr", out / "nuscenes"
    workers = int(st.get("workers", 1))
    if not (root / "v1.0-synth").exists():
        generate(root, SynthConfig(**st.get("synth", {})), workers=workers, overwrite=True)
    build = dict(st.get("build", {}))
    if "grid_shape" in build:
        build["grid_shape"] = tuple(build["grid_shape"])
    reports = build_store(SourceSpec("nuscenes", str(root), "v1.0-synth"), store, BuildConfig(**build),
                          executor=LocalExecutor(workers))
    failed = [r.name for r in reports if r.status == "failed"]
    if failed:
        raise RuntimeError(f"the store build failed for scenes {failed}")
    return str(store)


def _train_vaegan(st: dict, out: Path) -> str:
    from ..training import train_vaegan

    (out / "config.json").write_text(json.dumps(st["config"], indent=2))
    train_vaegan(st["data"], out / "run", out / "config.json", device=st.get("device", "cpu"), split=st.get("split"),
                 scenes=_scenes(st.get("scenes")), steps=st.get("steps"), progress=False,
                 log=lambda m: _log(out, m))
    return str(out / "run")


def _train_lopr(st: dict, out: Path) -> str:
    from ..training import train_lopr

    cfg = copy.deepcopy(st["config"])
    cfg["model"] = {**cfg.get("model", {}), **st.get("model", {})}
    (out / "config.json").write_text(json.dumps(cfg, indent=2))
    train_lopr(st["data"], st.get("latents"), st.get("vaegan"), out / "run", out / "config.json",
               device=st.get("device", "cpu"), split=st.get("split"), scenes=_scenes(st.get("scenes")),
               steps=st.get("steps"), progress=False, log=lambda m: _log(out, m))
    return str(out / "run")


def _train_baseline(st: dict, out: Path) -> str:
    """A frame-space baseline through ``lopr train baseline``; the output is the run directory (a
    model spec for ``evaluate``). ``train_summary.json`` beside it keeps the figures a results table
    quotes (steps, parameters, seconds)."""
    from ..training.baselines import train_baseline

    (out / "config.json").write_text(json.dumps(st["config"], indent=2))
    r = train_baseline(None, st["data"], out / "run", out / "config.json", device=st.get("device", "cpu"),
                       split=st.get("split"), scenes=_scenes(st.get("scenes")), steps=st.get("steps"),
                       progress=False, log=lambda m: _log(out, m))
    keep = ("model", "step", "parameters", "seconds", "sec_per_step", "world_size")
    (out / "train_summary.json").write_text(json.dumps({k: r[k] for k in keep}, indent=2) + "\n")
    return str(out / "run")


def _train_diffusion(st: dict, out: Path) -> str:
    """The diffusion batch decoder through ``lopr train diffusion`` against the frozen VAE-GAN
    ``st["vaegan"]``; the output is the run directory (``SPEC::diffusion=@stage`` in an evaluation)."""
    from ..training.diffusion import train_diffusion

    (out / "config.json").write_text(json.dumps(st["config"], indent=2))
    r = train_diffusion(st["vaegan"], st["data"], out / "run", out / "config.json", device=st.get("device", "cpu"),
                        split=st.get("split"), scenes=_scenes(st.get("scenes")), steps=st.get("steps"),
                        progress=False, log=lambda m: _log(out, m))
    keep = ("model", "step", "parameters", "seconds", "sec_per_step", "world_size", "vaegan")
    (out / "train_summary.json").write_text(json.dumps({k: r[k] for k in keep}, indent=2) + "\n")
    return str(out / "run")


def _encode(st: dict, out: Path) -> str:
    from ..encode import encode_store

    encode_store(st["model"], st["data"], out / "latents.zarr", dtype=st.get("dtype", "float32"),
                 scenes=_scenes(st.get("scenes")), device=st.get("device", "cpu"))
    return str(out / "latents.zarr")


def _reconstruction(st: dict, out: Path) -> dict:
    from ..evaluation.reconstruction import reconstruction_is

    r = reconstruction_is(st["model"], st["data"], scenes=_scenes(st.get("scenes")), max_frames=st.get("max_frames"))
    return {k: r[k] for k in ("is_recon", "is_recon_sem", "is_fixed_frame", "is_fixed_frame_sem", "n_frames", "scenes")}


def _evaluate(st: dict, out: Path) -> dict:
    from ..evaluation import evaluate, paired_difference, write_results

    horizons = tuple(int(h) for h in st.get("horizons", (15, 30)))
    labels = list(st["models"])
    split = None if st.get("split") == "all" else st.get("split")        # "all", as in lopr eval --split all
    res = evaluate(st["data"], split, [(k, st["models"][k]) for k in labels], horizons=horizons,
                   samples=int(st.get("samples", 10)), max_sequences=st.get("max_sequences"),
                   batch_size=int(st.get("batch_size", 4)), speed_runs=int(st.get("speed_runs", 3)),
                   gifs=int(st.get("gifs", 0)), out=out, device=st.get("device", "cpu"),
                   observed=int(st.get("observed", 5)), rate_hz=float(st.get("rate_hz", 10.0)))
    write_results(res, out, horizons, meta={"store": st["data"], "split": st.get("split") or "all",
                                            "samples": st.get("samples", 10), "recipe_stage": out.name})
    by = dict(zip(labels, res))
    paired = []
    for a, b in st.get("paired", []):
        for h in horizons:
            if by[a].horizons[h].n_sequences:
                paired.append({"a": a, "b": b, "horizon": h, **paired_difference(by[a].horizons[h], by[b].horizons[h])})
    (out / "paired.json").write_text(json.dumps(paired, indent=2) + "\n")
    return {"results": str(out / "results.md"), "paired": paired,
            "table": {lab: {str(h): {"is_mean": r.horizons[h].is_mean, "is_sem": r.horizons[h].is_sem,
                                     "n": r.horizons[h].n_sequences} for h in horizons}
                      for lab, r in by.items()}}


def _benchmark(st: dict, out: Path) -> dict:
    import subprocess
    import sys

    script = Path(st["_repo"]) / st["script"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([st["_repo"], os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, str(script), "--json", *[str(a) for a in st.get("args", [])]],
                       capture_output=True, text=True, env=env, cwd=st["_repo"])
    (out / "stdout.txt").write_text(r.stdout + r.stderr)
    if r.returncode:
        raise RuntimeError(f"{script} failed (exit {r.returncode}); see {out / 'stdout.txt'}")
    return json.loads(r.stdout)


_KINDS: dict[str, Callable[[dict, Path], Any]] = {
    "synthetic_store": _synthetic_store, "train_vaegan": _train_vaegan, "train_lopr": _train_lopr,
    "train_baseline": _train_baseline, "train_diffusion": _train_diffusion, "encode": _encode, "reconstruction": _reconstruction, "evaluate": _evaluate, "benchmark": _benchmark}


def _log(out: Path, message: str) -> None:
    with open(out / "log.txt", "a") as fh:
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")


def run_stage(kind: str, st: dict, out: str, threads: int) -> dict:
    """One stage in this process (a pool worker): its output and wall time, also left in ``stage.json``."""
    import torch

    torch.set_num_threads(max(1, threads))
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    # An interrupted stage resumes from its own checkpoints; its earlier attempts' time is not known,
    # so the report says how many attempts the measured time is the last of.
    with open(d / "attempts.log", "a") as fh:
        fh.write(time.strftime("%Y-%m-%dT%H:%M:%S") + " started\n")
    attempts = len((d / "attempts.log").read_text().splitlines())
    t0 = time.perf_counter()
    result = _KINDS[kind](st, d)
    done = {"kind": kind, "output": result, "seconds": round(time.perf_counter() - t0, 1), "threads": threads,
            "attempts": attempts, "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    tmp = d / f".{DONE}.partial"
    tmp.write_text(json.dumps(done, indent=2) + "\n")
    os.replace(tmp, d / DONE)
    return done


