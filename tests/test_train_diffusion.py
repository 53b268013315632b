"""lopr train diffusion: the diffusion batch decoder trains through the engine on a frozen VAE-GAN's
decodings, resumes exactly, records its teacher, and bad input gets one line."""
from __future__ import annotations

import json
import math

import numpy as np

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

from typer.testing import CliRunner  # noqa: E402

from lopr_models.training.diffusion import DiffusionTrainConfig, load_diffusion_decoder, train_diffusion  # noqa: E402

# batch 1, 5-frame windows (delta 4) far apart: a handful of windows, cheap steps on 128 x 128 frames
TINY = dict(batch_size=1, lr=1e-3, num_workers=0, log_every=2, checkpoint_every=2, image_every=0, tensorboard=False,
            window_step=20)


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def vaegan_run(tmp_path_factory, vaegan_ckpt):
    """A VAE-GAN run directory (checkpoints/step_*), made of the untrained tiny checkpoint."""
    import shutil

    run = tmp_path_factory.mktemp("vaegan_run")
    shutil.copytree(vaegan_ckpt, run / "checkpoints" / "step_00000003")
    return run


def _train(vaegan, store, out, steps, **kw):
    return train_diffusion(vaegan, store, out, model_config=kw.pop("model_config", "tiny"), steps=steps,
                           device="cpu", progress=False, train_overrides={**TINY, **kw.pop("overrides", {})}, **kw)


def test_trains_logs_and_resumes_exactly(vaegan_run, vaegan_ckpt, synth_store, tmp_path):
    full = _train(vaegan_run, synth_store, tmp_path / "full", 4)
    assert full["step"] == 4 and full["model"] == "diffusion_decoder_tiny"
    assert full["vaegan"].endswith("step_00000003")          # the run's latest checkpoint, resolved
    rows = (tmp_path / "full" / "log.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert header[:3] == ["step", "epoch", "lr"] and "mse" in header and len(rows) == 5
    mse = [float(r.split(",")[header.index("mse")]) for r in rows[1:]]
    assert all(math.isfinite(v) and v > 0 for v in mse)
    info = json.loads((tmp_path / "full" / "run.json").read_text())
    assert info["vaegan"] == full["vaegan"] and info["model_config"]["delta"] == 4
    assert info["vaegan_config"]["latent_size"] == 4 and info["train_config"]["batch_size"] == 1

    assert all(k.startswith("unet.") for k in load_diffusion_decoder(full["checkpoint"]).state_dict())  # no VAE-GAN

    _train(vaegan_run, synth_store, tmp_path / "split", 4, stop_after=1)     # mid log / checkpoint interval
    again = _train(None, synth_store, tmp_path / "split", 4)             # the run's own VAE-GAN
    assert again["step"] == 4 and again["vaegan"] == full["vaegan"]
    assert "at step 1" in (tmp_path / "split" / "events.log").read_text()
    a = load_diffusion_decoder(full["checkpoint"]).state_dict()
    b = load_diffusion_decoder(again["checkpoint"]).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)   # bit-identical on CPU
    m = load_diffusion_decoder(tmp_path / "full")
    assert type(m).__name__ == "DiffusionDecoder" and m.config.delta == 4

    with pytest.raises(ValueError, match="trained with another configuration.*model.block_out_channels"):
        _train(vaegan_run, synth_store, tmp_path / "full", 5, model_config="paper")
    with pytest.raises(ValueError, match="another configuration.*vaegan: .*step_00000003 -> "):
        _train(vaegan_ckpt, synth_store, tmp_path / "full", 5)


def test_teacher_frames_are_the_vaegan_decodings_of_the_posterior_means(vaegan_ckpt):
    from lopr_models import load_checkpoint
    from lopr_models.models.diffusion_decoder import DiffusionDecoder, DiffusionDecoderConfig
    from lopr_models.training.diffusion import DiffusionTask

    v = load_checkpoint(vaegan_ckpt)
    task = DiffusionTask(DiffusionDecoder(DiffusionDecoderConfig.tiny()), v, DiffusionTrainConfig(teacher_chunk=3))
    x = torch.rand(2, 5, 128, 128)
    w = task.windows(x)
    assert torch.equal(w["x_true"], x[:, 1:]) and torch.equal(w["x_prev"], x[:, 0])
    want = torch.stack([v.reconstruct(x[i, 1:]) for i in range(2)])
    assert w["x_hat"].shape == (2, 4, 128, 128) and torch.allclose(w["x_hat"], want, atol=1e-6)


def test_cli_trains(vaegan_ckpt, synth_store, tmp_path):
    from lopr_models.cli import app

    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"model": {"preset": "tiny", "block_out_channels": [4, 8]},
                               "train": {**TINY, "image_every": 1, "sample_steps": 2}}))
    res = CliRunner().invoke(app, ["train", "diffusion", "--vaegan", str(vaegan_ckpt), "--data", str(synth_store),
                                   "--out", str(tmp_path / "r"), "--config", str(cfg), "--steps", "1",
                                   "--device", "cpu", "--quiet"])
    assert res.exit_code == 0, res.output
    assert "step 1: " in res.output and "mse=" in res.output and "checkpoint: " in res.output
    assert [p.name for p in (tmp_path / "r" / "images").iterdir()] == ["step_00000001.png"]
    info = json.loads((tmp_path / "r" / "run.json").read_text())
    assert info["model_config"]["block_out_channels"] == [4, 8] and info["vaegan"] == str(vaegan_ckpt.resolve())
    res = CliRunner().invoke(app, ["train", "diffusion", "--vaegan", str(tmp_path / "r"), "--data", str(synth_store),
                                   "--out", str(tmp_path / "r2"), "--model-config", "tiny", "--steps", "1"])
    assert res.exit_code == 2 and "holds a 'diffusion_decoder' model, not a VAE-GAN" in res.output, res.output


@pytest.mark.parametrize("args, message", [
    (["--vaegan", "{tmp}/no_such_run"], "VAE-GAN run {tmp}/no_such_run does not exist"),
    (["--vaegan", "vaegan_tiny"], "VAE-GAN run vaegan_tiny does not exist"),
    ([], "a fresh diffusion-decoder run needs the VAE-GAN"),
    (["--vaegan", "{store}"], "neither a checkpoint"),
    (["--vaegan", "{damaged}"], "model.safetensors: truncated or not a safetensors file"),
    (["--vaegan", "{ckpt}", "--model-config", "huge"], "--model-config must be one of tiny, paper"),
    (["--vaegan", "{ckpt}", "--set", "rate_hz=0"], "rate_hz"),
])
def test_cli_errors_are_one_line(vaegan_ckpt, synth_store, tmp_path, args, message):
    import shutil

    from lopr_models.cli import app

    damaged = shutil.copytree(vaegan_ckpt, tmp_path / "damaged")
    (damaged / "model.safetensors").write_bytes((damaged / "model.safetensors").read_bytes()[:100])
    fill = dict(tmp=tmp_path, store=synth_store, ckpt=vaegan_ckpt, damaged=damaged)
    args = [a.format(**fill) for a in args]
    res = CliRunner().invoke(app, ["train", "diffusion", "--data", str(synth_store), "--out", str(tmp_path / "r"),
                                   "--steps", "1", "--model-config", "tiny", "--device", "cpu", *args])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and message.format(**fill) in lines[0], res.output
    assert not (tmp_path / "r").exists()


def test_train_config_checks():
    with pytest.raises(ValueError, match="rate_hz > 0"):
        DiffusionTrainConfig(rate_hz=0)


def test_teacher_cache_gives_the_uncached_teacher_frames(vaegan_ckpt, synth_store):
    """With teacher_cache, each window's teacher frames are the VAE-GAN decodings of its own store
    frames (looked up by the stream position the engine passes), computed once per frame."""
    from lopr_models import load_checkpoint
    from lopr_models.models.diffusion_decoder import DiffusionDecoder, DiffusionDecoderConfig
    from lopr_models.training.diffusion import DiffusionTask, _dataset

    cfg = DiffusionTrainConfig(teacher_cache=1000, augment=False, window_step=3)
    ds = _dataset(cfg, 4, synth_store, None, None)
    v = load_checkpoint(vaegan_ckpt)
    task = DiffusionTask(DiffusionDecoder(DiffusionDecoderConfig.tiny()), v, cfg, ds)
    fetch = task.fetcher()
    for positions in (np.arange(0, 3), np.arange(len(ds) - 1, len(ds) + 2)):     # the second crosses an epoch
        items = [(int(task.epoch_order(p // len(ds))[p % len(ds)]), int(p // len(ds))) for p in positions]
        batch = fetch(items)
        got = task.to_device(batch, 0, 0, positions)
        want = task.windows(batch)
        assert torch.allclose(got["x_hat"], want["x_hat"], atol=1e-5) and torch.equal(got["x_true"], want["x_true"])
    assert 0 < len(task._cache) <= 6 * 4
    with pytest.raises(ValueError, match="teacher_cache needs augment = false"):
        DiffusionTrainConfig(teacher_cache=10)
