"""The VAE-GAN latent space (issue 8): networks, losses and the Table 1 variants, resumable training,
checkpoints, the latent store written by ``lopr encode``, reconstruction IS, and the CLI."""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

from lopr_models import checkpoint as CK, models as MZ
from lopr_models.cli import app as lopr_app
from lopr_models.data.latent_store import open_latents
from lopr_models.encode import encode_store
from lopr_models.evaluation.reconstruction import reconstruction_is
from lopr_models.data.frames import FrameDataset, augment_frames, frame_order
from lopr_models.data.samplers import StepBatchSampler
from lopr_models.models.vaegan import VARIANTS, VAEGAN, VAEGANConfig, VAEGANLossConfig
from lopr_models.objectives.vaegan import LPIPS, kl_per_pixel, load_lpips, resolve_perceptual
from lopr_models.training import Trainer, VAEGANTask, load_vaegan_config, train_vaegan
from lopr_models.training.logs import CSVLogger
from lopr_models.training.rng import capture_rng_state, restore_rng_state


def VAEGANTrainer(model, train_cfg, lpips=None):
    """One optimisation step at a time on batches the test gives (the engine without a run directory)."""
    return Trainer(None, model.device).attach(VAEGANTask(model, train_cfg, lpips=lpips))

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "vaegan_tiny.json"
PAPER = REPO / "configs" / "vaegan_paper.json"


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread: the tests' convolutions are small, and on a shared 2-core machine two
    processes each spinning 2 OpenMP threads slow down by an order of magnitude."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny(**loss) -> VAEGANConfig:
    m, _ = load_vaegan_config(TINY)
    loss = {"perceptual": "feature_matching", **loss}
    return dataclasses.replace(m, loss=dataclasses.replace(m.loss, **loss))


def tiny_train(**over):
    _, t = load_vaegan_config(TINY)
    return dataclasses.replace(t, **over)


@pytest.fixture(scope="module")
def frames(synth_store) -> torch.Tensor:
    """A fixed batch of 4 frames from both synthetic scenes, (4, 1, 128, 128)."""
    ds = FrameDataset(synth_store)
    return torch.from_numpy(ds.read([5, 40, 70, 110]))[:, None]


def _state(module) -> dict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ------------------------------------------------------------------------------------------------
# Networks and configuration
# ------------------------------------------------------------------------------------------------

def test_default_config_encodes_128_to_64x4x4():
    torch.manual_seed(0)
    model = MZ.create_model("vaegan")
    assert isinstance(model, VAEGAN) and model.latent_shape == (64, 4, 4)
    x = torch.rand(2, 1, 128, 128)
    with torch.no_grad():
        mu, logvar = model.encode(x)
        assert mu.shape == logvar.shape == (2, 64, 4, 4)
        p = model.decode(mu)
    assert p.shape == (2, 1, 128, 128) and float(p.min()) >= 0 and float(p.max()) <= 1
    # The paper file is the default architecture.
    m, _ = load_vaegan_config(PAPER)
    assert m == VAEGANConfig()


def test_tiny_config_shapes_and_discriminator():
    model = MZ.create_model("vaegan", config=tiny())
    x = torch.rand(3, 128, 128)                      # (B, H, W) is accepted too
    out = model(x, sample=True, generator=torch.Generator().manual_seed(0))
    assert out["mu"].shape == out["z"].shape == (3, 16, 4, 4)
    assert out["recon"].shape == (3, 1, 128, 128) and out["logits"].shape == (3, 1, 128, 128)
    assert model.reconstruct(x).shape == (3, 128, 128)
    scales = model.discriminate(out["recon"])
    assert [tuple(lg.shape) for lg, _ in scales] == [(3, 1, 32, 32), (3, 1, 16, 16)]
    assert all(len(f) == 3 for _, f in scales)      # 2 stride-2 layers + the feature conv
    with pytest.raises(ValueError, match=r"\(B, 1, 128, 128\)"):
        model.encode(torch.rand(2, 1, 64, 64))
    # Configurable latent: 8 x 16 x 16 with three downsamplings.
    m = MZ.create_model("vaegan", config=dataclasses.replace(tiny(), channel_mult=(1, 2, 4), latent_size=16,
                                                            latent_channels=8))
    assert m.encode(x)[0].shape == (3, 8, 16, 16)


def test_config_validation_and_variants(tmp_path):
    with pytest.raises(ValueError, match="latent_size"):
        VAEGANConfig(channel_mult=(1, 2, 4))          # 128 / 8 = 16 != 4
    with pytest.raises(ValueError, match="perceptual"):
        VAEGANLossConfig(perceptual="vgg")
    assert {VAEGANLossConfig(use_kl=k, use_adversarial=a).variant for k, a in VARIANTS.values()} == set(VARIANTS)
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"variant": "recon", "train": {"augment": "none"}}))
    m, t = load_vaegan_config(f)
    assert (m.loss.use_kl, m.loss.use_adversarial, t.augment) == (False, False, "none")
    f.write_text(json.dumps({"variant": "recon", "loss": {"use_kl": True}}))
    with pytest.raises(ValueError, match="variant"):
        load_vaegan_config(f)
    f.write_text(json.dumps({"modle": {}}))
    with pytest.raises(ValueError, match="unknown section"):
        load_vaegan_config(f)
    # Without a discriminator-based term the model carries no discriminator.
    assert VAEGAN(tiny(use_adversarial=False, perceptual="none")).discriminator is None


# ------------------------------------------------------------------------------------------------
# Losses: each term can be switched off, every variant trains
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variant_trains_on_a_fixed_batch(variant, frames):
    use_kl, use_adv = VARIANTS[variant]
    torch.manual_seed(0)
    cfg = tiny(use_kl=use_kl, use_adversarial=use_adv, r1_every=4)
    model = MZ.create_model("vaegan", config=cfg)
    trainer = VAEGANTrainer(model, tiny_train(seed=0))
    d0 = _state(model.discriminator)
    logs = [trainer.step_batch(frames, i) for i in range(30)]
    assert all(np.isfinite(v) for row in logs for v in row.values())
    first, last = np.mean([r["recon"] for r in logs[:3]]), np.mean([r["recon"] for r in logs[-3:]])
    assert last < 0.7 * first, (variant, first, last)
    assert ("kl_weighted" in logs[0]) == use_kl
    assert ("g_adv" in logs[0]) == use_adv and ("d_loss" in logs[0]) == use_adv
    assert ("r1" in logs[0]) == use_adv and "r1" not in logs[1]          # lazy R1 at steps 0, 4, ...
    for r in logs:
        expect = r["recon"] + (cfg.loss.beta * r["kl"] if use_kl else 0.0) + \
            (cfg.loss.adv_weight * r["g_adv"] if use_adv else 0.0)
        assert r["g_total"] == pytest.approx(expect, rel=1e-5, abs=1e-7)
    if use_adv:
        assert not _same(d0, _state(model.discriminator))
    else:
        assert "discriminator" not in trainer.optimizers and _same(d0, _state(model.discriminator))
        assert all(p.grad is None for p in model.discriminator.parameters())


def test_adversarial_warmup_and_hinge(frames):
    torch.manual_seed(0)
    model = MZ.create_model("vaegan", config=tiny(adv_start=3, adv_loss="hinge", perceptual="none"))
    trainer = VAEGANTrainer(model, tiny_train())
    d0 = _state(model.discriminator)
    for i in range(3):
        assert "d_loss" not in trainer.step_batch(frames, i)
    assert _same(d0, _state(model.discriminator))
    r = trainer.step_batch(frames, 3)
    assert "perceptual" not in r and r["recon"] == r["mse"] and np.isfinite(r["d_loss"])
    assert not _same(d0, _state(model.discriminator))


def test_kl_term():
    mu, lv = torch.zeros(2, 4, 2, 2), torch.zeros(2, 4, 2, 2)
    assert float(kl_per_pixel(mu, lv, 100)) == 0.0
    mu[0, 0, 0, 0] = 2.0                       # KL = 0.5 * mu^2 = 2 nats in sample 0 -> mean 1 nat
    assert float(kl_per_pixel(mu, lv, 100)) == pytest.approx(0.01)


def test_lpips_path_loads_a_user_state_dict(tmp_path, frames, synth_store):
    """Only the loading path is tested: the weights here are random (real LPIPS weights are the
    user's to supply; see docs/vaegan.md)."""
    from safetensors.torch import save_file

    torch.manual_seed(0)
    net = LPIPS()
    f = tmp_path / "lpips_vgg.safetensors"
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(f))
    loaded = load_lpips(f)
    assert _same(_state(net), _state(loaded)) and not any(p.requires_grad for p in loaded.parameters())
    x = frames[:2, :, :64, :64]
    d = loaded(x, x.flip(-1))
    assert d.shape == (2,) and float(loaded(x, x).abs().max()) < 1e-6 and bool((d != 0).all())
    # A torch.save'd dict with a DataParallel prefix also loads; a wrong layout names the keys.
    pt = tmp_path / "w.pt"
    torch.save({f"module.{k}": v for k, v in net.state_dict().items()}, pt)
    load_lpips(pt)
    # The lpips package's own layout (net.slice<n>.<i>.*, scaling_layer buffers) is remapped.
    slices = [(0, 4), (4, 9), (9, 16), (16, 23), (23, 30)]
    theirs = {"scaling_layer.shift": torch.zeros(1, 3, 1, 1)}
    for k, v in net.state_dict().items():
        if k.startswith("features."):
            i = int(k.split(".")[1])
            n = next(j for j, (a, b) in enumerate(slices) if a <= i < b) + 1
            theirs[f"net.slice{n}.{k[len('features.'):]}"] = v
        else:
            theirs[k] = v
    torch.save(theirs, pt)
    assert _same(_state(load_lpips(pt)), _state(net))
    torch.save({"features.0.weight": torch.zeros(1)}, pt)
    with pytest.raises(ValueError, match="missing keys"):
        load_lpips(pt)
    # The choice: auto -> lpips with an existing file, feature matching otherwise; recorded.
    assert resolve_perceptual(VAEGANLossConfig(lpips_weights=str(f)))[0] == "lpips"
    choice, why = resolve_perceptual(VAEGANLossConfig(lpips_weights=str(tmp_path / "nope.pt")))
    assert choice == "feature_matching" and "not found" in why
    with pytest.raises(FileNotFoundError):
        resolve_perceptual(VAEGANLossConfig(perceptual="lpips"))
    # One training step with the LPIPS term.
    model = MZ.create_model("vaegan", config=tiny(perceptual="lpips", lpips_weights=str(f), use_adversarial=False))
    r = VAEGANTrainer(model, tiny_train(), lpips=loaded).step_batch(frames[:2], 0)
    assert np.isfinite(r["perceptual"]) and r["recon"] == pytest.approx(0.5 * (r["perceptual"] + r["mse"]))
    # Through the training loop: the choice and the (absolute) weight path land in the checkpoint.
    cfg = tmp_path / "lp.json"
    cfg.write_text(json.dumps({"model": json.loads(TINY.read_text())["model"], "variant": "recon",
                               "train": {"batch_size": 2, "image_every": 0}}))
    s = train_vaegan(synth_store, tmp_path / "run", cfg, device="cpu", steps=1, progress=False,
                     lpips_weights=str(f))
    loss = CK.read_checkpoint_config(s["checkpoint"])["config"]["loss"]
    assert s["perceptual"] == loss["perceptual"] == "lpips" and loss["lpips_weights"] == str(f.resolve())
    assert "LPIPS with weights" in (tmp_path / "run" / "events.log").read_text()


# ------------------------------------------------------------------------------------------------
# Frames, RNG and logging helpers
# ------------------------------------------------------------------------------------------------

def test_frame_order_is_chunk_grouped_and_resumable(synth_store):
    ds = FrameDataset(synth_store)
    assert len(ds) == 120 and [s[1] for s in ds.scenes] == ["synth-0000", "synth-0001"]
    order = frame_order(ds, seed=3, group_chunks=2)
    o = order(0)
    assert sorted(o.tolist()) == list(range(120)) and np.array_equal(o, frame_order(ds, 3, 2)(0))
    assert not np.array_equal(o, order(1))
    keys = ds.chunk_key(o)
    assert len(set(keys[:len(keys) // 2])) <= 2 * 2  # the first group(s) come from <= group_chunks chunks each
    s = StepBatchSampler(len(ds), order, 7, total_steps=40, seed=3)
    batches = [[i for i, _ in b] for b in s]          # runs across epochs
    assert [i for b in batches[:18] for i in b][:120] == o.tolist()
    assert [[i for i, _ in b] for b in StepBatchSampler(len(ds), order, 7, start_step=25, total_steps=40)] == \
        batches[25:]
    with pytest.raises(ValueError, match="seed"):
        StepBatchSampler(len(ds), frame_order(ds, 4, 2), 7, seed=4).check_resume(s.state_dict())
    from ogmkit.store import SceneReader, open_store
    store, scene, t = ds.locate(int(o[0]))
    np.testing.assert_array_equal(ds.read(o[:1])[0], SceneReader(open_store(store), scene).ogm(slice(t, t + 1))[0])


def test_augment_frames_conventions():
    x = torch.arange(2 * 16, dtype=torch.float32).reshape(2, 1, 4, 4)
    assert torch.equal(augment_frames(x, "none"), x)
    g = torch.Generator().manual_seed(0)
    out = augment_frames(x, "mirror_rot90", g)
    g = torch.Generator().manual_seed(0)
    flip, rot = torch.randint(0, 2, (2,), generator=g), torch.randint(0, 4, (2,), generator=g)
    for i in range(2):
        ref = np.rot90(x[i, 0].numpy()[:, ::-1] if flip[i] else x[i, 0].numpy(), int(rot[i]))
        np.testing.assert_array_equal(out[i, 0].numpy(), ref)
    with pytest.raises(ValueError):
        augment_frames(x, "flip")


def test_rng_capture_restore_and_csv_truncation(tmp_path):
    import random
    g = torch.Generator().manual_seed(5)
    st = capture_rng_state({"g": g})
    CK._check_weights_only_safe(st, "rng")             # storable in a training state
    a = (torch.rand(3), np.random.rand(2), random.random(), torch.rand(2, generator=g))
    restore_rng_state(st, {"g": g})
    b = (torch.rand(3), np.random.rand(2), random.random(), torch.rand(2, generator=g))
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2] and torch.equal(a[3], b[3])
    log = CSVLogger(tmp_path / "log.csv", ["step", "loss"])
    for i in range(1, 6):
        log.log({"step": i, "loss": 1.0 / i})
    log.close()
    log = CSVLogger(tmp_path / "log.csv", ["step", "loss"], resume_step=3)
    log.log({"step": 4, "loss": 9.0})
    log.close()
    rows = CSVLogger.read(tmp_path / "log.csv")
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4] and rows[-1]["loss"] == "9"


# ------------------------------------------------------------------------------------------------
# Training runs: resume equality, checkpoints, encode, reconstruction IS
# ------------------------------------------------------------------------------------------------

RESUME_CFG = {
    "model": {**json.loads(TINY.read_text())["model"], "dropout": 0.1},
    "variant": "recon_kl_adv",
    "loss": {"r1_every": 2},
    "train": {"batch_size": 4, "augment": "mirror_rot90", "group_chunks": 1, "checkpoint_every": 100,
              "image_every": 2, "num_images": 2, "log_every": 1, "seed": 11, "deterministic": True},
}


def test_resume_gives_the_weights_of_an_uninterrupted_run(synth_store, tmp_path):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(RESUME_CFG))
    n = 3
    a = train_vaegan(synth_store, tmp_path / "a", cfg, device="cpu", steps=2 * n, progress=False)
    b1 = train_vaegan(synth_store, tmp_path / "b", cfg, device="cpu", steps=n, progress=False)   # stop
    assert b1["step"] == n
    b2 = train_vaegan(synth_store, tmp_path / "b", None, device="cpu", steps=2 * n, progress=False)
    assert b2["step"] == 2 * n and a["step"] == 2 * n
    ma, mb = CK.load_checkpoint(a["checkpoint"]), CK.load_checkpoint(b2["checkpoint"])
    assert _same(_state(ma), _state(mb))               # bitwise, discriminator included
    sa, sb = CK.load_training_state(a["checkpoint"]), CK.load_training_state(b2["checkpoint"])
    assert sa["data"]["sampler"] == sb["data"]["sampler"]
    assert all(torch.equal(sa["rng"][0]["generators"][k], sb["rng"][0]["generators"][k]) for k in ("noise", "augment"))
    la, lb = CSVLogger.read(Path(a["run_dir"]) / "log.csv"), CSVLogger.read(Path(b2["run_dir"]) / "log.csv")
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("sec", "data_s")} for r in rows]  # noqa: E731
    assert strip(la) == strip(lb) and len(la) == 2 * n
    assert (Path(a["run_dir"]) / "images" / "step_00000002.png").is_file()
    # The checkpoint says which perceptual term and variant were used.
    meta = CK.read_checkpoint_config(a["checkpoint"])
    assert meta["model"] == "vaegan" and meta["config"]["loss"]["perceptual"] == "feature_matching"
    assert json.loads((Path(a["run_dir"]) / "run.json").read_text())["variant"] == "recon_kl_adv"
    assert "feature matching" in (Path(a["run_dir"]) / "events.log").read_text()
    # Resuming with a different configuration is refused, naming the difference.
    other = json.loads(cfg.read_text())
    other["loss"]["beta"] = 0.5
    cfg2 = tmp_path / "cfg2.json"
    cfg2.write_text(json.dumps(other))
    with pytest.raises(ValueError, match="beta"):
        train_vaegan(synth_store, tmp_path / "b", cfg2, device="cpu", steps=2 * n + 1, progress=False)


@pytest.fixture(scope="module")
def tiny_run(synth_store, tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("vaegan") / "run"
    return train_vaegan(synth_store, out, TINY, device="cpu", steps=4, progress=False)


def test_checkpoint_round_trip(tiny_run, frames):
    ck = Path(tiny_run["checkpoint"])
    assert CK.resolve_checkpoint(tiny_run["run_dir"]) == ck
    model = CK.load_checkpoint(ck)
    assert isinstance(model, VAEGAN) and not model.training
    assert model.config.loss.perceptual == "feature_matching" and model.config.latent_shape == (16, 4, 4)
    st = CK.load_training_state(ck)
    assert st["kind"] == "vaegan" and st["step"] == 4 and st["optimizers"]["discriminator"] is not None
    again = CK.save_checkpoint(model, ck.parent / "copy")
    m2 = CK.load_checkpoint(again)
    assert _same(_state(model), _state(m2)) and m2.config == model.config
    with torch.no_grad():
        assert torch.equal(model.reconstruct(frames), m2.reconstruct(frames))


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_encode_store_is_aligned_with_the_source(tiny_run, synth_store, tmp_path, dtype):
    from ogmkit.store import SceneReader, open_store

    out = tmp_path / "lat.zarr"
    (out / "scenes" / ".partial-synth-0000").mkdir(parents=True)    # left by an interrupted run
    res = encode_store(tiny_run["run_dir"], synth_store, out, batch_size=16, dtype=dtype)
    root = open_latents(out)
    src = open_store(synth_store)
    assert sorted(root["scenes"].group_keys()) == sorted(src["scenes"].group_keys()) == sorted(res["scenes"])
    assert root.attrs["source_store"] == str(Path(synth_store).resolve())
    assert root.attrs["checkpoint"] == str(Path(tiny_run["checkpoint"]).resolve())
    assert root.attrs["checkpoint_config"]["latent_channels"] == 16 and root.attrs["dtype"] == dtype
    model = CK.load_checkpoint(tiny_run["checkpoint"])
    for name in res["scenes"]:
        r = SceneReader(src, name)
        mu, lv = root[f"scenes/{name}/mu"], root[f"scenes/{name}/logvar"]
        assert mu.shape == lv.shape == (r.n_frames, 16, 4, 4) and str(mu.dtype) == dtype
        assert tuple(mu.metadata.dimension_names) == ("time", "channel", "h", "w")
        assert root[f"scenes/{name}"].attrs["n_frames"] == r.n_frames
        np.testing.assert_array_equal(root[f"scenes/{name}/timestamp"][:], r.group["timestamp"][:])
        for t in (0, 31, 32, r.n_frames - 1):                       # across the chunk boundary
            with torch.no_grad():
                m, v = model.encode(torch.from_numpy(r.ogm(slice(t, t + 1))))
            # float32: equal up to the batch-size dependence of CPU convolutions; float16: its rounding.
            rtol, atol = (1e-5, 1e-5) if dtype == "float32" else (2e-3, 2e-3)
            np.testing.assert_allclose(mu[t].astype(np.float32), m[0].numpy(), rtol=rtol, atol=atol)
            np.testing.assert_allclose(lv[t].astype(np.float32), v[0].numpy(), rtol=rtol, atol=atol)
    assert not any(p.name.startswith(".partial") for p in (out / "scenes").iterdir())
    again = encode_store(tiny_run["checkpoint"], synth_store, out, dtype=dtype)
    assert sorted(again["skipped"]) == sorted(res["scenes"])
    with pytest.raises(ValueError, match="dtype"):
        encode_store(tiny_run["checkpoint"], synth_store, out, dtype="float32" if dtype == "float16" else "float16")


def test_encode_store_refuses_a_store_without_complete_scenes(tiny_run, tmp_path):
    from ogmkit.grid import DEFAULT_GRID
    from ogmkit.store import StoreLock, create_or_open

    store = tmp_path / "building.zarr"
    create_or_open(store, DEFAULT_GRID, "nuscenes")                  # a build that has not finished a scene
    assert StoreLock.holder(store) is None
    with pytest.raises(ValueError, match="no complete scene.*ogmkit build"):
        encode_store(tiny_run["checkpoint"], store, tmp_path / "lat.zarr")
    with StoreLock(store):
        assert StoreLock.holder(store).startswith("pid ")
        with pytest.raises(ValueError, match=r"building.zarr has no complete scene.*still writing it \(pid "):
            encode_store(tiny_run["checkpoint"], store, tmp_path / "lat.zarr")
    assert StoreLock.holder(store) is None
    assert not (tmp_path / "lat.zarr").exists()                      # nothing half-written


def test_reconstruction_is_reports_recon_and_fixed_frame(tiny_run, synth_store):
    from lopr_models.metrics import image_similarity
    from ogmkit.store import SceneReader, open_store

    r = reconstruction_is(tiny_run["checkpoint"], synth_store, scenes=["synth-0000"], max_frames=10)
    assert r["n_frames"] == 10 and r["scenes"] == ["synth-0000"] and r["k"] == 1
    assert {"is_recon", "is_recon_sem", "is_fixed_frame", "is_fixed_frame_sem", "mse_recon"} <= set(r)
    full = reconstruction_is(tiny_run["checkpoint"], synth_store, scenes=["synth-0000"])
    x = SceneReader(open_store(synth_store), "synth-0000").ogm()
    ref = image_similarity(x[0:-2:2], x[2::2])                   # 10 Hz: frame t vs t - 2 store frames
    assert full["n_frames"] == 29 and full["is_fixed_frame"] == pytest.approx(float(ref.mean()))


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------

def _cli() -> typer.Typer:
    return lopr_app


def test_cli_train_resume_and_encode(synth_store, tmp_path):
    app, runner = _cli(), CliRunner()
    out = tmp_path / "run"
    args = ["train", "vaegan", "--data", str(synth_store), "--config", str(TINY), "--out", str(out),
            "--device", "cpu"]
    r = runner.invoke(app, args + ["--steps", "2"])
    assert r.exit_code == 0, r.output
    assert "step 2:" in r.output and "feature matching" in r.output
    r = runner.invoke(app, args + ["--steps", "3"])
    assert r.exit_code == 0, r.output
    assert "resumed from" in r.output and "step 3:" in r.output
    assert [int(x["step"]) for x in CSVLogger.read(out / "log.csv")] == [1, 2, 3]
    r = runner.invoke(app, args + ["--steps", "1", "--no-resume"])
    assert r.exit_code == 0, r.output
    assert [int(x["step"]) for x in CSVLogger.read(out / "log.csv")] == [1]
    r = runner.invoke(app, ["encode", "--checkpoint", str(out), "--data", str(synth_store),
                            "--out", str(tmp_path / "lat.zarr"), "--batch-size", "8", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output.strip().splitlines()[-1])["scenes"] == {"synth-0000": 60, "synth-0001": 60}
    r = runner.invoke(app, ["encode", "--checkpoint", str(tmp_path / "nothing"), "--data", str(synth_store),
                            "--out", str(tmp_path / "l2.zarr")])
    assert r.exit_code == 2 and "neither a registered model" in r.output
    r = runner.invoke(app, ["train", "vaegan", "--data", str(tmp_path / "missing.zarr"), "--out", str(out)])
    assert r.exit_code == 2 and "does not exist" in r.output


# ------------------------------------------------------------------------------------------------
# Slow: the latent space actually reconstructs; time per step
# ------------------------------------------------------------------------------------------------

SMALL = {   # a 16 x 16 x 8 latent (8x downsampling): small enough to train on 2 CPU cores in minutes
    "model": {"latent_channels": 8, "latent_size": 16, "base_channels": 16, "channel_mult": [1, 2, 4],
              "norm_groups": 4, "disc_channels": 8, "disc_max_channels": 32, "disc_layers": 2, "disc_scales": 2},
    "variant": "recon_kl_adv",
    "loss": {"beta": 0.01, "adv_weight": 0.05, "r1_every": 4},
    "train": {"batch_size": 8, "augment": "none", "lr": 4e-4, "checkpoint_every": 250, "image_every": 250,
              "log_every": 50, "keep_checkpoints": 1},
}


@pytest.mark.slow
def test_small_model_reconstructs_better_than_fixed_frame(synth_store, tmp_path):
    cfg = tmp_path / "small.json"
    cfg.write_text(json.dumps(SMALL))
    t0 = time.perf_counter()
    step, res = 0, None
    for step in (750, 1000, 1250, 1500, 2000, 2500):
        summary = train_vaegan(synth_store, tmp_path / "run", cfg, device="cpu", steps=step, progress=False)
        res = reconstruction_is(summary["checkpoint"], synth_store)
        print(f"step {step}: IS_recon {res['is_recon']:.3f} +- {res['is_recon_sem']:.3f}, fixed-frame "
              f"{res['is_fixed_frame']:.3f} +- {res['is_fixed_frame_sem']:.3f}, mse {res['mse_recon']:.5f}, "
              f"{time.perf_counter() - t0:.0f} s")
        if res["is_recon"] + 3 * res["is_recon_sem"] < 0.5 * res["is_fixed_frame"]:
            break
    assert res["is_recon"] + 3 * res["is_recon_sem"] < 0.5 * res["is_fixed_frame"], res


@pytest.mark.slow
@pytest.mark.parametrize("config", [TINY, PAPER], ids=["tiny", "paper"])
def test_time_per_step_batch_8(config, frames):
    m, t = load_vaegan_config(config)
    m = dataclasses.replace(m, loss=dataclasses.replace(m.loss, perceptual="feature_matching"))
    torch.manual_seed(0)
    model = MZ.create_model("vaegan", config=m)
    trainer = VAEGANTrainer(model, dataclasses.replace(t, batch_size=8))
    x = frames.repeat(2, 1, 1, 1)
    trainer.step_batch(x, 1)                                # warm-up (not an R1 step)
    times = []
    for i in range(1, 4):
        t0 = time.perf_counter()
        trainer.step_batch(x, i)
        times.append(time.perf_counter() - t0)
    print(f"{config.name}: {np.median(times):.3f} s/step (batch 8, CPU, {torch.get_num_threads()} threads)")
