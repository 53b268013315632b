"""LOPR, the stochastic latent transformer (issue 9): shapes, prior / posterior and KL, KV-cache
equivalence, sliding-window extrapolation, seeding, training, checkpoints, the latent dataset, the
CLI, and (slow) the recipe that beats the fixed-frame baseline on the synthetic store."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from conftest import tiny_vaegan_config
from lopr_models import checkpoint as CK, models as MZ
from lopr_models.cli import app as lopr_app
from lopr_models.data.latents import LatentWindowDataset, latent_stats
from lopr_models.data.samplers import StepBatchSampler, permutation_order
from lopr_models.models.lopr import LOPR, LOPRConfig, sinusoidal_encoding
from lopr_models.objectives.lopr import (KLSchedule, LOPRLossConfig, decoded_bce, gaussian_kl, lopr_loss,
                                         pick_decoded_frames)
from lopr_models.training.logs import CSVLogger
from lopr_models.training.lopr import check_latents_match, load_lopr_config, train_lopr

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "lopr_tiny.json"
PAPER = REPO / "configs" / "lopr_paper.json"


def tiny_config(**over) -> LOPRConfig:
    fields, _, _ = load_lopr_config(TINY)
    return LOPRConfig(**{**fields, **over}, vaegan=tiny_vaegan_config())


def make_model(name: str = "lopr", seed: int = 0, **over) -> LOPR:
    """A tiny model with random (non-zero) output heads, so that roll-outs really move."""
    if name == "lopr_deterministic":        # a given config replaces the variant's defaults
        over.setdefault("stochastic", False)
    torch.manual_seed(seed)
    model = MZ.create_model(name, config=tiny_config(**over))
    with torch.no_grad():
        model.out_head.weight.normal_(0, 0.05)
        model.out_head.bias.normal_(0, 0.05)
    return model.eval()


def observed_frames(b: int = 2, t: int = 5, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, t, 128, 128, generator=g)


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """The tiny models here run thousands of sub-millisecond ops; on a shared, loaded CPU torch's
    thread pool waits a scheduler time slice at each of them (4-8 ms per op with 2 threads), so these
    tests run single-threaded (restored afterwards)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def tiny_run(synth_store, latents, vaegan_ckpt, tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("lopr") / "run"
    return train_lopr(synth_store, latents, vaegan_ckpt, out, TINY, device="cpu", steps=60, progress=False)


# ------------------------------------------------------------------------------------------------
# Model
# ------------------------------------------------------------------------------------------------

def test_registered_and_paper_size():
    assert {"lopr", "lopr_deterministic"} <= set(MZ.list_models("lopr*"))
    cfg = LOPRConfig()
    assert cfg.latent_shape == (64, 4, 4) and cfg.num_patches == 4 and cfg.token_dim == 256
    assert (cfg.d_model, cfg.n_heads, cfg.n_layers, cfg.n_layers_prior, cfg.n_layers_posterior) == (264, 6, 6, 6, 6)
    assert MZ.get_model_entry("lopr_deterministic").make_config().stochastic is False
    # Count the transformers at paper size next to a small VAE-GAN with the paper's latent shape.
    small_vae = dataclasses.replace(tiny_vaegan_config(), latent_channels=64)
    fields, _, _ = load_lopr_config(PAPER)
    model = LOPR(LOPRConfig(**fields, vaegan=small_vae))
    n = model.parameter_counts()
    assert 14e6 < n["predictor"] < 18e6, n                       # "about 16 M"
    assert n["predictor"] == sum(p.numel() for p in model.predictor_parameters())
    with pytest.raises(ValueError, match="divisible by n_heads"):
        LOPRConfig(d_model=256)


def test_config_files(tmp_path):
    for path in (TINY, PAPER):
        fields, loss, train = load_lopr_config(path)
        LOPRConfig(**fields)
    fields, loss, train = load_lopr_config(PAPER)
    assert (loss.beta_start, loss.beta_end, loss.warmup_epochs, loss.anneal_steps) == (2e-6, 0.2, 10, 50_000)
    assert load_lopr_config(None)[0] == {} and load_lopr_config(None)[2].steps == 200_000
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"model": {"vaegan": {}}}))
    with pytest.raises(ValueError, match="--vaegan"):
        load_lopr_config(bad)
    bad.write_text(json.dumps({"model": {"width": 3}}))
    with pytest.raises(ValueError, match="width"):
        load_lopr_config(bad)
    bad.write_text(json.dumps({"modle": {}}))
    with pytest.raises(ValueError, match="modle"):
        load_lopr_config(bad)


def test_shapes_range_and_deterministic_copies():
    model = make_model()
    obs = observed_frames()
    with torch.inference_mode():
        out = model.predict(obs, 8, 3, generator=gen(0))
    assert out.shape == (2, 3, 8, 128, 128) and out.dtype == torch.float32
    assert float(out.min()) >= 0 and float(out.max()) <= 1
    assert model.is_stochastic and not torch.allclose(out[:, 0], out[:, 1])
    det = make_model("lopr_deterministic")
    assert not det.is_stochastic and det.prior is None and det.posterior is None
    with torch.inference_mode():
        d = det.predict(obs, 8, 4, generator=gen(0))
    assert d.shape == (2, 4, 8, 128, 128) and torch.equal(d[:, 0], d[:, 3])
    z = torch.randn(2, 20, 16, 4, 4)
    assert torch.equal(model.unpatchify(model.patchify(z)), z)
    assert model.patchify(z).shape == (2, 20, 4, 64)
    # patch 1 (row-major) is the top-right 2 x 2 block of every channel
    assert torch.equal(model.patchify(z)[0, 0, 1].reshape(16, 2, 2), z[0, 0, :, :2, 2:])
    with pytest.raises(ValueError, match="128 x 128"):
        model.predict(torch.rand(1, 5, 64, 64), 3)


def test_untrained_residual_model_repeats_the_last_latent():
    torch.manual_seed(0)
    model = MZ.create_model("lopr", config=tiny_config()).eval()       # zero-initialised head
    z = torch.randn(2, 5, 16, 4, 4)
    with torch.inference_mode():
        out = model.rollout(z, 6, generator=gen(0))
    assert torch.allclose(out, z[:, -1:].expand_as(out))


def test_prior_and_posterior_differ_and_the_kl_is_finite():
    model = make_model().train()
    z = torch.randn(3, 20, 16, 4, 4)
    loc = torch.eye(12)[[0, 1, 11]]
    aug = torch.eye(16)[[0, 8, 0]]
    out = model.forward_train(z, loc, aug, generator=gen(1))
    assert out["pred"].shape == out["target"].shape == (3, 19, 16, 4, 4)
    assert out["q_mean"].shape == out["p_mean"].shape == out["s"].shape == (3, 19, 4, 8)
    assert not torch.allclose(out["q_mean"], out["p_mean"]) and not torch.allclose(out["q_std"], out["p_std"])
    assert bool((out["q_std"] > 0).all()) and bool((out["p_std"] > 0).all())
    terms = lopr_loss(out, beta=0.2)
    vals = {k: float(v.detach()) for k, v in terms.items()}
    assert all(math.isfinite(v) for v in vals.values())
    assert vals["kl"] > 0 and vals["total"] == pytest.approx(vals["recon"] + 0.2 * vals["kl"], rel=1e-5)
    terms["total"].backward()
    for net in (model.prior, model.posterior, model.decoder, model.s_proj):
        assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in net.parameters())
    assert all(p.grad is None for p in model.vaegan.parameters())            # frozen
    # the KL of identical Gaussians is 0, and it matches torch.distributions
    m, s = torch.randn(5), torch.rand(5) + 0.1
    assert torch.allclose(gaussian_kl(m, s, m, s), torch.zeros(5), atol=1e-6)
    m2, s2 = torch.randn(5), torch.rand(5) + 0.1
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(m, s), torch.distributions.Normal(m2, s2))
    assert torch.allclose(gaussian_kl(m, s, m2, s2), ref, atol=1e-5)
    # "future" scores only frames after the observed ones
    fut = lopr_loss(out, 0.2, LOPRLossConfig(frames="future"), observed=5)
    ref = (out["pred"][:, 4:] - out["target"][:, 4:]).pow(2).mean()
    assert float(fut["recon"].detach()) == pytest.approx(float(ref.detach()), rel=1e-5)


@pytest.mark.parametrize("name", ["lopr", "lopr_deterministic"])
def test_cached_and_cacheless_rollouts_are_identical(name):
    model = make_model(name)
    obs = observed_frames()
    cond = {"location": torch.eye(12)[[0, 3]]}
    with torch.inference_mode():                 # OGMs in and out, across a second window
        a = model.predict(obs, 18, 2, conditioning=cond, generator=gen(5))
        model.kv_cache = False
        b = model.predict(obs, 18, 2, conditioning=cond, generator=gen(5))
        model.kv_cache = True
        z = torch.randn(4, 5, 16, 4, 4)
        loc = torch.eye(12)[[0, 1, 2, 3]]
        za = model.rollout(z, 30, loc, generator=gen(2), use_cache=True)
        zb = model.rollout(z, 30, loc, generator=gen(2), use_cache=False)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    torch.testing.assert_close(za, zb, atol=1e-5, rtol=0)
    assert float((za[:, 1:] - za[:, :-1]).abs().max()) > 1e-3        # the roll-out does move


def test_extrapolation_by_sliding_windows():
    model = make_model()
    z = torch.randn(2, 5, 16, 4, 4)
    with torch.inference_mode():
        out, info = model.rollout(z, 30, generator=gen(0), return_info=True)
        assert out.shape == (2, 30, 16, 4, 4) and bool(torch.isfinite(out).all())
        assert info["windows"] == [(5, 15), (5, 15)]                  # 5 -> 30 with a 5 -> 15 model
        assert model.rollout(z, 7, return_info=True)[1]["windows"] == [(5, 7)]
        assert model.rollout(z, 40, return_info=True)[1]["windows"] == [(5, 15), (5, 15), (5, 10)]
        assert model.rollout(z[:, :1], 20, return_info=True)[1]["windows"] == [(1, 19), (5, 1)]
        long = torch.randn(2, 25, 16, 4, 4)                            # more than a window: the last 19 frames
        assert model.rollout(long, 3, return_info=True)[1]["windows"] == [(19, 1), (5, 2)]
        # the second window starts from the last 5 frames of the first one (predictions by then)
        first = model.rollout(z, 15, generator=gen(0))
        torch.testing.assert_close(out[:, :15], first, atol=1e-5, rtol=0)
        pred = model.predict(observed_frames(1), 30, 2, generator=gen(0))
    assert pred.shape == (1, 2, 30, 128, 128)
    other = make_model(extrapolation_context=8)
    with torch.inference_mode():
        assert other.rollout(z, 30, return_info=True)[1]["windows"] == [(5, 15), (8, 12), (8, 3)]


def test_fixed_seed_is_deterministic():
    model = make_model()
    obs = observed_frames(1)
    with torch.inference_mode():
        a = model.predict(obs, 6, 3, generator=gen(3))
        b = model.predict(obs, 6, 3, generator=gen(3))
        c = model.predict(obs, 6, 3, generator=gen(4))
    assert torch.equal(a, b) and not torch.allclose(a, c)
    assert not torch.allclose(a[0, 0], a[0, 1])                        # the K samples differ
    det = make_model("lopr_deterministic")
    with torch.inference_mode():
        assert torch.equal(det.predict(obs, 6, 2, generator=gen(3)), det.predict(obs, 6, 2, generator=gen(9)))


def test_conditioning_tokens_are_used():
    model = make_model("lopr_deterministic")
    z = torch.randn(1, 5, 16, 4, 4)
    with torch.inference_mode():
        a = model.rollout(z, 4, location=torch.eye(12)[[0]])
        b = model.rollout(z, 4, location=torch.eye(12)[[1]])
        c = model.rollout(z, 4, location=torch.eye(12)[[0]], augmentation=torch.eye(16)[[8]])
    assert not torch.allclose(a, b) and not torch.allclose(a, c)
    assert model.conditioning_keys == ("location",)
    with pytest.raises(ValueError, match="location must be"):
        model.rollout(z, 2, location=torch.ones(1, 5))
    pe = sinusoidal_encoding(torch.arange(4), 6)
    assert torch.allclose(pe[0], torch.tensor([0.0, 1, 0, 1, 0, 1])) and pe.shape == (4, 6)


def test_kl_schedule():
    cfg = LOPRLossConfig()                                   # paper: 2e-6 for 10 epochs, then to 0.2 in 50k steps
    s = KLSchedule(cfg, steps_per_epoch=100)
    assert s(0) == s(999) == 2e-6
    assert s(1000) == pytest.approx(2e-6)
    assert s(1000 + 25_000) == pytest.approx(2e-6 + 0.5 * (0.2 - 2e-6))
    assert s(1000 + 50_000) == s(10 ** 7) == pytest.approx(0.2)
    assert KLSchedule(LOPRLossConfig(warmup_epochs=0, anneal_steps=0), 5)(0) == 0.2
    with pytest.raises(ValueError, match="frames"):
        LOPRLossConfig(frames="some")


# ------------------------------------------------------------------------------------------------
# Data
# ------------------------------------------------------------------------------------------------

def test_latent_windows_are_aligned_with_the_ogm_windows(latents, synth_store, vaegan_ckpt):
    from lopr_models.data import OGMSequenceDataset

    ds = LatentWindowDataset(latents, synth_store, augment="reverse", seed=0, ogm=True)
    ref = OGMSequenceDataset(synth_store, observed=5, future=15)
    assert ds.windows == ref.windows and len(ds) == 22 and ds.latent_shape == (16, 4, 4)
    vae = CK.load_checkpoint(vaegan_ckpt)
    item = ds.get(3, augmentation=0)
    assert item["latent"].shape == (20, 16, 4, 4) and item["ogm"].shape == (20, 128, 128)
    assert torch.equal(item["ogm"], ref[3]["ogm"]) and torch.equal(item["location"], ref[3]["location"])
    with torch.no_grad():
        mu = vae.encode(item["ogm"][[0, 7, 19]][:, None])[0]
    torch.testing.assert_close(item["latent"][[0, 7, 19]], mu, atol=1e-5, rtol=1e-5)
    rev = ds.get(3, augmentation=8)
    assert torch.equal(rev["latent"], item["latent"].flip(0)) and torch.equal(rev["ogm"], item["ogm"].flip(0))
    assert int(rev["augmentation"].argmax()) == 8
    codes = {int(ds.get(i, epoch=e)["augmentation"].argmax()) for i in range(len(ds)) for e in range(2)}
    assert codes == {0, 8}
    assert torch.equal(ds.get(5, epoch=1)["augmentation"], ds.get(5, epoch=1)["augmentation"])
    with pytest.raises(ValueError, match="spatial"):
        ds.get(0, augmentation="rot90")
    mean, std = latent_stats(ds)
    assert mean.shape == std.shape == (16,) and bool((std > 0).all())
    check_latents_match(vae, ds)
    torch.manual_seed(1)
    other = MZ.create_model("vaegan", config=tiny_vaegan_config()).eval()
    with pytest.raises(ValueError, match="not written by this VAE-GAN"):
        check_latents_match(other, ds)
    online = LatentWindowDataset(None, synth_store, augment="online", seed=0)
    it = online.get(0, epoch=0)
    assert "latent" not in it and it["ogm"].shape == (20, 128, 128)
    assert len({int(online.get(i)["augmentation"].argmax()) for i in range(len(online))}) > 2


def test_step_sampler_is_a_resumable_permutation_stream():
    """The batch order is a function of the step: a sampler started at step k serves what an
    uninterrupted one serves from step k on; ranks and micro-steps partition the global batch."""
    order = permutation_order(5, seed=1)
    s = StepBatchSampler(5, order, 3, total_steps=4, seed=1)
    a = list(s)                                              # 12 picks = 2.4 epochs
    idx = [i for b in a for i, _ in b]
    assert sorted(idx[:5]) == list(range(5)) and sorted(idx[5:10]) == list(range(5))
    assert [e for b in a for _, e in b] == [0] * 5 + [1] * 5 + [2] * 2
    assert list(StepBatchSampler(5, order, 3, start_step=1, total_steps=4, seed=1)) == a[1:]
    assert s.steps_per_epoch == 2
    two = StepBatchSampler(6, permutation_order(6, 0), 4, world_size=2, rank=1, accumulate=2, total_steps=1)
    one = list(StepBatchSampler(6, permutation_order(6, 0), 4, total_steps=1))[0]
    ranks = [list(StepBatchSampler(6, permutation_order(6, 0), 4, world_size=2, rank=r, accumulate=2,
                                   total_steps=1)) for r in (0, 1)]
    assert ranks[0][0] + ranks[1][0] + ranks[0][1] + ranks[1][1] == one and list(two) == ranks[1]
    with pytest.raises(ValueError, match="not divisible"):
        StepBatchSampler(6, order, 3, world_size=2)
    with pytest.raises(ValueError, match="batch size"):
        StepBatchSampler(5, order, 4, seed=1).check_resume(s.state_dict())


# ------------------------------------------------------------------------------------------------
# Training and checkpoints
# ------------------------------------------------------------------------------------------------

def test_a_tiny_training_run_lowers_the_loss(tiny_run):
    rows = CSVLogger.read(Path(tiny_run["run_dir"]) / "log.csv")
    assert [int(r["step"]) for r in rows] == list(range(1, 61))
    total = np.array([float(r["total"]) for r in rows])
    assert total[-10:].mean() < 0.9 * total[:5].mean(), total
    assert all(float(r["kl"]) >= 0 for r in rows)
    info = json.loads((Path(tiny_run["run_dir"]) / "run.json").read_text())
    assert info["model"] == "lopr" and info["data"]["windows"] == 22
    assert (Path(tiny_run["run_dir"]) / "images" / "step_00000060.png").is_file()


def test_checkpoint_round_trip_embeds_the_vaegan(tiny_run, vaegan_ckpt, synth_store):
    ck = Path(tiny_run["checkpoint"])
    meta = CK.read_checkpoint_config(ck)
    assert meta["model"] == "lopr" and meta["config"]["vaegan"]["latent_channels"] == 16
    model = CK.load_checkpoint(ck)                      # nothing else needed
    assert isinstance(model, LOPR) and not model.training and model.vaegan.discriminator is None
    vae = CK.load_checkpoint(vaegan_ckpt)
    for k, v in vae.encoder.state_dict().items():
        assert torch.equal(model.vaegan.encoder.state_dict()[k], v)
    for k, v in vae.decoder.state_dict().items():
        assert torch.equal(model.vaegan.decoder.state_dict()[k], v)
    assert not torch.equal(model.latent_scale, torch.ones(16))        # normalisation stored
    st = CK.load_training_state(ck)
    assert st["kind"] == "lopr" and st["step"] == 60 and "predictor" in st["optimizers"]
    again = CK.load_checkpoint(CK.save_checkpoint(model, ck.parent / "copy"))
    obs = observed_frames(1)
    with torch.inference_mode():
        torch.testing.assert_close(model.predict(obs, 12, 2, generator=gen(0)),
                                   again.predict(obs, 12, 2, generator=gen(0)), atol=0, rtol=0)


def test_resume_gives_the_weights_of_an_uninterrupted_run(synth_store, latents, vaegan_ckpt, tmp_path):
    over = dict(device="cpu", progress=False)
    a = train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "a", TINY, steps=6, **over)
    b1 = train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "b", TINY, steps=6, stop_after=3, **over)
    assert b1["step"] == 3
    b2 = train_lopr(synth_store, latents, None, tmp_path / "b", TINY, steps=6, **over)
    assert b2["step"] == 6
    ma, mb = CK.load_checkpoint(a["checkpoint"]), CK.load_checkpoint(b2["checkpoint"])
    sa, sb = ma.state_dict(), mb.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    rows = CSVLogger.read(tmp_path / "b" / "log.csv")
    assert [int(r["step"]) for r in rows] == list(range(1, 7))
    bad = tmp_path / "bad.json"
    cfg = json.loads(TINY.read_text())
    cfg["model"]["d_model"] = 24
    bad.write_text(json.dumps(cfg))
    from lopr_models.training import ConfigMismatch
    with pytest.raises(ConfigMismatch, match="d_model"):
        train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "b", bad, steps=7, **over)


def test_deterministic_variant_trains(synth_store, latents, vaegan_ckpt, tmp_path):
    s = train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "det", TINY, model_config={"stochastic": False},
                   steps=3, progress=False, device="cpu")
    model = CK.load_checkpoint(s["checkpoint"])
    assert CK.read_checkpoint_config(s["checkpoint"])["model"] == "lopr_deterministic" and not model.is_stochastic
    assert "kl" not in s["last"] and s["parameters"]["prior"] == 0
    # the tiny config squeezes tokens of 64 numbers into d_model 48: the run says so
    assert "tokens of 64 numbers are projected to d_model 48" in (tmp_path / "det" / "events.log").read_text()


def test_decoded_frames_are_distinct_future_frames():
    g = torch.Generator().manual_seed(3)
    f = pick_decoded_frames(64, 19, 5, 3, g)                   # 20 frames: pred[:, 4:] are the future
    assert f.shape == (64, 3) and int(f.min()) >= 4 and int(f.max()) <= 18
    assert all(len(set(row.tolist())) == 3 for row in f)
    assert set(f.flatten().tolist()) == set(range(4, 19))      # every future frame gets drawn
    assert pick_decoded_frames(2, 19, 5, 99, g).shape == (2, 15)
    with pytest.raises(ValueError, match="no future frame"):
        pick_decoded_frames(2, 4, 5, 1, g)
    with pytest.raises(ValueError, match="decoded"):
        LOPRLossConfig(decoded_frames=0)


def test_decoded_bce_scores_the_chosen_frames_against_their_ogms():
    g = torch.Generator().manual_seed(0)
    model = make_model()
    pred = torch.randn(2, 6, *model.config.latent_shape, generator=g)
    ogm = torch.rand(2, 7, 128, 128, generator=g)
    frames = torch.tensor([[4, 5], [5, 4]])
    got = decoded_bce(pred, ogm, frames, model.vaegan.decode_logits)
    want = torch.stack([torch.nn.functional.binary_cross_entropy_with_logits(
        model.vaegan.decode_logits(pred[b, i][None])[0, 0], ogm[b, i + 1])
        for b in range(2) for i in frames[b].tolist()]).mean()
    torch.testing.assert_close(got, want)
    # it is minimised by the frames it names: a target equal to the decoded map scores lower
    with torch.no_grad():
        sharp = ogm.clone()
        for b in range(2):
            for i in frames[b].tolist():
                sharp[b, i + 1] = (model.vaegan.decode_logits(pred[b, i][None])[0, 0] > 0).float()
    assert decoded_bce(pred, sharp, frames, model.vaegan.decode_logits) < got


def test_decoded_term_trains_through_the_frozen_decoder(tiny_run, synth_store, latents, vaegan_ckpt, tmp_path):
    """``loss.decoded_weight`` > 0 adds the decoded-space term (logged), its gradient reaches the
    predictor and not the VAE-GAN, and ``train.init_weights`` starts the run from a checkpoint."""
    over = dict(device="cpu", progress=False)
    base = tiny_run
    cfg = json.loads(TINY.read_text())
    cfg["loss"].update(decoded_weight=1.0, decoded_frames=2)
    cfg["train"].update(init_weights=base["checkpoint"], image_every=0)
    f = tmp_path / "ft.json"
    f.write_text(json.dumps(cfg))
    ft0 = train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "ft0", f, steps=0, **over)
    a, b = CK.load_checkpoint(base["checkpoint"]).state_dict(), CK.load_checkpoint(ft0["checkpoint"]).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)     # 0 steps: a copy
    ft = train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "ft", f, steps=3, **over)
    rows = CSVLogger.read(tmp_path / "ft" / "log.csv")
    dec = [float(r["decoded"]) for r in rows]
    assert len(dec) == 3 and all(0 < d < 2 for d in dec)
    assert all(float(r["total"]) > float(r["recon"]) + 0.9 * d for r, d in zip(rows, dec))
    m = CK.load_checkpoint(ft["checkpoint"]).state_dict()
    assert all(torch.equal(m[k], a[k]) for k in a if k.startswith("vaegan."))    # frozen
    assert not torch.equal(m["out_head.weight"], a["out_head.weight"])
    cfg["model"]["d_model"] = 24
    f.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="init_weights.*d_model"):
        train_lopr(synth_store, latents, vaegan_ckpt, tmp_path / "bad", f, steps=1, **over)


# ------------------------------------------------------------------------------------------------
# Harness and CLI
# ------------------------------------------------------------------------------------------------

def test_lopr_eval_takes_a_checkpoint_dir(tiny_run, synth_store):
    from lopr_models.evaluation import evaluate

    res = evaluate(synth_store, None, [tiny_run["checkpoint"], "fixed_frame"], horizons=(15,), samples=2,
                   max_sequences=2, batch_size=2, speed_runs=1)
    lopr, ff = res
    assert lopr.stochastic and lopr.samples == 2 and lopr.horizons[15].n_sequences == 2
    assert math.isfinite(lopr.horizons[15].is_mean) and math.isfinite(lopr.hz)


def test_predict_cli_writes_a_gif(tiny_run, synth_store, tmp_path):
    runner = CliRunner()
    out = tmp_path / "f.gif"
    r = runner.invoke(lopr_app, ["predict", "--checkpoint", tiny_run["run_dir"], "--data", str(synth_store),
                                 "--scene", "synth-0001", "--start", "4", "--samples", "3", "--horizon", "15",
                                 "--out", str(out), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    from PIL import Image
    im = Image.open(out)
    assert im.format == "GIF" and im.n_frames == 5 + 15
    res = json.loads(r.output.strip().splitlines()[-1])
    assert res["samples"] == 3 and len(res["is_best_per_frame"]) == 15
    assert res["is_best_of_k"] == pytest.approx(min(res["is_per_sample"]))
    r = runner.invoke(lopr_app, ["predict", "--checkpoint", tiny_run["run_dir"], "--data", str(synth_store),
                                 "--scene", "synth-0001", "--start", "30", "--out", str(out)])
    assert r.exit_code == 2 and "at most --horizon 10" in r.output
    r = runner.invoke(lopr_app, ["predict", "--checkpoint", tiny_run["run_dir"], "--data", str(synth_store),
                                 "--scene", "nope", "--out", str(out)])
    assert r.exit_code == 2 and "scenes not in" in r.output and "synth-0000" in r.output


def test_train_cli(synth_store, latents, vaegan_ckpt, tmp_path):
    runner = CliRunner()
    out = tmp_path / "run"
    args = ["train", "lopr", "--data", str(synth_store), "--latents", str(latents), "--vaegan", str(vaegan_ckpt),
            "--config", str(TINY), "--out", str(out), "--device", "cpu"]
    r = runner.invoke(lopr_app, args + ["--steps", "2"])
    assert r.exit_code == 0, r.output
    assert "step 2:" in r.output and "checkpoint:" in r.output
    r = runner.invoke(lopr_app, args + ["--steps", "3"])
    assert r.exit_code == 0 and "resumed from" in r.output, r.output
    r = runner.invoke(lopr_app, ["train", "lopr", "--data", str(synth_store), "--latents", str(latents),
                                 "--out", str(tmp_path / "fresh"), "--config", str(TINY)])
    assert r.exit_code == 2 and "--vaegan" in r.output
    r = runner.invoke(lopr_app, ["train", "lopr", "--data", str(tmp_path / "missing.zarr"), "--out", str(out)])
    assert r.exit_code == 2 and "does not exist" in r.output


def test_recipe_l1_reconstruction_term():
    """The recipe's ``loss.recon = "l1"``: the per-number mean absolute error (KL term unchanged)."""
    g = torch.Generator().manual_seed(0)
    out = {"pred": torch.randn(2, 4, 3, 2, 2, generator=g), "target": torch.randn(2, 4, 3, 2, 2, generator=g)}
    l1 = lopr_loss(out, 0.0, LOPRLossConfig(recon="l1"))
    l2 = lopr_loss(out, 0.0, LOPRLossConfig())
    assert torch.allclose(l1["recon"], (out["pred"] - out["target"]).abs().mean())
    assert torch.allclose(l2["recon"], (out["pred"] - out["target"]).pow(2).mean())
    with pytest.raises(ValueError, match="recon"):
        LOPRLossConfig(recon="huber")


# ------------------------------------------------------------------------------------------------
# Slow: the recipe of docs/lopr.md (recipes/lopr_vs_fixed_frame.json, about 2 h on 2 cores)
# ------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_recipe_is_level_with_the_fixed_frame_and_sampling_helps(tmp_path):
    """The full recipe (``LOPR_RECIPE_DIR`` keeps and resumes its stages), docs/results/lopr_vs_fixed_frame:
    window by window, the stochastic LOPR's best-of-10 IS 5 -> 15 is not worse than the fixed frame's
    beyond noise, and beats the deterministic LOPR's by more than two standard errors."""
    import os

    from lopr_models.recipes import run_recipe

    work = Path(os.environ["LOPR_RECIPE_DIR"]) if os.environ.get("LOPR_RECIPE_DIR") else tmp_path
    summary = run_recipe(REPO / "recipes" / "lopr_vs_fixed_frame.json", work, jobs=2)
    paired = {(p["a"], p["b"]): p for p in summary["stages"]["eval"]["output"]["paired"] if int(p["horizon"]) == 15}
    vs_copy, vs_det = paired[("lopr", "fixed_frame")], paired[("lopr", "lopr_deterministic")]
    assert vs_copy["mean"] < 2 * vs_copy["sem"], vs_copy
    assert vs_det["mean"] + 2 * vs_det["sem"] < 0, vs_det
