"""The results table (the Table 2 layout of the LOPR paper) as Markdown, CSV and JSON."""
from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

from .harness import HorizonMetrics, ModelResult

__all__ = ["format_table", "write_results"]


def _pm(mean: float, sem: float, digits: int = 3) -> str:
    if not math.isfinite(mean):
        return "n/a"
    s = f"{mean:.{digits}f}"
    return s + (f" ± {sem:.{digits}f}" if math.isfinite(sem) else " ± n/a")


def format_table(results: Sequence[ModelResult], horizons: Sequence[int], observed: int = 5) -> tuple[str, list[str]]:
    """The Markdown table (Table 2 layout) and its footnotes."""
    horizons = [int(h) for h in horizons]
    first = horizons[0]
    notes: list[str] = []
    note_mark: dict[int, str] = {}
    for h in horizons:
        hm = results[0].horizons.get(h)
        if hm is not None and hm.n_sequences == 0:
            note_mark[h] = f"({chr(ord('a') + len(note_mark))})"
            notes.append(f"{note_mark[h]} {observed}→{h}: {hm.note or 'no sequence'}")
    head = ["Model", "K"] + [f"IS {observed}→{h}" for h in horizons] + ["IS_recon", "Hz", "Memory (MB)"] + \
        [f"MSE {observed}→{first}", f"SSIM {observed}→{first}", f"F1 {observed}→{first}"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in results:
        cells = [r.name, str(r.samples)]
        for h in horizons:
            hm = r.horizons.get(h)
            cells.append(f"n/a {note_mark[h]}" if h in note_mark else _pm(hm.is_mean, hm.is_sem, 2))
        cells += [_pm(r.is_recon, r.is_recon_sem, 2) if math.isfinite(r.is_recon) else "—",
                  f"{r.hz:.1f}" if math.isfinite(r.hz) else "n/a",
                  f"{r.memory_mb:.1f}" if math.isfinite(r.memory_mb) else "n/a"]
        hm = r.horizons.get(first)
        if first in note_mark:
            cells += [f"n/a {note_mark[first]}"] * 3
        else:
            cells += [_pm(hm.mse_mean, hm.mse_sem, 4), _pm(hm.ssim_mean, hm.ssim_sem, 3),
                      _pm(hm.f1_mean, hm.f1_sem, 3)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines), notes


def write_results(results: Sequence[ModelResult], out: str | os.PathLike, horizons: Sequence[int],
                  meta: dict | None = None) -> dict:
    """Write ``results.md``, ``results.csv`` and ``results.json`` under ``out``; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(meta or {})
    observed = int(meta.get("observed", 5))
    horizons = [int(h) for h in horizons]
    table, notes = format_table(results, horizons, observed)
    r0 = results[0]
    seq = "; ".join(f"{observed}→{h}: {r0.horizons[h].n_sequences}" for h in horizons if h in r0.horizons)
    md = [
        f"# L-OGM forecasting results",
        "",
        f"Store `{meta.get('store', '?')}`, split `{meta.get('split', 'all')}`, {observed} observed frames at "
        f"{meta.get('rate_hz', 10)} Hz, sequences evaluated: {seq}.",
        "",
        table,
        "",
        *notes,
        *([""] if notes else []),
        f"IS: Image Similarity (lower is better) of the best of K samples per sequence (chosen by the "
        f"lowest mean IS over the horizon), averaged over the horizon's frames; mean ± standard error "
        f"over sequences. Deterministic models give K = 1. MSE, SSIM (mean over frames) and F1 of occupied "
        f"cells (p ≥ 0.85, counts pooled over the horizon) are of the chosen sample. Temporal consistency "
        f"(results.csv `tc_*`): mean IS between consecutive frames of the chosen sample, beside the same for "
        f"the true frames (`tc_true_*`).",
        f"Hz: 1 / median time of one {getattr(r0, 'speed_horizon', meta.get('speed_horizon', 15))}-frame prediction (1 sample, batch 1) "
        f"after warm-up on {meta.get('device', 'cpu')}"
        + (f" ({meta['threads']} torch threads)" if meta.get("threads") else "") + f". Memory: {r0.memory_kind}.",
    ]
    if meta.get("seconds") is not None:
        md.append(f"Evaluation took {meta['seconds']:.1f} s.")
    paths = dict(md=out / "results.md", csv=out / "results.csv", json=out / "results.json")
    paths["md"].write_text("\n".join(md) + "\n")

    cols = ["model", "source", "K", "params_m", "hz", "seconds_per_prediction", "memory_mb", "is_recon", "is_recon_sem"]
    for h in horizons:
        k = f"{observed}_{h}"
        cols += [f"n_{k}", f"is_{k}_mean", f"is_{k}_sem", f"mse_{k}_mean", f"mse_{k}_sem", f"ssim_{k}_mean",
                 f"ssim_{k}_sem", f"f1_{k}_mean", f"f1_{k}_sem", f"tc_{k}_mean", f"tc_{k}_sem", f"tc_true_{k}_mean",
                 f"note_{k}"]

    def num(v):
        return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.6g}"

    with open(paths["csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in results:
            row = [r.name, r.source, r.samples, num(r.params_m), num(r.hz), num(r.seconds_per_prediction), num(r.memory_mb),
                   num(r.is_recon), num(r.is_recon_sem)]
            for h in horizons:
                hm = r.horizons.get(h) or HorizonMetrics(h, observed, note="not evaluated")
                row += [hm.n_sequences, num(hm.is_mean), num(hm.is_sem), num(hm.mse_mean), num(hm.mse_sem),
                        num(hm.ssim_mean), num(hm.ssim_sem), num(hm.f1_mean), num(hm.f1_sem), num(hm.tc_mean),
                        num(hm.tc_sem), num(hm.tc_true_mean), hm.note]
            w.writerow(row)

    def clean(o):
        if isinstance(o, float) and not math.isfinite(o):
            return None
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, list):
            return [clean(v) for v in o]
        return o

    paths["json"].write_text(json.dumps(clean(dict(meta=meta, results=[asdict(r) for r in results])), indent=2) + "\n")
    return paths
