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
