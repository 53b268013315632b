"""LOPR forecasting in the last observed ego frame (``LOPRConfig.ego_frame``): the same as the plain
model run through ``MODEL::ego=...``, trained on windows moved into that frame (online encoding only)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lopr_models.models.ego_warp import EgoCompensated, EgoWarpConfig
from test_lopr import TINY, gen, make_model, observed_frames


def drive_poses(b: int, t: int, t_obs: int = 5) -> torch.Tensor:
    """Poses of a curving drive, each frame's in the last observed ego frame ``(b, t, 4, 4)``."""
    xs = [(k - (t_obs - 1)) * 0.9 for k in range(t)]
    yaws = [0.04 * (k - (t_obs - 1)) for k in range(t)]
    out = np.stack([np.eye(4)] * t)
    for k, (x, yaw) in enumerate(zip(xs, yaws)):
        out[k, :2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        out[k, :2, 3] = x, 0.1 * x * abs(x)
    return torch.tensor(out)[None].repeat(b, 1, 1, 1)


@pytest.mark.parametrize("motion", ["constant_velocity", "planned"])
def test_an_ego_frame_lopr_is_the_plain_lopr_run_in_the_last_observed_frame(motion):
    inside = make_model("lopr", ego_frame=motion)
    plain = make_model("lopr")                                  # the same seed: the same weights
    assert "pose" in inside.conditioning_keys and "pose" not in plain.conditioning_keys
    assert inside.config.data_flags["trajectory"]
    obs = observed_frames(2, 5)
    cond = {"location": torch.eye(12)[[0, 3]], "pose": drive_poses(2, 5 + 6)}
    a = inside.predict(obs, 6, 2, conditioning=cond, generator=gen(1))
    b = EgoCompensated(plain, EgoWarpConfig(motion=motion)).predict(obs, 6, 2, conditioning=cond, generator=gen(1))
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert not torch.equal(a, plain.predict(obs, 6, 2, conditioning=cond, generator=gen(1)))
    with pytest.raises(ValueError, match="conditioning\\['pose'\\]"):
        inside.predict(obs, 6, 1, conditioning={"location": cond["location"]})
    with pytest.raises(ValueError, match="ego_frame must be one of"):
        make_model("lopr", ego_frame="sideways")


def test_an_ego_frame_lopr_trains_on_aligned_windows_and_refuses_stored_latents(synth_store, latents, vaegan_ckpt,
                                                                                 tmp_path):
    from lopr_models import checkpoint as CK
    from lopr_models.training.lopr import train_lopr

    over = dict(device="cpu", progress=False, model_config={"ego_frame": "constant_velocity"})
    with pytest.raises(ValueError, match="train.augment='online'"):
        train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "stored", TINY, steps=2, **over)
    s = train_lopr(synth_store, None, vaegan_ckpt, tmp_path / "online", TINY, steps=2,
                   train_overrides={"augment": "online", "num_workers": 0}, **over)
    assert s["step"] == 2 and math.isfinite(s["last"]["total"])
    model = CK.load_checkpoint(s["checkpoint"])
    assert model.config.ego_frame == "constant_velocity" and "pose" in model.conditioning_keys


@pytest.mark.parametrize("motion,warp", [("constant_velocity", "ego_warp_cv"), ("planned", "ego_warp_plan")])
def test_residual_decoding_keeps_the_observed_frame_where_the_forecast_does_not_change(motion, warp):
    from lopr_models.models import create_model

    model = make_model("lopr_deterministic", ego_frame=motion, decode="residual")
    with torch.no_grad():                  # a residual head at zero forecasts z_t = z_last: no change
        model.out_head.weight.zero_()
        model.out_head.bias.zero_()
    obs = observed_frames(2, 5)
    cond = {"location": torch.eye(12)[[0, 3]], "pose": drive_poses(2, 5 + 6)}
    out = model.predict(obs, 6, 2, conditioning=cond)
    ref = create_model(warp).predict(obs, 6, 2, conditioning=cond)      # the ego warp of the last frame
    torch.testing.assert_close(out, ref, atol=1e-6, rtol=0)
    moving = make_model("lopr_deterministic", ego_frame=motion, decode="residual", change_threshold=0.999)
    torch.testing.assert_close(moving.predict(obs, 6, 2, conditioning=cond), ref, atol=1e-6, rtol=0)  # all dropped
    full = model.with_prediction(decode="full").predict(obs, 6, 2, conditioning=cond)
    assert (full - ref).abs().max() > 0.05            # decoded whole, the frame is the VAE-GAN's
    with pytest.raises(ValueError, match="set ego_frame too"):
        make_model("lopr", decode="residual")
    with pytest.raises(ValueError, match="decode must be one of"):
        make_model("lopr", ego_frame=motion, decode="sharp")


def test_the_decode_spec_option_loads_a_lopr_decoding_the_change(tmp_path):
    from lopr_models import checkpoint as CK

    model = make_model("lopr", ego_frame="planned")
    CK.save_checkpoint(model, tmp_path / "ck")
    spec = f"{tmp_path / 'ck'}::decode=residual"
    loaded = CK.load_model(spec)
    assert loaded.config.decode == "residual" and loaded.model_label.endswith("+decode:residual")
    assert CK.describe_model(spec)[0] == loaded.model_label
    with pytest.raises(ValueError, match="expected decode=residual\\[&threshold=T\\] or decode=full"):
        CK.load_model(f"{tmp_path / 'ck'}::decode=sharp")
    gated = CK.load_model(f"{tmp_path / 'ck'}::decode=residual&threshold=0.25")
    assert gated.config.change_threshold == 0.25 and gated.model_label.endswith("+decode:residual@0.25")
    with pytest.raises(ValueError, match="applies to a LOPR"):
        CK.load_model("fixed_frame::decode=residual")


def test_the_temperature_option_spreads_the_prior_samples_and_chains_after_the_decode_option(tmp_path):
    from lopr_models import checkpoint as CK

    model = make_model("lopr")
    with torch.no_grad():                   # a decoder that reads s_t, so that the samples differ
        model.s_proj.weight.normal_(0, 0.5)
    CK.save_checkpoint(model, tmp_path / "ck")
    z = torch.randn(2, 5, *model.config.latent_shape)
    cond = {"location": torch.eye(12)[[0, 3]]}

    def spread(m) -> float:
        with torch.no_grad():
            return float(m.predict_latents(z, 4, 6, cond, generator=gen(3)).std(1).mean())

    base = CK.load_model(tmp_path / "ck")
    same = CK.load_model(f"{tmp_path / 'ck'}::temperature=1")
    torch.testing.assert_close(base.predict_latents(z, 4, 6, cond, generator=gen(3)),
                               same.predict_latents(z, 4, 6, cond, generator=gen(3)), atol=0, rtol=0)
    hot = CK.load_model(f"{tmp_path / 'ck'}::temperature=3")
    assert hot.model_label.endswith("+temp:3") and spread(hot) > 1.3 * spread(base) > 0
    hot.train()                             # training samples the prior as it is
    assert hot.training and abs(spread(hot) - spread(base.train())) < 1e-6
    chained = f"{tmp_path / 'ck'}::decode=full::temperature=2"
    loaded = CK.load_model(chained)
    assert loaded.config.sample_temperature == 2 and loaded.config.decode == "full"
    assert CK.describe_model(chained)[0] == loaded.model_label and "+temp:2" in loaded.model_label
    for bad in ("temperature=hot", "temperature=0", "temperature=2&x=1"):
        with pytest.raises(ValueError, match="expected temperature=TAU"):
            CK.load_model(f"{tmp_path / 'ck'}::{bad}")
    CK.save_checkpoint(make_model("lopr_deterministic"), tmp_path / "det")
    with pytest.raises(ValueError, match="applies to a stochastic LOPR"):
        CK.load_model(f"{tmp_path / 'det'}::temperature=2")
    with pytest.raises(ValueError, match="sample_temperature must be in"):
        make_model("lopr", sample_temperature=-1.0)
    for bad in ("temperature=nan", "temperature=101"):
        with pytest.raises(ValueError, match=r"expected temperature=TAU \(a number in \(0, 100\]\)"):
            CK.load_model(f"{tmp_path / 'ck'}::{bad}")
    with pytest.raises(ValueError, match="d_model change the model"):
        base.with_prediction(d_model=8)


def test_spec_options_walks_every_option_of_a_spec_outermost_first():
    from lopr_models.checkpoint import spec_option_chain

    assert spec_option_chain("runs/a") == []
    assert spec_option_chain("@a::decode=residual&threshold=0.4::temperature=5") == [
        ("@a::decode=residual&threshold=0.4", "temperature=5"), ("@a", "decode=residual&threshold=0.4")]
    assert spec_option_chain("@a::temperature=3::fill=@b::ego=cv") == [("@a", "temperature=3"), ("@b", "ego=cv")]


def test_fill_takes_the_cells_entering_the_grid_from_the_second_model_and_the_rest_from_the_first():
    from lopr_models import checkpoint as CK

    obs = observed_frames(2, 5)
    cond = {"location": torch.eye(12)[[0, 3]], "pose": drive_poses(2, 5 + 6)}
    warp = CK.load_model("ego_warp_cv").predict(obs, 6, 2, conditioning=cond)
    filled = CK.load_model("ego_warp_cv::fill=fixed_frame")
    assert filled.model_label == "ego_warp_cv+fill:fixed_frame" and {"pose", "location"} >= set(filled.conditioning_keys)
    out = filled.predict(obs, 6, 2, conditioning=cond)
    seen = filled.seen_mask(cond["pose"], 5, 6, (128, 128))[:, None].expand_as(out)
    assert 0.05 < (~seen).float().mean() < 0.6                 # the drive brings new cells in, more each step
    assert (~seen[:, :, -1]).sum() > (~seen[:, :, 0]).sum()
    torch.testing.assert_close(out[seen], warp[seen], atol=0, rtol=0)
    last = obs[:, None, None, -1].expand_as(out)               # the fixed frame: the last frame, unmoved
    torch.testing.assert_close(out[~seen], last[~seen], atol=0, rtol=0)
    assert bool((warp[~seen] == 0.5).all())                    # what the warp alone leaves unknown
    with pytest.raises(ValueError, match="forecasts in its own frames"):
        CK.load_model("fixed_frame::fill=fixed_frame")
    with pytest.raises(ValueError, match="needs conditioning\\['pose'\\]"):
        filled.predict(obs, 6, 1, conditioning={})
