"""Scene-clustered standard errors for an evaluate stage's paired differences, also for stages run
before the evaluation recorded each window's scene.

An evaluation takes several windows of each scene, and windows of one scene are correlated (the same
road, the same traffic), so the plain paired standard error, which treats windows as independent,
can be too small. :func:`lopr_models.evaluation.harness.clustered_sem` takes scenes as the units.
Evaluations record the scene of each window (``scene_per_sequence``); for one written before that,
the scenes follow from the store: the harness scores ``n`` evenly spaced windows of
:class:`~lopr_models.data.OGMSequenceDataset` (store, split, observed, horizon, rate), so the same
dataset gives the same windows. Re-running a finished recipe rewrites its report with both errors.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["with_scene_errors"]


def _recorded_or_rebuilt(result: dict, meta: dict, horizon: int, st: dict) -> list[str] | None:
    """The scene of each window one model was scored on at ``horizon``; None when the store is gone."""
    from ..data import OGMSequenceDataset
    from ..evaluation.harness import _evenly_spaced, window_scenes

    hm = result["horizons"][str(horizon)]
    if hm.get("scene_per_sequence"):
        return list(hm["scene_per_sequence"])
    store = Path(meta["store"])
    if not store.exists():
        return None
    split = None if meta.get("split") in (None, "all") else meta["split"]
    ds = OGMSequenceDataset(store, split=split, observed=int(st.get("observed", 5)), future=horizon,
                            rate_hz=float(st.get("rate_hz", 10.0)), augment=False, location=False)
    idx = _evenly_spaced(len(ds), len(hm["is_per_sequence"]))
    if len(idx) != len(hm["is_per_sequence"]):
        return None
    return window_scenes(ds, idx)


def with_scene_errors(paired: list[dict], stage_dir: Path, st: dict) -> list[dict]:
    """``paired`` (an evaluate stage's ``paired.json`` entries) with ``sem_scene`` and ``n_scenes`` added
    where the windows' scenes are recorded or can be rebuilt from the store; unchanged otherwise.
    ``st``: the stage's definition (its ``observed`` and ``rate_hz``)."""
    from ..evaluation.harness import clustered_sem

    if not paired or all("sem_scene" in p for p in paired):
        return paired
    path = Path(stage_dir) / "results.json"
    if not path.is_file():
        return paired
    data = json.loads(path.read_text())
    by = {r["name"]: r for r in data["results"]}
    scenes: dict[int, list[str] | None] = {}
    out = []
    for p in paired:
        h = int(p["horizon"])
        if h not in scenes:
            scenes[h] = _recorded_or_rebuilt(by[p["a"]], data.get("meta", {}), h, st)
        sc = scenes[h]
        a, b = (np.asarray(by[m]["horizons"][str(h)]["is_per_sequence"], np.float64) for m in (p["a"], p["b"]))
        if sc is None or len(sc) != a.size or a.size != b.size:
            out.append(p)
            continue
        out.append({**p, "sem_scene": clustered_sem(a - b, sc), "n_scenes": len(set(sc))})
    return out
