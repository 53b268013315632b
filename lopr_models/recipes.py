"""Recipes: the JSON files (``recipes/``) every documented result comes from, and their runner.

    lopr recipe run recipes/lopr_vs_fixed_frame.json --out runs/lopr_recipe --jobs 2
    lopr recipe run recipes/lopr_vs_fixed_frame.json --out /tmp/smoke --size tiny       # what the tests run

A recipe is a JSON object::

    {"name": "...", "about": "...", "documents": ["docs/lopr.md#the-synthetic-recipe"],
     "stages": {"store": {"kind": "synthetic_store", ...}, "vaegan": {"kind": "train_vaegan", ...}, ...},
     "report": {"title": "...", "evaluations": ["eval"]},
     "sizes": {"tiny": {"stages": {"vaegan": {"config": {"train": {"steps": 2}}}}}}}

Stages run in the order they are listed, as soon as the stages they name are done; ``--jobs N`` runs up
to N ready stages at a time in separate processes (one torch thread each by default). A string
``"@name"`` anywhere in a stage is replaced by stage ``name``'s output: a store, a run directory, a
latent store (``"@name/sub/path"``: a path inside it, e.g. one checkpoint of a run). Each stage writes into ``OUT/<name>/`` and leaves ``OUT/<name>/stage.json`` when done; a
rerun skips finished stages and resumes unfinished training runs, so a recipe is resumable. ``sizes``
holds overrides merged into the recipe (``--size tiny``: seconds instead of hours).

Stage kinds (fields beyond ``kind``):

* ``synthetic_store``: ``synth`` (:class:`ogmkit.synth.write_nuscenes.SynthConfig` fields), ``build``
  (:class:`ogmkit.build.BuildConfig` fields), ``workers``; output: the store;
* ``recipe_stage``: ``recipe`` (a recipe name in the same folder), ``stage``: that recipe's stage run
  here (with its own dependencies), or taken from a finished run given with ``--from NAME=DIR``;
* ``train_vaegan``: ``data``, ``config`` (the config-file object), ``split``, ``scenes`` (names, or
  ``{"synthetic_range": [a, b]}``), ``steps``; output: the run directory;
* ``train_lopr``: ``data``, ``latents``, ``vaegan``, ``config``, ``model`` (merged into the config's
  model section), ``split``, ``scenes``, ``steps``; output: the run directory;
* ``encode``: ``model``, ``data``, ``dtype``; output: the latent store;
* ``reconstruction``: ``model``, ``data``, ``scenes``, ``max_frames``; output: the IS_recon figures;
* ``evaluate``: ``data``, ``split``, ``models`` (label -> model name), ``horizons``, ``samples``,
  ``max_sequences``, ``batch_size``, ``speed_runs``, ``gifs``, ``paired`` ([[a, b], ...]: a minus b,
  window by window); output: the results table (``results.md`` / ``.csv`` / ``.json``, ``paired.json``);
* ``benchmark``: ``script`` (a file of ``benchmarks/``, relative to the repository that holds the
  recipe folder), ``args``: runs ``python SCRIPT --json ARGS``; output: its JSON (speed figures are
  the machine's: the report records the CPU and the time).

The run ends with ``OUT/results.md`` and ``OUT/results.csv`` (every evaluation's table and paired
differences, the reconstruction figures, each stage's time); ``--publish DIR`` copies them (and
``summary.json``) to ``DIR``, e.g. ``docs/results/<name>/``.
"""
from __future__ import annotations

import copy
import json
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, Callable, Mapping

__all__ = ["load_recipe", "run_recipe", "RecipeError", "STAGE_KINDS"]

STAGE_KINDS = ("synthetic_store", "recipe_stage", "train_vaegan", "train_lopr", "encode", "reconstruction", "evaluate",
               "benchmark")
DONE = "stage.json"


class RecipeError(ValueError):
    """A recipe file that cannot be run as written (the message names the file and the field)."""


def _merge(base: Any, over: Any) -> Any:
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = _merge(base.get(k), v) if k in base else copy.deepcopy(v)
        return out
    return copy.deepcopy(over)


def load_recipe(path: str | os.PathLike, size: str = "full") -> dict:
    """The recipe at ``path`` with the overrides of ``size`` merged in (``full``: none), checked."""
    from .jsonfile import read_json

    p = Path(path)
    try:
        data = read_json(p, "recipe", RecipeError)
    except FileNotFoundError as e:
        raise RecipeError(str(e)) from None
    if not isinstance(data, dict) or not isinstance(data.get("stages"), dict) or not data["stages"]:
        raise RecipeError(f"{p}: a recipe is a JSON object with a non-empty 'stages' object")
    sizes = data.pop("sizes", {}) or {}
    if size != "full":
        if size not in sizes:
            raise RecipeError(f"{p}: no size {size!r} (sizes: full{''.join(', ' + s for s in sizes)})")
        data = _merge(data, sizes[size])
    data["stages"] = {k: v for k, v in data["stages"].items() if v is not None}   # a size may drop stages
    data.setdefault("name", p.stem)
    data["_path"], data["_size"] = str(p.resolve()), size
    for name, st in data["stages"].items():
        if not isinstance(st, dict) or st.get("kind") not in STAGE_KINDS:
            raise RecipeError(f"{p}: stage {name!r} needs a 'kind', one of {', '.join(STAGE_KINDS)}")
        for ref in _refs(st):
            if ref not in data["stages"]:
                raise RecipeError(f"{p}: stage {name!r} names '@{ref}', which is not a stage")
    return data


def _refs(obj: Any) -> set[str]:
    if isinstance(obj, str) and obj.startswith("@"):
        return {obj[1:].split("/", 1)[0]}
    if isinstance(obj, dict):
        return set().union(*(_refs(v) for v in obj.values())) if obj else set()
    if isinstance(obj, list):
        return set().union(*(_refs(v) for v in obj)) if obj else set()
    return set()


def _resolve(obj: Any, outputs: Mapping[str, Any]) -> Any:
    if isinstance(obj, str) and obj.startswith("@"):
        name, sep, sub = obj[1:].partition("/")
        return f"{outputs[name]}/{sub}" if sep else outputs[name]
    if isinstance(obj, dict):
        return {k: _resolve(v, outputs) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_resolve(v, outputs) for v in obj]
    return obj


def _scenes(spec: Any) -> list[str] | None:
    if spec is None or isinstance(spec, list):
        return spec
    if isinstance(spec, dict) and "synthetic_range" in spec:
        a, b = spec["synthetic_range"]
        return [f"synth-{i:04d}" for i in range(int(a), int(b))]
    raise RecipeError(f"scenes must be a list of names or {{'synthetic_range': [a, b]}}, got {spec!r}")


# ------------------------------------------------------------------------------------------------
# Stages (each runs in the process that executes it; returns its output, JSON-serialisable)
# ------------------------------------------------------------------------------------------------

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
    from .training import train_vaegan

    (out / "config.json").write_text(json.dumps(st["config"], indent=2))
    train_vaegan(st["data"], out / "run", out / "config.json", device=st.get("device", "cpu"), split=st.get("split"),
                 scenes=_scenes(st.get("scenes")), steps=st.get("steps"), progress=False,
                 log=lambda m: _log(out, m))
    return str(out / "run")


def _train_lopr(st: dict, out: Path) -> str:
    from .training import train_lopr

    cfg = copy.deepcopy(st["config"])
    cfg["model"] = {**cfg.get("model", {}), **st.get("model", {})}
    (out / "config.json").write_text(json.dumps(cfg, indent=2))
    train_lopr(st["data"], st.get("latents"), st.get("vaegan"), out / "run", out / "config.json",
               device=st.get("device", "cpu"), split=st.get("split"), scenes=_scenes(st.get("scenes")),
               steps=st.get("steps"), progress=False, log=lambda m: _log(out, m))
    return str(out / "run")


def _encode(st: dict, out: Path) -> str:
    from .encode import encode_store

    encode_store(st["model"], st["data"], out / "latents.zarr", dtype=st.get("dtype", "float32"),
                 scenes=_scenes(st.get("scenes")), device=st.get("device", "cpu"))
    return str(out / "latents.zarr")


def _reconstruction(st: dict, out: Path) -> dict:
    from .evaluation.reconstruction import reconstruction_is

    r = reconstruction_is(st["model"], st["data"], scenes=_scenes(st.get("scenes")), max_frames=st.get("max_frames"))
    return {k: r[k] for k in ("is_recon", "is_recon_sem", "is_fixed_frame", "is_fixed_frame_sem", "n_frames", "scenes")}


def _evaluate(st: dict, out: Path) -> dict:
    from .evaluation import evaluate, paired_difference, write_results

    horizons = tuple(int(h) for h in st.get("horizons", (15, 30)))
    labels = list(st["models"])
    res = evaluate(st["data"], st.get("split"), [(k, st["models"][k]) for k in labels], horizons=horizons,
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
    "encode": _encode, "reconstruction": _reconstruction, "evaluate": _evaluate, "benchmark": _benchmark}


def _log(out: Path, message: str) -> None:
    with open(out / "log.txt", "a") as fh:
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")


def _run_stage(kind: str, st: dict, out: str, threads: int) -> dict:
    """One stage in this process (a pool worker): its output and wall time, also left in ``stage.json``."""
    import torch

    torch.set_num_threads(max(1, threads))
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = _KINDS[kind](st, d)
    done = {"kind": kind, "output": result, "seconds": round(time.perf_counter() - t0, 1), "threads": threads,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    tmp = d / f".{DONE}.partial"
    tmp.write_text(json.dumps(done, indent=2) + "\n")
    os.replace(tmp, d / DONE)
    return done


# ------------------------------------------------------------------------------------------------
# The runner
# ------------------------------------------------------------------------------------------------

def _expand(recipe: dict, reuse: Mapping[str, str]) -> dict[str, dict]:
    """Stages with ``recipe_stage`` entries replaced by the other recipe's stages (prefixed), or by
    the output of a finished run of it (``reuse``)."""
    stages: dict[str, dict] = {}
    folder = Path(recipe["_path"]).parent
    for name, st in recipe["stages"].items():
        if st["kind"] != "recipe_stage":
            stages[name] = st
            continue
        other = load_recipe(folder / f"{st['recipe']}.json", recipe["_size"])
        if st["recipe"] in reuse:
            done = Path(reuse[st["recipe"]]) / st["stage"] / DONE
            if not done.is_file():
                raise RecipeError(f"--from {st['recipe']}={reuse[st['recipe']]}: its stage {st['stage']!r} is not done")
            stages[name] = {"kind": "_done", "output": json.loads(done.read_text())["output"]}
            continue
        sub = _expand(other, reuse)
        needed = _closure(sub, st["stage"])
        prefix = f"{st['recipe']}."
        for n in needed:
            s = _rename_refs(sub[n], prefix)
            stages[prefix + n] = s
        stages[name] = {"kind": "_alias", "of": prefix + st["stage"]}
    return stages


def _rename_refs(obj: Any, prefix: str) -> Any:
    if isinstance(obj, str) and obj.startswith("@"):
        return "@" + prefix + obj[1:]      # (a sub-path stays behind the renamed stage)
    if isinstance(obj, dict):
        return {k: _rename_refs(v, prefix) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_rename_refs(v, prefix) for v in obj]
    return obj


def _closure(stages: dict[str, dict], target: str) -> list[str]:
    seen: list[str] = []

    def visit(n: str) -> None:
        if n in seen:
            return
        st = stages[n]
        for r in sorted(_refs(st) | ({st["of"]} if st.get("kind") == "_alias" else set())):
            visit(r)
        seen.append(n)

    visit(target)
    return seen


class _InProcess:
    """A stand-in for the process pool that runs each stage at once, in this process (``jobs=0``)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn, *args):
        from concurrent.futures import Future

        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as e:          # noqa: BLE001  (re-raised by fut.result())
            fut.set_exception(e)
        return fut


def run_recipe(path: str | os.PathLike, out: str | os.PathLike, size: str = "full", jobs: int = 1,
               threads: int = 1, reuse: Mapping[str, str] | None = None, stores: Mapping[str, str] | None = None,
               publish: str | os.PathLike | None = None, only: list[str] | None = None,
               say: Callable[[str], None] = print) -> dict:
    """Run (or resume) the recipe at ``path`` in ``out``; see the module docstring.

    ``jobs``: stages at a time, each in a process of its own (0: one at a time in this process).
    ``stores``: stage name -> an existing output to use instead of running the stage (e.g. a store the
    tests already built). ``only``: run just these stages and what they need (the report then covers
    what is done). Returns the summary written to ``out/summary.json``.
    """
    recipe = load_recipe(path, size)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = _expand(recipe, dict(reuse or {}))
    if only:
        unknown = [n for n in only if n not in stages]
        if unknown:
            raise RecipeError(f"{recipe['_path']}: no stage {unknown} (stages: {', '.join(stages)})")
        keep = {m for n in only for m in _closure(stages, n)}
        stages = {n: st for n, st in stages.items() if n in keep}
    outputs: dict[str, Any] = {}
    info: dict[str, dict] = {}
    for name, value in (stores or {}).items():
        outputs[name] = str(value)
        info[name] = {"kind": "given", "output": str(value), "seconds": 0.0}
    pending = [n for n in stages if n not in outputs]
    for n in list(pending):
        st = stages[n]
        if st["kind"] == "_done":
            outputs[n], info[n] = st["output"], {"kind": "reused", "output": st["output"], "seconds": 0.0}
            pending.remove(n)
        elif (out / n / DONE).is_file():
            done = json.loads((out / n / DONE).read_text())
            outputs[n], info[n] = done["output"], {**done, "skipped": True}
            pending.remove(n)
            say(f"{n}: done earlier ({done['seconds']:.0f} s)")
    running: dict = {}
    t0 = time.perf_counter()
    import multiprocessing as mp

    pool_cm = ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) if jobs > 0 \
        else _InProcess()
    jobs = max(1, jobs)
    with pool_cm as pool:
        while pending or running:
            for n in list(pending):
                st = stages[n]
                deps = _refs(st) | ({st["of"]} if st["kind"] == "_alias" else set())
                if not deps <= set(outputs):
                    continue
                pending.remove(n)
                if st["kind"] == "_alias":
                    outputs[n] = outputs[st["of"]]
                    info[n] = {"kind": "alias", "of": st["of"], "output": outputs[n], "seconds": 0.0}
                    continue
                if len(running) >= jobs:
                    pending.insert(0, n)
                    break
                resolved = _resolve({k: v for k, v in st.items() if k != "kind"}, outputs)
                resolved["_repo"] = str(Path(recipe["_path"]).parents[1])
                say(f"{n}: started ({st['kind']})")
                running[pool.submit(_run_stage, st["kind"], resolved, str(out / n), threads)] = n
            if not running:
                if pending:
                    raise RecipeError(f"{recipe['_path']}: stages {pending} wait on each other")
                break
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in finished:
                n = running.pop(fut)
                done = fut.result()            # a failed stage stops the recipe; finished stages stay done
                outputs[n], info[n] = done["output"], done
                say(f"{n}: done in {done['seconds']:.0f} s")
    summary = {"recipe": recipe["name"], "file": recipe["_path"], "size": size, "about": recipe.get("about", ""),
               "documents": recipe.get("documents", []), "stages": info,
               "wall_seconds_this_session": round(time.perf_counter() - t0, 1)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _report(recipe, summary, out)
    if publish is not None:
        dest = Path(publish)
        dest.mkdir(parents=True, exist_ok=True)
        for f in ("results.md", "results.csv", "summary.json"):
            shutil.copyfile(out / f, dest / f)
        say(f"published {out / 'results.md'} to {dest}")
    return summary


def _fmt(v: float, digits: int = 2) -> str:
    return "n/a" if v is None or v != v else f"{v:.{digits}f}"


def _flatten(obj: Any, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    if isinstance(obj, dict):
        out: dict = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: obj}


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def _report(recipe: dict, summary: dict, out: Path) -> None:
    """``results.md`` and ``results.csv``: every evaluation, its paired differences, reconstruction
    figures and stage times."""
    import csv

    rep = recipe.get("report", {})
    stages = summary["stages"]
    lines = [f"# {rep.get('title', recipe['name'])}", "",
             f"Recipe `{Path(recipe['_path']).name}` (size `{summary['size']}`). {recipe.get('about', '')}".strip(), ""]
    rows = []
    for name in rep.get("evaluations", [n for n, s in stages.items() if s.get("kind") == "evaluate"]):
        if name not in stages:            # not run in this session (--stage)
            continue
        res = stages[name]["output"]
        lines += [f"## {name}", "", Path(res["results"]).read_text().split("\n", 2)[2].strip(), ""]
        if res["paired"]:
            lines += ["Paired differences (window by window; negative: the first model is better):", "",
                      "| model | minus | horizon | mean | sem | windows better | n |", "|---|---|---:|---:|---:|---:|---:|"]
            for p in res["paired"]:
                lines.append(f"| {p['a']} | {p['b']} | {p['horizon']} | {p['mean']:+.2f} | {p['sem']:.2f} | "
                             f"{p['wins']} | {p['n']} |")
                rows.append({"evaluation": name, "kind": "paired", "model": p["a"], "reference": p["b"],
                             "horizon": p["horizon"], "mean": p["mean"], "sem": p["sem"], "wins": p["wins"], "n": p["n"]})
            lines.append("")
        for lab, hs in res["table"].items():
            for h, v in hs.items():
                rows.append({"evaluation": name, "kind": "is_best_of_k", "model": lab, "reference": "", "horizon": h,
                             "mean": v["is_mean"], "sem": v["is_sem"], "wins": "", "n": v["n"]})
    recon = {n: s for n, s in stages.items() if s.get("kind") == "reconstruction"}
    if recon:
        lines += ["## Reconstruction", "", "| stage | IS_recon | fixed frame at k = 1 | frames |", "|---|---:|---:|---:|"]
        for n, s in recon.items():
            o = s["output"]
            lines.append(f"| {n} | {_fmt(o['is_recon'])} +- {_fmt(o['is_recon_sem'])} | "
                         f"{_fmt(o['is_fixed_frame'])} +- {_fmt(o['is_fixed_frame_sem'])} | {o['n_frames']} |")
            rows.append({"evaluation": n, "kind": "is_recon", "model": n, "reference": "", "horizon": "",
                         "mean": o["is_recon"], "sem": o["is_recon_sem"], "wins": "", "n": o["n_frames"]})
        lines.append("")
    bench = {n: s for n, s in stages.items() if s.get("kind") == "benchmark"}
    if bench:
        keys = []
        flat = {n: _flatten(s["output"]) for n, s in bench.items()}
        for f in flat.values():
            keys += [k for k in f if k not in keys]
        lines += ["## Benchmarks", "", "| figure | " + " | ".join(bench) + " |",
                  "|---|" + "---:|" * len(bench)]
        for k in keys:
            lines.append(f"| {k} | " + " | ".join(_cell(flat[n].get(k)) for n in bench) + " |")
            for n in bench:
                if isinstance(flat[n].get(k), (int, float)):
                    rows.append({"evaluation": n, "kind": "benchmark", "model": k, "reference": "", "horizon": "",
                                 "mean": flat[n][k], "sem": "", "wins": "", "n": ""})
        lines.append("")
    lines += ["## Stages", "", "| stage | kind | time |", "|---|---|---:|"]
    for n, s in stages.items():
        lines.append(f"| {n} | {s.get('kind')} | {s.get('seconds', 0) / 60:.1f} min |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    with open(out / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["evaluation", "kind", "model", "reference", "horizon", "mean", "sem",
                                           "wins", "n"])
        w.writeheader()
        w.writerows(rows)
