"""``OUT/results.md`` and ``OUT/results.csv`` of a recipe run: every evaluation's table and paired
differences, the reconstruction and benchmark figures, each stage's time."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from .scenes import with_scene_errors

__all__ = ["write_report"]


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


def _benchmark_figures(output: dict) -> dict:
    """A benchmark's flattened figures without the nested copies of top-level ones
    (``results.cpu.stochastic_hz`` when ``stochastic_hz`` holds the same value)."""
    flat = _flatten(output)
    def copied(k: str) -> bool:
        parts = k.split(".")
        return any(flat.get(".".join(parts[i:]), object()) == flat[k] for i in range(1, len(parts)))
    return {k: v for k, v in flat.items() if not copied(k)}


def _benchmark_table(bench: dict, rows: list) -> list[str]:
    """One column per benchmark stage; long texts (what was timed) once below the table."""
    flat = {n: _benchmark_figures(s["output"]) for n, s in bench.items()}
    keys: list[str] = []
    for f in flat.values():
        keys += [k for k in f if k not in keys]
    texts = [k for k in keys if any(isinstance(f.get(k), str) and len(f[k]) > 40 for f in flat.values())]
    lines = ["## Benchmarks", "", "| figure | " + " | ".join(bench) + " |", "|---|" + "---:|" * len(bench)]
    for k in keys:
        if k in texts:
            continue
        lines.append(f"| {k} | " + " | ".join(_cell(flat[n].get(k)) for n in bench) + " |")
        for n in bench:
            if isinstance(flat[n].get(k), (int, float)) and not isinstance(flat[n][k], bool):
                rows.append({"evaluation": n, "kind": "benchmark", "model": k, "reference": "", "horizon": "",
                             "mean": flat[n][k], "sem": "", "wins": "", "n": ""})
    lines.append("")
    for k in texts:
        for text in dict.fromkeys(str(f.get(k)) for f in flat.values() if f.get(k) is not None):
            lines += [f"`{k}`: {text}", ""]
    return lines


def _attempts(stage: dict) -> int:
    """How many runs a stage took: its own count, or for a training stage its run's resumes."""
    n = stage.get("attempts", 1)
    events = Path(str(stage.get("output"))) / "events.log"
    if stage.get("kind", "").startswith("train_") and events.is_file():
        n = max(n, 1 + sum(" resumed from " in ln for ln in events.read_text().splitlines()))
    return n


def _paired_table(paired: list[dict]) -> list[str]:
    """The markdown lines of an evaluation's paired differences; the scene-clustered columns only when
    every entry has them."""
    cols = [("model", "---", lambda p: p["a"]), ("minus", "---", lambda p: p["b"]),
            ("horizon", "---:", lambda p: p["horizon"]), ("mean", "---:", lambda p: f"{p['mean']:+.2f}"),
            ("sem", "---:", lambda p: f"{p['sem']:.2f}")]
    by_scene = all("sem_scene" in p for p in paired)
    if by_scene:
        cols += [("sem (scenes)", "---:", lambda p: f"{p['sem_scene']:.2f}"), ("scenes", "---:", lambda p: p["n_scenes"])]
    cols += [("windows better", "---:", lambda p: p["wins"]), ("n", "---:", lambda p: p["n"])]
    intro = ("Paired differences (window by window; negative: the first model is better"
             + ("; sem (scenes): the standard error with scenes as the units" if by_scene else "") + "):")
    return [intro, "", "| " + " | ".join(c[0] for c in cols) + " |", "|" + "|".join(c[1] for c in cols) + "|",
            *("| " + " | ".join(str(c[2](p)) for c in cols) + " |" for p in paired), ""]


def write_report(recipe: dict, summary: dict, out: Path) -> None:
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
        paired = with_scene_errors(res["paired"], Path(res["results"]).parent, recipe["stages"].get(name, {}))
        if paired:
            lines += _paired_table(paired)
            for p in paired:
                rows.append({"evaluation": name, "kind": "paired", "model": p["a"], "reference": p["b"],
                             "horizon": p["horizon"], "mean": p["mean"], "sem": p["sem"], "wins": p["wins"], "n": p["n"],
                             "sem_scene": p.get("sem_scene", ""), "n_scenes": p.get("n_scenes", "")})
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
        lines += _benchmark_table(bench, rows)
    lines += ["## Stages", "", "| stage | kind | time |", "|---|---|---:|"]
    for n, s in stages.items():
        tries = _attempts(s)
        again = f" (the last of {tries} attempts)" if tries > 1 else ""
        lines.append(f"| {n} | {s.get('kind')} | {s.get('seconds', 0) / 60:.1f} min{again} |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    with open(out / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["evaluation", "kind", "model", "reference", "horizon", "mean", "sem",
                                           "wins", "n", "sem_scene", "n_scenes"], restval="")
        w.writeheader()
        w.writerows(rows)
