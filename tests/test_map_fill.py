"""map_fill: the planned warp with the entering cells inpainted from each future frame's map; its
blind twin; training through the baseline engine with conditioning; use as a ``::fill=``."""
from __future__ import annotations

import math

import pytest
import torch

from lopr_models.models import create_model
from lopr_models.models.map_fill import CLASS_VALUES, _classes


def _window(b=2, t_obs=3, f=4, h=32, w=32, speed_cells=2.0, seed=0):
    """Random observed frames, poses of an ego driving +x by ``speed_cells`` cells a frame, random maps."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(b, t_obs, h, w, generator=g)
    t = t_obs + f
    pose = torch.eye(4).repeat(b, t, 1, 1)
    pose[:, :, 0, 3] = (torch.arange(t) - (t_obs - 1)).float() * speed_cells / 3.0
    maps = (torch.rand(b, t, 3, h, w, generator=g) > 0.5).to(torch.uint8)
    return obs, {"pose": pose, "map": maps}


def _covered(obs, cond, f):
    """``(B, F, H, W)``: the future cells the planned move of the last observed grid covers."""
    from lopr_models.ego_frame import future_poses, warp_frames

    fut = future_poses(cond["pose"], obs.shape[1], f, "planned")
    return warp_frames(torch.ones(obs.shape[0], f, *obs.shape[-2:]), fut, 1 / 3, unknown=0.0) > 0.5


def test_covered_cells_are_the_planned_warp_and_the_rest_are_class_values():
    obs, cond = _window()
    model = create_model("map_fill_tiny").eval()
    warp = create_model("ego_warp_plan")
    pred = model.predict(obs, 4, num_samples=3, conditioning=cond)
    ref = warp.predict(obs, 4, num_samples=1, conditioning=cond)[:, 0]
    covered = _covered(obs, cond, 4)
    assert pred.shape == (2, 3, 4, 32, 32) and torch.equal(pred[:, 0], pred[:, 2])        # deterministic
    assert torch.equal(pred[:, 0][covered], ref[covered])
    assert (~covered).any() and set(pred[:, 0][~covered].unique().tolist()) <= set(CLASS_VALUES)


def test_the_map_reaches_only_the_map_model_and_only_the_uncovered_cells():
    obs, cond = _window()
    other = dict(cond, map=1 - cond["map"])
    torch.manual_seed(0)
    seeing = create_model("map_fill_tiny").eval()
    torch.manual_seed(0)
    blind = create_model("map_fill_blind_tiny").eval()
    assert seeing.conditioning_keys == ("pose", "map") and blind.conditioning_keys == ("pose",)
    with torch.no_grad():
        for p in seeing.parameters():          # a network that reads its map channels
            p.add_(torch.randn_like(p) * 0.5)
    a, b = seeing.predict(obs, 4, conditioning=cond), seeing.predict(obs, 4, conditioning=other)
    covered = _covered(obs, cond, 4)[:, None]
    assert not torch.equal(a, b) and torch.equal(a[covered], b[covered])
    assert torch.equal(blind.predict(obs, 4, conditioning=cond), blind.predict(obs, 4, conditioning=other))


def test_missing_or_short_inputs_get_one_line():
    obs, cond = _window()
    model = create_model("map_fill_tiny")
    with pytest.raises(ValueError, match=r"conditioning\['map'\]"):
        model.predict(obs, 4, conditioning={"pose": cond["pose"]})
    with pytest.raises(ValueError, match=r"must be \(B, >= 9"):
        model.predict(obs, 6, conditioning={"pose": torch.eye(4).repeat(2, 9, 1, 1), "map": cond["map"]})
    with pytest.raises(ValueError, match=r"conditioning\['pose'\]"):
        model.predict(obs, 4, conditioning={"map": cond["map"]})


def test_the_loss_counts_only_uncovered_cells_and_learns_a_map_rule():
    """Where the map says drivable the truth is free, elsewhere occupied: the map model learns it, the
    blind one cannot (its accuracy stays near the majority class)."""
    torch.manual_seed(0)
    obs, cond = _window(b=4, f=6, seed=1)
    future = torch.where(cond["map"][:, 3:, 0].bool(), 0.0, 1.0)
    out = {}
    for name in ("map_fill_tiny", "map_fill_blind_tiny"):
        torch.manual_seed(0)
        m = create_model(name, train_frames=6)
        opt = torch.optim.Adam(m.parameters(), 1e-2)
        for step in range(60):
            terms = m.training_losses(obs, future, step, torch.Generator().manual_seed(step), conditioning=cond)
            opt.zero_grad()
            terms["loss"].backward()
            opt.step()
        out[name] = float(terms["accuracy"])
        assert math.isfinite(float(terms["loss"].detach()))
    assert out["map_fill_tiny"] > 0.9 and out["map_fill_blind_tiny"] < 0.7, out
    # covered cells do not count: changing the truth there leaves the loss unchanged
    m = create_model("map_fill_tiny", train_frames=6)
    covered = _covered(obs, cond, 6)
    a = m.training_losses(obs, future, 0, None, conditioning=cond)["loss"]
    b = m.training_losses(obs, torch.where(covered, 1 - future, future), 0, None, conditioning=cond)["loss"]
    assert torch.allclose(a, b)


def test_classes_follow_the_image_similarity_thresholds():
    p = torch.tensor([0.0, 0.19, 0.2, 0.84, 0.85, 1.0, float("nan")])
    assert _classes(p).tolist() == [2, 2, 1, 1, 0, 0, 2]


def test_map_fill_trains_through_the_engine_and_fills_an_ego_frame_forecast(synth_store, tmp_path):
    from lopr_models.evaluation import evaluate
    from lopr_models.training.baselines import train_baseline

    res = train_baseline("map_fill_tiny", synth_store, tmp_path / "fill", steps=3, progress=False,
                         train_overrides=dict(batch_size=2, num_workers=0, log_every=1, checkpoint_every=3,
                                              image_every=0, tensorboard=False, future=5, window_step=40))
    assert res["step"] == 3 and math.isfinite(res["last"]["total"])
    assert "accuracy" in (tmp_path / "fill" / "log.csv").read_text().splitlines()[0]
    warp, filled = evaluate(synth_store, None, ["ego_warp_plan", f"ego_warp_plan::fill={tmp_path / 'fill'}"],
                            horizons=(5,), samples=1, max_sequences=2, batch_size=2, speed_runs=1)
    assert filled.horizons[5].n_sequences == 2 and math.isfinite(filled.horizons[5].is_mean)


def test_a_map_fill_run_on_a_coarser_store_takes_its_grid_and_resumes(synth_nuscenes, tmp_path):
    """The inpainter moves cells by the store's cell size (0.5 m here), and a resumed run is not told
    that its config changed because the store's geometry is in the checkpoint."""
    from ogmkit.build import BuildConfig, build_store
    from ogmkit.sources.base import SourceSpec

    from lopr_models import load_checkpoint
    from lopr_models.training.baselines import train_baseline

    store = tmp_path / "coarse.zarr"
    build_store(SourceSpec("nuscenes", str(synth_nuscenes), "v1.0-synth"), store,
                BuildConfig(resolution_m=0.5, cameras=False))
    kw = dict(progress=False, train_overrides=dict(batch_size=2, num_workers=0, log_every=1, checkpoint_every=2,
                                                   image_every=0, tensorboard=False, future=5, window_step=40))
    first = train_baseline("map_fill_tiny", store, tmp_path / "run", steps=4, stop_after=2, **kw)
    assert load_checkpoint(first["checkpoint"]).config.resolution_m == 0.5
    again = train_baseline("map_fill_tiny", store, tmp_path / "run", steps=4, **kw)
    assert again["step"] == 4
