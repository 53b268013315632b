"""``lopr predict``: forecast one window of a scene with any predictor and render it."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from .options import MODEL_HELP, DeviceOption, fail

__all__ = ["predict"]


def predict(
    model: Annotated[str, typer.Option("--model", "--checkpoint", help=f"The predictor: {MODEL_HELP}.")],
    data: Annotated[Path, typer.Option("--data", help="L-OGM store.")],
    scene: Annotated[str, typer.Option("--scene", help="Scene name.")],
    out: Annotated[Path, typer.Option("--out", help="Output animation: .gif, .mp4, or .png (a strip).")],
    start: Annotated[int, typer.Option("--start", min=0, help="Store frame of the first observed frame.")] = 0,
    samples: Annotated[int, typer.Option("--samples", min=1, help="K sampled futures.")] = 10,
    horizon: Annotated[int, typer.Option("--horizon", min=1, help="Future frames to forecast.")] = 15,
    observed: Annotated[Optional[int], typer.Option(
        "--observed", min=1, help="Observed frames (default: the model's config.observed, else 5).")] = None,
    rate: Annotated[float, typer.Option("--rate", help="Frame rate in Hz (strides the store).")] = 10.0,
    show: Annotated[int, typer.Option("--show", min=1, help="Samples drawn in the animation: the best ones "
                                                            "by mean IS.")] = 3,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the samples.")] = 0,
    device: DeviceOption = "auto",
    weights: Annotated[str, typer.Option("--weights", help="A checkpoint's weights: auto (EMA when it has them), "
                                                           "ema, raw.")] = "auto",
):
    """Forecast one window of a scene and render it (IS per frame in the titles) with ogmkit.viz. The
    conditioning the model declares (maps, trajectory, cameras, location) is read from the store."""
    import numpy as np
    import torch

    from ogmkit.viz import render_forecast

    from ..checkpoint import describe_model, load_model
    from ..data.windows import OGMSequenceDataset
    from ..metrics import image_similarity
    from ..models.base import require_predictor, use_grid
    from ..registry import UnknownModelError
    from ..training.device import resolve_device

    try:
        dev = resolve_device(device)
        label, _ = describe_model(model)
        net = require_predictor(load_model(model, device=dev, weights=weights), model)
    except (FileNotFoundError, UnknownModelError, ValueError, TypeError, RuntimeError) as e:
        fail(str(e).strip("'\""))
    if not data.exists():
        fail(f"store {data} does not exist")
    keys = set(net.conditioning_keys)
    t_o = observed or int(getattr(net.config, "observed", 5))
    try:
        ds = OGMSequenceDataset(data, scenes=[scene], observed=t_o, future=horizon, rate_hz=rate, window_step=1,
                                maps="map" in keys, trajectory=bool({"trajectory", "pose"} & keys),
                                cameras="camera" in keys, location="location" in keys)
    except (KeyError, ValueError) as e:
        fail(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e))
    use_grid(net, ds.grid)
    info = ds.scene_info[(0, scene)]
    stride, n = info["stride"], info["n_frames"]
    if start >= len(ds):
        last = start + (t_o + horizon - 1) * stride
        fit = (n - 1 - start) // stride + 1 - t_o
        fail(f"scene {scene} has {n} frames: {t_o} observed + {horizon} future frames at stride {stride} from "
             f"frame {start} need frame {last}" + (f"; at most --horizon {fit} fits" if fit >= 1 else
                                                    "; choose an earlier --start"))
    item = ds[start]
    ogm = item["ogm"].numpy()
    obs, target = ogm[:t_o], ogm[t_o:]
    cond = {k: item[k][None].to(dev) for k in keys if k in item}
    k = samples if net.is_stochastic else 1
    g = torch.Generator(device=dev).manual_seed(seed)
    with torch.inference_mode():
        pred = net.predict(torch.from_numpy(obs)[None].to(dev), horizon, k, conditioning=cond, generator=g)
    pred = pred[0].float().cpu().numpy()                                        # (K, H, h, w)
    is_v = np.asarray(image_similarity(pred, target[None], num_threads=max(1, torch.get_num_threads())))
    order = np.argsort(is_v.mean(axis=1), kind="stable")[:show]
    out.parent.mkdir(parents=True, exist_ok=True)
    render_forecast(obs, target, pred[order], ds.grid, out, is_values=is_v[order],
                    title=f"{label} {scene} @{start} best-of-{k} IS {is_v.mean(axis=1).min():.2f}")
    typer.echo(f"wrote {out}")
    typer.echo(json.dumps({"model": label, "scene": scene, "start": start, "stride": stride, "observed": t_o,
                           "horizon": horizon, "samples": k, "best_sample": int(order[0]),
                           "conditioning": sorted(cond), "is_best_of_k": float(is_v.mean(axis=1).min()),
                           "is_per_sample": [float(v) for v in is_v.mean(axis=1)],
                           "is_best_per_frame": [float(v) for v in is_v[order[0]]]}))
