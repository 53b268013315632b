"""The diffusion batch decoder (LOPR's window refiner): shapes, training signal, samplers, windows."""
from __future__ import annotations

import dataclasses

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

from lopr_models.models.diffusion_decoder import DiffusionDecoder, DiffusionDecoderConfig  # noqa: E402

S = 16          # frame side of the tests


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def window(b: int, d: int, seed: int = 0):
    """True frames (binary blobs), their blurred 'single-frame decodings', the frame before."""
    g = gen(seed)
    x_true = (torch.rand(b, d + 1, S, S, generator=g) > 0.7).float()
    x_hat = (x_true[:, 1:] * 0.8 + 0.1 + 0.05 * torch.rand(b, d, S, S, generator=g)).clamp(0, 1)
    return x_true[:, 1:], x_hat, x_true[:, 0]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return DiffusionDecoder(DiffusionDecoderConfig.tiny()).eval()


def test_config():
    p = DiffusionDecoderConfig.paper()
    assert (p.delta, p.num_train_timesteps, p.prediction_type) == (15, 1000, "epsilon")
    assert dataclasses.is_dataclass(p) and type(p).__dataclass_params__.frozen
    with pytest.raises(ValueError):
        DiffusionDecoderConfig(prediction_type="sample")
    with pytest.raises(ValueError):
        DiffusionDecoderConfig(block_out_channels=(8, 18), norm_num_groups=4)


def test_shapes(model):
    d = model.config.delta
    x_true, x_hat, x_prev = window(2, d)
    out = model.unet(torch.randn(2, 3, d, S, S), torch.tensor([3, 7]))
    assert out.shape == (2, 1, d, S, S)
    loss = model.training_loss(x_true, x_hat, x_prev, gen(0))
    assert set(loss) == {"loss"} and loss["loss"].ndim == 0 and loss["loss"].requires_grad
    ref = model.refine(x_hat, x_prev, steps=5, sampler="ddim", generator=gen(1))
    assert ref.shape == (2, d, S, S) and float(ref.min()) >= 0 and float(ref.max()) <= 1
    seq = model.refine_sequence(torch.rand(2, 2 * d + 2, S, S), x_prev, steps=3, sampler="ddim", generator=gen(1))
    assert seq.shape == (2, 2 * d + 2, S, S)
    with pytest.raises(ValueError):
        model.refine(x_hat[:, :-1], x_prev)           # a window is exactly delta frames
    with pytest.raises(ValueError):
        model.refine(x_hat, x_prev, sampler="euler")
    v = DiffusionDecoder(dataclasses.replace(DiffusionDecoderConfig.tiny(), prediction_type="v_prediction"))
    assert v.refine(x_hat, x_prev, steps=4, generator=gen(1)).shape == (2, d, S, S)


def test_noise_prediction_loss_falls():
    """80 Adam steps on one tiny batch (fresh timesteps and noise every step): the loss on fixed held-out
    draws of (timestep, noise) falls by 3x or more (1.21 -> 0.21, 5.8x, here)."""
    torch.manual_seed(0)
    m = DiffusionDecoder(DiffusionDecoderConfig.tiny())
    x_true, x_hat, x_prev = window(2, m.config.delta)

    def held_out() -> float:
        with torch.no_grad():
            return sum(float(m.training_loss(x_true, x_hat, x_prev, gen(1000 + i))["loss"]) for i in range(8)) / 8

    before = held_out()
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    g = gen(0)
    for _ in range(80):
        loss = m.training_loss(x_true, x_hat, x_prev, g)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = held_out()
    print(f"held-out loss {before:.4f} -> {after:.4f}: {before / after:.1f}x")
    assert before / after >= 3.0, (before, after)


@pytest.mark.parametrize("sampler,steps", [("ddpm", None), ("ddpm", 7), ("ddim", 5)])
def test_sampler_deterministic(model, sampler, steps):
    _, x_hat, x_prev = window(2, model.config.delta)
    a = model.refine(x_hat, x_prev, steps=steps, sampler=sampler, generator=gen(3))
    b = model.refine(x_hat, x_prev, steps=steps, sampler=sampler, generator=gen(3))
    c = model.refine(x_hat, x_prev, steps=steps, sampler=sampler, generator=gen(4))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_full_count_equals_ddpm(model):
    """The few-step options with the full step count are the DDPM sampler.

    * ``ddpm`` with ``steps=T`` is the same scheduler on the same timesteps: bit-identical.
    * ``ddim`` with ``eta=1`` and ``steps=T`` has DDPM's posterior mean and variance (algebraically the
      same formula, computed in another order) and draws the same noise from the generator (one extra
      draw at the last step, scaled by a zero variance), so the two agree to float32 rounding: at most a
      few ulps of values in [0, 1] per step, accumulated over T=50 steps -> 1e-5 (measured ~1e-6).
    * ``ddim`` with ``eta=0`` is a different (deterministic) sampler: it is only checked to visit every
      train timestep in order.
    """
    T = model.config.num_train_timesteps
    _, x_hat, x_prev = window(2, model.config.delta)
    full, ts_full = model.refine(x_hat, x_prev, sampler="ddpm", generator=gen(5), return_timesteps=True)
    assert ts_full == list(range(T - 1, -1, -1))
    same = model.refine(x_hat, x_prev, steps=T, sampler="ddpm", generator=gen(5))
    assert torch.equal(full, same)
    ddim1 = model.refine(x_hat, x_prev, steps=T, sampler="ddim", eta=1.0, generator=gen(5))
    assert (ddim1 - full).abs().max() <= 1e-5
    _, ts0 = model.refine(x_hat, x_prev, steps=T, sampler="ddim", generator=gen(5), return_timesteps=True)
    assert ts0 == ts_full
    _, ts5 = model.refine(x_hat, x_prev, steps=5, sampler="ddim", generator=gen(5), return_timesteps=True)
    assert ts5 == [49, 39, 29, 19, 9]
    _, ts_first = model.refine(x_hat, x_prev, sampler="ddpm", generator=gen(5), return_timesteps=True, max_steps=3)
    assert ts_first == ts_full[:3]                               # the benchmark's truncated full chain


def test_windows_condition_on_last_observation(model):
    d = model.config.delta
    g = gen(9)
    x_hat = torch.rand(1, 2 * d, S, S, generator=g)
    last = (torch.rand(1, S, S, generator=g) > 0.5).float()
    seen = []
    handle = model.unet.register_forward_hook(lambda mod, args, out: seen.append(args[0][:, 2, 0].clone()))
    try:
        out = model.refine_sequence(x_hat, last, steps=3, sampler="ddim", generator=gen(2))
    finally:
        handle.remove()
    assert len(seen) == 6                                        # 2 windows x 3 steps
    for call in seen[:3]:                                        # window 1: the real last observation
        assert torch.equal(call, last * 2 - 1)
    for call in seen[3:]:                                        # window 2: window 1's refined last frame
        torch.testing.assert_close(call, out[:, d - 1] * 2 - 1)
    other = model.refine_sequence(x_hat, 1 - last, steps=3, sampler="ddim", generator=gen(2))
    assert not torch.allclose(other[:, :d], out[:, :d])


def test_the_docs_example_runs():
    import re
    from pathlib import Path
    text = (Path(__file__).resolve().parents[1] / "docs" / "diffusion.md").read_text()
    code = re.findall(r"```python\n(.*?)```", text, re.S)[0]      # the refinement example (training needs a run)
    exec(compile(code, "docs/diffusion.md", "exec"), {})


def test_temporal_convs_run_as_2d_convs_with_the_same_result():
    """diffusers' (3, 1, 1) Conv3d layers are swapped for TimeConv3d: same parameters, same output."""
    from lopr_models.models.diffusion_unet import TimeConv3d

    conv = torch.nn.Conv3d(4, 6, (3, 1, 1), padding=(1, 0, 0))
    fast = TimeConv3d.like(conv)
    x = torch.randn(2, 4, 5, 3, 7)
    assert torch.allclose(conv(x), fast(x), atol=1e-6) and fast.state_dict().keys() == conv.state_dict().keys()
    dec = DiffusionDecoder(DiffusionDecoderConfig.tiny())
    assert not any(type(m) is torch.nn.Conv3d for m in dec.modules())
    assert sum(isinstance(m, TimeConv3d) for m in dec.modules()) > 0
    with pytest.raises(ValueError, match="not a plain temporal convolution"):
        TimeConv3d.like(torch.nn.Conv3d(4, 4, 3))


def test_patch_size_folds_cells_into_channels():
    """patch_size p: the UNet runs on H / p; frames must divide by p * 2 ** (levels - 1)."""
    cfg = dataclasses.replace(DiffusionDecoderConfig.tiny(), patch_size=2)
    dec = DiffusionDecoder(cfg).eval()
    x_true, x_hat, x_prev = window(1, cfg.delta)
    assert dec.unet.conv_in.in_channels == 3 * 4 and dec.unet.conv_out.out_channels == 4
    out = dec.refine(x_hat, x_prev, steps=2, sampler="ddim", generator=gen(0))
    assert out.shape == x_hat.shape
    loss = dec.training_loss(x_true, x_hat, x_prev, gen(1))["loss"]
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="divisible by 4"):
        dec.unet(torch.randn(1, 3, cfg.delta, 6, 6), 0)
    with pytest.raises(ValueError, match="patch_size >= 1"):
        DiffusionDecoderConfig(patch_size=0)


def test_speed_benchmark_json_at_tiny_size():
    """benchmarks/diffusion.py's figures, in process at the tests' size: every key the issue names, the
    full chain timed end to end or scaled from its first steps (--max-seconds 0)."""
    import importlib.util
    import sys
    from pathlib import Path

    bench_dir = Path(__file__).resolve().parents[1] / "benchmarks"
    sys.path.insert(0, str(bench_dir))
    try:
        spec = importlib.util.spec_from_file_location("diffusion_benchmark", bench_dir / "diffusion.py")
        bench = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(bench)
        out = bench.main(["--json", "--size", "tiny", "--few-steps", "2", "--threads", "1", "--device", "cpu",
                          "--max-seconds", "0", "--full-timed-steps", "2"])
    finally:
        sys.path.remove(str(bench_dir))
    for k in ("full_steps", "full_hz", "few_steps", "few_hz", "speedup", "peak_memory_mb", "gflop", "matmul_gflops",
              "bound_hz"):
        assert isinstance(out[k], (int, float)) and out[k] > 0, k
    assert out["full_steps"] == DiffusionDecoderConfig.tiny().num_train_timesteps and out["few_steps"] == 2
    assert out["full_extrapolated"] is True and out["gflop"] == pytest.approx(2 * out["results"]["cpu"]["step_gflop"])
    assert out["speedup"] > 3                     # 50 steps against 2: about 25x, timing noise aside
