"""LOPR with map / planned-trajectory / camera conditioning (phase 2 of "LOPR conditioning: maps,
planned trajectory and cameras"): config plumbing, shapes of every modality, cached == cacheless
roll-outs, cameras absent at prediction time and in later windows, checkpoints, the latent dataset's
conditioning keys and a tiny training run with resume. Tiny configurations, single-threaded, CPU."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import tiny_vaegan_config
from lopr_models import checkpoint as CK, models as MZ, registry as R
from lopr_models.data import OGMSequenceDataset
from lopr_models.data.latents import LatentWindowDataset
from lopr_models.models.conditioning import ConditioningConfig
from lopr_models.models.lopr import CONDITIONED_VARIANTS, LOPR, LOPRConfig
from lopr_models.training.rng import seed_everything
from lopr_models.training.lopr import load_lopr_config, train_lopr

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "lopr_tiny.json"
COND_TINY = REPO / "configs" / "lopr_cond_tiny.json"

B, T_O, T_F = 2, 5, 15
COND_TINY_FIELDS = dict(map_channels=(8, 16), map_grid=2, trajectory_hidden=32, camera_backbone="tiny",
                        camera_image_size=28, camera_dim=16, camera_view_grid=1, fusion_heads=4, dropout=0.0)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_config(map=True, traj=True, cam=True, **over) -> LOPRConfig:
    fields, _, _ = load_lopr_config(TINY)
    cond = {**COND_TINY_FIELDS, "use_map": map, "use_trajectory": traj, "use_cameras": cam,
            **over.pop("cond", {})}
    return LOPRConfig(**{**fields, **over}, vaegan=tiny_vaegan_config(), conditioning=cond)


def make_model(seed: int = 0, **kw) -> LOPR:
    """A tiny conditioned model with random output heads and conditioning projections, so that the
    roll-outs move and depend on the conditioning."""
    torch.manual_seed(seed)
    model = MZ.create_model("lopr", config=tiny_config(**kw))
    with torch.no_grad():
        model.out_head.weight.normal_(0, 0.05)
        model.out_head.bias.normal_(0, 0.05)
    return model.eval()


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def poses(b: int, t: int, seed: int = 0) -> torch.Tensor:
    """Relative poses (B, T, 4, 4) of an ego driving forward and turning (frame T_O - 1 = identity)."""
    g = gen(seed)
    yaw_rate = (torch.rand(b, generator=g) - 0.5) * 0.2
    speed = 1.0 + torch.rand(b, generator=g)
    out = torch.zeros(b, t, 4, 4)
    for i in range(b):
        yaw, x, y = 0.0, 0.0, 0.0
        states = []
        for _ in range(t):
            states.append((x, y, yaw))
            x, y = x + float(speed[i]) * np.cos(yaw), y + float(speed[i]) * np.sin(yaw)
            yaw += float(yaw_rate[i])
        for j, (x, y, yaw) in enumerate(states):
            c, s = np.cos(yaw), np.sin(yaw)
            out[i, j] = torch.tensor([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float32)
    cur = torch.linalg.inv(out[:, T_O - 1])[:, None]
    return cur @ out


def cond_inputs(b: int = B, t: int = T_O + T_F, seed: int = 0, size: int = 28, cameras: bool = True) -> dict:
    g = gen(seed)
    p = poses(b, t, seed)
    out = {"map": torch.randint(0, 2, (b, t, 3, 128, 128), generator=g, dtype=torch.uint8),
           "pose": p, "trajectory": p[:, T_O:T_O + T_F, :3, 3].clone(), "location": torch.eye(12)[:b]}
    if cameras:
        out["camera"] = torch.randint(0, 256, (b, T_O, 6, 3, size, size), generator=g, dtype=torch.uint8)
    return out


def observed_frames(b: int = B, t: int = T_O, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, t, 128, 128, generator=gen(seed))


# ------------------------------------------------------------------------------------------------
# Config and registry
# ------------------------------------------------------------------------------------------------

def test_config_nesting_validation_and_registry(tmp_path):
    cfg = tiny_config()
    c = cfg.conditioning
    assert isinstance(c, ConditioningConfig)
    assert (c.d_model, c.observed, c.future, c.ogm_embed_dim) == (48, 5, 15, cfg.token_dim)   # filled in
    assert cfg.num_cond_tokens == 2 + c.num_tokens == 2 + 4 + 1 + 4
    assert cfg.data_flags == {"maps": True, "trajectory": True, "cameras": True}
    assert LOPRConfig().conditioning is None and LOPRConfig().num_cond_tokens == 2
    # JSON round trip (checkpoints) gives the same config
    again = R.config_from_dict(LOPRConfig, json.loads(json.dumps(R.config_to_dict(cfg))))
    assert again == cfg
    with pytest.raises(ValueError, match="d_model"):
        dataclasses.replace(cfg, conditioning=dataclasses.replace(c, d_model=24))
    with pytest.raises(ValueError, match="future"):
        dataclasses.replace(cfg, conditioning=dataclasses.replace(c, future=10))
    with pytest.raises(ValueError, match="ogm_embed_dim"):
        dataclasses.replace(cfg, conditioning=dataclasses.replace(c, ogm_embed_dim=16))
    with pytest.raises(ValueError, match="conditioning=None"):
        tiny_config(map=False, traj=False, cam=False)
    # registered variants: every combination, paper size by default, other sizes by override
    assert set(CONDITIONED_VARIANTS) == {"lopr_map", "lopr_traj", "lopr_cam", "lopr_map_traj", "lopr_map_cam",
                                         "lopr_traj_cam", "lopr_map_traj_cam"}
    assert set(CONDITIONED_VARIANTS) <= set(MZ.list_models("lopr_*"))
    e = MZ.get_model_entry("lopr_traj_cam")
    paper = e.make_config()
    assert paper.conditioning.modalities == ("trajectory", "cameras") and paper.conditioning.d_model == 264
    small = e.make_config(d_model=48, n_heads=6)
    assert small.conditioning.d_model == 48 and small.conditioning.modalities == ("trajectory", "cameras")
    # the config file with a model.conditioning section
    fields, _, train = load_lopr_config(COND_TINY)
    assert fields["conditioning"]["use_cameras"] is True
    assert LOPRConfig(**fields, vaegan=tiny_vaegan_config()).conditioning.camera_backbone == "tiny"
    bad = tmp_path / "bad.json"
    d = json.loads(COND_TINY.read_text())
    d["model"]["conditioning"]["use_radar"] = True
    bad.write_text(json.dumps(d))
    with pytest.raises(TypeError, match="use_radar"):
        load_lopr_config(bad)


def test_keys_and_parameter_counts():
    model = make_model()
    assert model.conditioning_keys == ("location", "map", "trajectory", "pose", "camera")
    assert make_model(map=False, cam=False).conditioning_keys == ("location", "trajectory", "pose")
    n = model.parameter_counts()
    backbone = sum(p.numel() for p in model.conditioning.camera.backbone.parameters())
    assert n["camera_backbone_frozen"] == backbone > 0
    assert n["conditioning"] == sum(p.numel() for p in model.conditioning.parameters()) - backbone
    assert n["predictor"] == sum(p.numel() for p in model.predictor_parameters())
    names = {id(p) for p in model.predictor_parameters()}
    assert not any(id(p) in names for p in model.conditioning.camera.backbone.parameters())
    assert all(not p.requires_grad for p in model.conditioning.camera.backbone.parameters())
    model.train()
    assert not model.conditioning.camera.backbone.training and not model.vaegan.training


# ------------------------------------------------------------------------------------------------
# Shapes, caching, absent cameras, windows
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("mods", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1)], ids=["map", "traj", "cam", "all"])
def test_shapes_and_the_conditioning_is_used(mods):
    model = make_model(map=bool(mods[0]), traj=bool(mods[1]), cam=bool(mods[2]))
    cond = cond_inputs()
    z = torch.randn(B, T_O + T_F, 16, 4, 4)
    model.train()
    out = model.forward_train(z, cond["location"], conditioning=cond, cond_generator=gen(0))
    assert out["pred"].shape == (B, T_O + T_F - 1, 16, 4, 4) and out["q_mean"].shape == (B, T_O + T_F - 1, 4, 8)
    out["pred"].square().mean().backward()             # gradients reach the shared encoder
    enc = model.conditioning
    trained = [m for m in (enc.map, enc.trajectory) if m is not None]
    if enc.camera is not None:
        trained.append(enc.camera.time_attn)
    assert all(any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in m.parameters()) for m in trained)
    model.eval()
    obs = observed_frames()
    with torch.inference_mode():
        a = model.predict(obs, 6, 3, conditioning=cond, generator=gen(1))
        b = model.predict(obs, 6, 3, conditioning={"location": cond["location"]}, generator=gen(1))
    assert a.shape == (B, 3, 6, 128, 128) and bool(torch.isfinite(a).all())
    assert not torch.allclose(a, b)                    # the inputs change the forecast


def test_cached_and_cacheless_rollouts_are_identical_with_conditioning():
    model = make_model()
    cond = cond_inputs(t=T_O + 18)
    obs = observed_frames()
    with torch.inference_mode():                         # 5 -> 18: a second window (no cameras there)
        a = model.predict(obs, 18, 2, conditioning=cond, generator=gen(5))
        model.kv_cache = False
        b = model.predict(obs, 18, 2, conditioning=cond, generator=gen(5))
        model.kv_cache = True
        z = torch.randn(B * 2, T_O, 16, 4, 4)
        za, info = model.rollout(z, 25, cond["location"].repeat_interleave(2, 0), generator=gen(2), use_cache=True,
                                 conditioning=cond, repeats=2, return_info=True)
        zb = model.rollout(z, 25, cond["location"].repeat_interleave(2, 0), generator=gen(2), use_cache=False,
                           conditioning=cond, repeats=2)
    assert info["windows"] == [(5, 15), (5, 10)]
    torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    torch.testing.assert_close(za, zb, atol=1e-5, rtol=0)
    assert float((za[:, 1:] - za[:, :-1]).abs().max()) > 1e-3


def test_later_windows_drop_cameras_and_rebase_the_trajectory():
    model = make_model()
    cond = cond_inputs(t=T_O + 30)
    w0 = model.conditioning_batch(cond, T_O - 1, 0)
    assert w0["cameras"] is cond["camera"] and torch.equal(w0["map"], cond["map"][:, T_O - 1])
    assert torch.equal(w0["trajectory"], cond["trajectory"])
    cur = T_O - 1 + 15                                     # the second window's current frame
    w1 = model.conditioning_batch(cond, cur, 1)
    assert "cameras" not in w1 and torch.equal(w1["map"], cond["map"][:, cur])
    ref = (torch.linalg.inv(cond["pose"][:, cur].double())[:, None] @ cond["pose"][:, cur + 1:cur + 16].double())
    torch.testing.assert_close(w1["trajectory"], ref[..., :3, 3].float(), atol=1e-5, rtol=0)
    # without poses the trajectory of a later window is absent; with only poses window 0 derives it
    assert model.conditioning_batch({"trajectory": cond["trajectory"]}, cur, 1)["trajectory"] is None
    derived = model.conditioning_batch({"pose": cond["pose"]}, T_O - 1, 0)["trajectory"]
    torch.testing.assert_close(derived, cond["trajectory"][:, :15], atol=1e-5, rtol=0)
    # past the end of the map / poses: absent
    far = model.conditioning_batch(cond, T_O + 40, 2)
    assert far["map"] is None and far["trajectory"] is None


def test_a_camera_model_predicts_without_cameras():
    model = make_model()
    cond = cond_inputs(cameras=False, t=T_O + 25)
    obs = observed_frames()
    with torch.inference_mode():
        out, info = model.rollout(model.normalize(model.encode_observed(obs)), 25, cond["location"],
                                  generator=gen(0), conditioning=cond, return_info=True)
        pred = model.predict(obs, 25, 2, conditioning=cond, generator=gen(0))
        none = model.predict(obs, 4, 2, generator=gen(0))            # nothing at all but the OGMs
        cams = cond_inputs()["camera"]
        drop = model.predict(obs, 4, 2, generator=gen(3),
                             conditioning={**cond, "camera": cams, "cameras_present": torch.zeros(B, dtype=bool)})
        given = model.predict(obs, 4, 2, conditioning={**cond, "camera": cams}, generator=gen(3))
        ref = model.predict(obs, 4, 2, conditioning=cond, generator=gen(3))
    assert info["windows"] == [(5, 15), (5, 10)] and out.shape == (B, 25, 16, 4, 4)
    assert pred.shape == (B, 2, 25, 128, 128) and bool(torch.isfinite(pred).all()) and none.shape == (B, 2, 4, 128, 128)
    torch.testing.assert_close(drop, ref, atol=1e-6, rtol=0)       # marked absent == not given
    assert not torch.allclose(given, ref)


# ------------------------------------------------------------------------------------------------
# Checkpoints
# ------------------------------------------------------------------------------------------------

def test_checkpoint_round_trip_rebuilds_the_conditioned_model(tmp_path):
    # camera_weights names a file that does not exist: building from the config never reads it
    model = make_model(cond={"camera_weights": str(tmp_path / "absent_dinov2.pth")})
    assert not bool(model.camera_pretrained)
    with torch.no_grad():                                # make the backbone weights non-default
        for p in model.conditioning.camera.backbone.parameters():
            p.add_(0.01)
    ck = CK.save_checkpoint(model, tmp_path / "ckpt")
    again = CK.load_checkpoint(ck)
    assert again.config == model.config and again.config.conditioning.use_cameras
    sa, sb = model.state_dict(), again.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(k.startswith("conditioning.camera.backbone.") for k in sa)      # self-contained
    cond = cond_inputs(t=T_O + 18)
    obs = observed_frames()
    with torch.inference_mode():
        torch.testing.assert_close(model.predict(obs, 18, 2, conditioning=cond, generator=gen(0)),
                                   again.predict(obs, 18, 2, conditioning=cond, generator=gen(0)), atol=0, rtol=0)
    # load_camera_weights: a local DINOv2 file into the backbone, remembered by the checkpoint
    from lopr_models.models.dinov2 import DINOv2, DINOv2Config
    torch.manual_seed(3)
    vit = DINOv2(DINOv2Config.tiny())
    torch.save(vit.state_dict(), tmp_path / "tiny_dinov2.pth")
    assert again.load_camera_weights(tmp_path / "tiny_dinov2.pth") and bool(again.camera_pretrained)
    assert torch.equal(again.conditioning.camera.backbone.patch_embed.proj.weight, vit.patch_embed.proj.weight)
    third = CK.load_checkpoint(CK.save_checkpoint(again, tmp_path / "ckpt2"))
    assert bool(third.camera_pretrained)
    assert not make_model(cam=False).load_camera_weights(tmp_path / "tiny_dinov2.pth")


# ------------------------------------------------------------------------------------------------
# Data and training
# ------------------------------------------------------------------------------------------------

def test_latent_windows_carry_the_conditioning(latents, synth_store):
    ds = LatentWindowDataset(latents, synth_store, augment="reverse", seed=0, maps=True, trajectory=True,
                             cameras=True)
    ref = OGMSequenceDataset(synth_store, maps=True, trajectory=True, cameras=True)
    plain = LatentWindowDataset(latents, synth_store, augment="reverse", seed=0)
    for aug in (0, 8):                                    # identity and time reversal
        item, r = ds.get(3, augmentation=aug), ref.get(3, augmentation=aug)
        for k in ("map", "trajectory", "pose", "camera"):
            assert torch.equal(item[k], r[k]), (aug, k)
        assert torch.equal(item["latent"], plain.get(3, augmentation=aug)["latent"])
        assert "ogm" not in item
    assert item["map"].shape[:2] == (T_O + T_F, 3) and item["camera"].shape[:3] == (T_O, 6, 3)
    assert "map" not in plain.get(0)


def _cond_run_config(tmp_path: Path) -> Path:
    d = json.loads(COND_TINY.read_text())
    d["train"].update(batch_size=2, image_every=0, checkpoint_every=100, warmup_steps=1)
    p = tmp_path / "cond.json"
    p.write_text(json.dumps(d))
    return p


def test_tiny_conditioned_training_runs_and_resumes_exactly(synth_store, latents, vaegan_ckpt, tmp_path):
    cfg = _cond_run_config(tmp_path)
    over = dict(device="cpu", progress=False)
    a = train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "a", cfg, steps=3, **over)
    assert a["step"] == 3 and all(np.isfinite(v) for v in a["last"].values())
    assert a["parameters"]["conditioning"] > 0 and a["parameters"]["camera_backbone_frozen"] > 0
    b1 = train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "b", cfg, steps=3, stop_after=2, **over)
    assert b1["step"] == 2
    b2 = train_lopr(synth_store, latents, None, tmp_path / "b", cfg, steps=3, **over)
    assert b2["step"] == 3
    ma, mb = CK.load_checkpoint(a["checkpoint"]), CK.load_checkpoint(b2["checkpoint"])
    assert ma.config.conditioning is not None and ma.config.conditioning.use_cameras
    sa, sb = ma.state_dict(), mb.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    seed_everything(0)                                   # the trainer's initialisation
    fresh = MZ.create_model("lopr", config=ma.config)
    fb, tb = fresh.conditioning.camera.backbone.state_dict(), ma.conditioning.camera.backbone.state_dict()
    assert all(torch.equal(fb[k], tb[k]) for k in fb)     # same init; the frozen backbone is unchanged
    assert not torch.equal(ma.conditioning.map.proj.weight, fresh.conditioning.map.proj.weight)   # trained
    assert not torch.equal(ma.conditioning.camera.to_tokens.weight, fresh.conditioning.camera.to_tokens.weight)
    # dropout draws are a function of (seed, step) only
    g1, g2 = LOPR.dropout_generator(0, 5), LOPR.dropout_generator(0, 5)
    assert torch.equal(torch.rand(4, generator=g1), torch.rand(4, generator=g2))
    assert not torch.equal(torch.rand(4, generator=LOPR.dropout_generator(0, 6)),
                           torch.rand(4, generator=LOPR.dropout_generator(0, 5)))


def test_two_stage_camera_training(synth_store, latents, vaegan_ckpt, tmp_path):
    # the paper's recipe: the conditioning (camera) module is first trained with the deterministic
    # model, then initialises (and here stays frozen in) the stochastic one
    cfg = _cond_run_config(tmp_path)
    over = dict(device="cpu", progress=False)
    det = train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "det", cfg, steps=2,
                     model_config={"stochastic": False}, **over)
    d = json.loads(cfg.read_text())
    d["train"].update(init_conditioning=str(det["checkpoint"]), freeze_conditioning=True)
    cfg2 = tmp_path / "stage2.json"
    cfg2.write_text(json.dumps(d))
    sto = train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "sto", cfg2, steps=2, **over)
    md, ms = CK.load_checkpoint(det["checkpoint"]), CK.load_checkpoint(sto["checkpoint"])
    assert ms.is_stochastic and not md.is_stochastic
    a, b = md.conditioning.state_dict(), ms.conditioning.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)   # copied, then frozen
    assert "initialised from" in (tmp_path / "sto" / "events.log").read_text()
    # a model without the same encoder is refused, naming the source
    other = MZ.create_model("lopr", config=tiny_config(cond={"map_grid": 1}))
    with pytest.raises(ValueError, match="does not match"):
        other.load_conditioning_weights(CK.load_checkpoint(det["checkpoint"]))
    with pytest.raises(ValueError, match="no conditioning"):
        LOPR(dataclasses.replace(tiny_config(), conditioning=None)).load_conditioning_weights(md)


def test_lopr_eval_passes_the_conditioning(synth_store):
    from lopr_models.evaluation import evaluate

    model = make_model()
    seen = []
    predict = model.predict

    def spy(observed, horizon, num_samples=1, conditioning=None, generator=None):
        seen.append(set(conditioning or {}))
        return predict(observed, horizon, num_samples, conditioning=conditioning, generator=generator)

    model.predict = spy
    res = evaluate(synth_store, None, [("cond", model)], horizons=(15,), samples=2, max_sequences=2, batch_size=2,
                   speed_runs=1, recon_frames=None)
    assert res[0].horizons[15].n_sequences == 2
    assert {"location", "map", "trajectory", "pose", "camera"} <= seen[0]


# ------------------------------------------------------------------------------------------------
# Slow: the ablation of docs/conditioning.md (recipes/conditioning_ablation.json)
# ------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_ablation_recipe(tmp_path):
    """The full ablation (``LOPR_ABLATION_DIR`` keeps and resumes its stages; ``LOPR_RECIPE_DIR``, a finished
    run of recipes/lopr_vs_fixed_frame.json, gives its VAE-GAN)."""
    import os

    from lopr_models.recipes import run_recipe

    work = Path(os.environ["LOPR_ABLATION_DIR"]) if os.environ.get("LOPR_ABLATION_DIR") else tmp_path
    reuse = {"lopr_vs_fixed_frame": os.environ["LOPR_RECIPE_DIR"]} if os.environ.get("LOPR_RECIPE_DIR") else {}
    summary = run_recipe(REPO / "recipes" / "conditioning_ablation.json", work, jobs=2, reuse=reuse)
    table = summary["stages"]["eval"]["output"]["table"]
    assert all(np.isfinite(v["15"]["is_mean"]) for v in table.values()), table
