"""The one-row-per-model results table of a recipe (the paper's Table 2 layout): IS at each horizon,
the paired differences to a reference (the fixed frame) and to the model under study (LOPR), the
training budget each model got, Hz, memory and parameters.

A recipe asks for it in its report section::

    "report": {"table": {"evaluation": "eval", "file": "table2", "reference": "fixed_frame", "against": "lopr"}}

Every figure comes from the run: the evaluation's ``results.json`` (per-window IS, Hz, memory,
parameters), its ``paired.json`` (the recipe lists the pairs it wants) and each training stage's
config and time. Written to ``OUT/<file>.md`` and ``OUT/<file>.csv``.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from .spec import follow_recipe_stage, string_refs

__all__ = ["model_table_rows", "write_model_table"]


def _training(stage: dict | None, info: dict | None) -> dict:
    """Steps, batch and training minutes of the stage that trained a model (empty for a registered
    name). The minutes are the sum of the run's logged step times (``log.csv``'s ``sec``), so a run
    resumed across sessions counts each step once; the stage's wall time when there is no log."""
    if not stage or not info or stage.get("kind") not in ("train_baseline", "train_lopr", "train_diffusion"):
        return {}
    train = stage.get("config", {}).get("train", {})
    out = {"train_steps": stage.get("steps") or train.get("steps"), "batch": train.get("batch_size"),
           "train_min": round(float(info.get("seconds", 0.0)) / 60, 1)}
    run = Path(str(info.get("output")))
    log = run / "log.csv"
    if log.is_file():
        with open(log, newline="") as fh:
            secs = [float(r["sec"]) for r in csv.DictReader(fh) if r.get("sec") not in (None, "")]
        if secs:
            out["train_min"] = round(sum(secs) / 60, 1)
            out["sec_per_step"] = round(sorted(secs)[len(secs) // 2], 3)
            out["train_steps"] = len(secs)
    summary = run.parent / "train_summary.json"
    if summary.is_file():
        out["train_steps"] = json.loads(summary.read_text())["step"]
    return out


def _stage_def(recipe: dict, name: str | None) -> dict:
    """A stage's definition, following ``recipe_stage`` entries into the recipes they name (a model
    taken from another recipe's run keeps its training budget in the table); ``{}`` for none."""
    if not name or name not in recipe["stages"]:
        return {}
    return follow_recipe_stage(recipe, name)[2]


def _paired(paired: list[dict], a: str, b: str, horizon: int) -> dict | None:
    for p in paired:
        if p["a"] == a and p["b"] == b and int(p["horizon"]) == horizon:
            return p
    return None


def _evaluations(spec: dict) -> list[str]:
    ev = spec["evaluation"]
    return [ev] if isinstance(ev, str) else list(ev)


def model_table_rows(recipe: dict, summary: dict, spec: dict) -> tuple[list[dict], list[int]]:
    """One dict per evaluated model, in the (first) evaluation's order, and the horizons. ``spec["evaluation"]``
    is one evaluate stage or a list of them (e.g. one per horizon, run side by side) over the same models;
    a model's Hz, memory and parameters are the first evaluation's."""
    stages = summary["stages"]
    ref, against = spec.get("reference", "fixed_frame"), spec.get("against")
    rows: dict[str, dict] = {}
    horizons: list[int] = []
    for ev_name in [e for e in _evaluations(spec) if e in stages]:
        ev = stages[ev_name]["output"]
        results = json.loads((Path(ev["results"]).parent / "results.json").read_text())["results"]
        models_of = recipe["stages"][ev_name]["models"]
        for r in results:
            if r["name"] not in rows:
                src = models_of.get(r["name"], "")
                # The stage that trained what this row adds: a refined model ("@lopr::diffusion=@decoder") is
                # charged with its decoder's training, a plain one with its own.
                trained = [n for n in (string_refs(src) if isinstance(src, str) else [])
                           if _stage_def(recipe, n).get("kind", "").startswith("train_")]
                stage_name = trained[-1] if trained else None
                training = _training(_stage_def(recipe, stage_name), stages.get(stage_name))
                if isinstance(src, str) and "::fill=" in src and len(trained) > 1:
                    # a filled forecast runs two trained models: its budget is the first's, its time both
                    parts = [_training(_stage_def(recipe, n), stages.get(n)) for n in dict.fromkeys(trained)]
                    training = {**parts[0], "train_min": round(sum(p.get("train_min", 0.0) for p in parts), 1)}
                rows[r["name"]] = {"model": r["name"], "stochastic": r["stochastic"], "K": r["samples"],
                                   "params_m": r.get("params_m"), "hz": r["hz"], "memory_mb": r["memory_mb"],
                                   "is_recon": r.get("is_recon"), "is_recon_sem": r.get("is_recon_sem"),
                                   **training}
            row = rows[r["name"]]
            for h, m in sorted(r["horizons"].items(), key=lambda kv: int(kv[0])):
                h = int(h)
                horizons += [h] if h not in horizons else []
                row[f"is_{h}"], row[f"is_{h}_sem"], row[f"n_{h}"] = m["is_mean"], m["is_sem"], m["n_sequences"]
                if m.get("tc_mean") is not None:
                    row[f"tc_{h}"], row[f"tc_{h}_sem"] = m["tc_mean"], m["tc_sem"]
                    row[f"tc_true_{h}"] = m.get("tc_true_mean")
                for tag, other in (("ref", ref), ("against", against)):
                    p = _paired(ev["paired"], r["name"], other, h) if other and other != r["name"] else None
                    if p:
                        row[f"d_{tag}_{h}"], row[f"d_{tag}_{h}_sem"] = p["mean"], p["sem"]
                        row[f"d_{tag}_{h}_wins"], row[f"d_{tag}_{h}_n"] = p["wins"], p["n"]
    return list(rows.values()), sorted(horizons)


def _num(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def _diff(row: dict, tag: str, h: int) -> str:
    if f"d_{tag}_{h}" not in row:
        return "—"
    d, s = row[f"d_{tag}_{h}"], row[f"d_{tag}_{h}_sem"]
    mark = " **" if abs(d) > 3 * s else ""
    return f"{d:+.2f} ± {s:.2f}{mark} ({row[f'd_{tag}_{h}_wins']}/{row[f'd_{tag}_{h}_n']})"


def _verdicts(rows: list[dict], horizons: list[int], tag: str, name: str) -> list[str]:
    """What the paired differences say, per horizon: who is better / worse by more than 3 SE."""
    out = []
    for h in horizons:
        better = [r["model"] for r in rows if f"d_{tag}_{h}" in r and r[f"d_{tag}_{h}"] < -3 * r[f"d_{tag}_{h}_sem"]]
        worse = [r["model"] for r in rows if f"d_{tag}_{h}" in r and r[f"d_{tag}_{h}"] > 3 * r[f"d_{tag}_{h}_sem"]]
        ties = [r["model"] for r in rows if f"d_{tag}_{h}" in r and r["model"] not in better + worse]
        out.append(f"- 5→{h}, against {name}: better by more than 3 paired SE: {', '.join(better) or 'none'}; "
                   f"worse: {', '.join(worse) or 'none'}; ties: {', '.join(ties) or 'none'}.")
    return out


def write_model_table(recipe: dict, summary: dict, out: Path) -> list[Path]:
    """``OUT/<file>.md`` and ``.csv`` for ``recipe["report"]["table"]``; returns the two paths."""
    spec = recipe["report"]["table"]
    missing = [e for e in _evaluations(spec) if e not in summary["stages"]]
    if len(missing) == len(_evaluations(spec)):
        return []
    rows, horizons = model_table_rows(recipe, summary, spec)
    ref, against = spec.get("reference", "fixed_frame"), spec.get("against")
    head = ["Model", "K", "Params (M)", "Budget (steps × batch)", "Train (min)"]
    head += [f"IS 5→{h}" for h in horizons] + [f"Δ {ref} 5→{h}" for h in horizons]
    head += [f"Δ {against} 5→{h}" for h in horizons] if against else []
    tc_h = [h for h in horizons if any(f"tc_{h}" in r for r in rows)]
    head += [f"TC 5→{h} (truth)" for h in tc_h]
    head += ["IS_recon", "Hz", "Memory (MB)"]
    lines = [f"# {recipe.get('report', {}).get('title', recipe['name'])}", "",
             f"Recipe `{Path(recipe['_path']).name}` (size `{summary['size']}`). {recipe.get('about', '')}", "",
             *([f"Not run yet: {', '.join(missing)} (this table covers the evaluations that are done).", ""]
               if missing else []),
             "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for r in rows:
        budget = f"{r['train_steps']} × {r['batch']}" if r.get("train_steps") is not None else "—"
        cells = [r["model"], str(r["K"]), _num(r.get("params_m"), 3), budget, _num(r.get("train_min"), 1)]
        cells += [f"{_num(r.get(f'is_{h}'))} ± {_num(r.get(f'is_{h}_sem'))}" for h in horizons]
        cells += [_diff(r, "ref", h) for h in horizons]
        cells += [_diff(r, "against", h) for h in horizons] if against else []
        cells += [f"{_num(r.get(f'tc_{h}'))} ({_num(r.get(f'tc_true_{h}'))})" for h in tc_h]
        recon = f"{_num(r['is_recon'])} ± {_num(r['is_recon_sem'])}" if r.get("is_recon") is not None else "—"
        hz = r["hz"]
        cells += [recon, f"{hz:.3g}" if isinstance(hz, float) and math.isfinite(hz) else "—", _num(r["memory_mb"], 1)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "IS: Image Similarity (lower is better), best of K samples per window, mean ± standard error over "
              "windows. Δ: paired difference of IS window by window (the row's model minus the column's; negative: "
              "the row is better), mean ± standard error (windows where the row is better / windows); ** marks "
              "differences beyond 3 standard errors. IS_recon: IS of frames against their reconstruction through the "
              "model's latent space (LOPR's VAE-GAN, OccWorld-2D's tokenizer), the floor of a latent model's error. "
              "TC (where reported): temporal consistency, the mean IS between consecutive frames of the chosen "
              "sample, with the same figure of the true frames in brackets. "
              "Hz and memory: one 15-frame prediction at batch 1 on the "
              "evaluation's device (lopr eval's figures). Train: the sum of the logged step times of the model's training "
              "run on this machine (the store, and LOPR's VAE-GAN and latent encoding, are in the stage times).",
              "", "What the paired differences say:", ""]
    lines += _verdicts(rows, horizons, "ref", ref)
    if against:
        lines += _verdicts(rows, horizons, "against", against)
    md, csv_path = out / f"{spec['file']}.md", out / f"{spec['file']}.csv"
    md.write_text("\n".join(lines) + "\n")
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(csv_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    return [md, csv_path]
