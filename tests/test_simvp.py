"""SimVP v2 (gSTA): OpenSTL's Moving-MNIST parameter count, shapes and roll-out to 30, determinism,
and a tiny model that overfits four windows of the synthetic store."""
from __future__ import annotations

import pytest
import torch

from lopr_models import create_model, list_models
from lopr_models.models.simvp import SimVP, SimVPConfig

OPENSTL_MMNIST_PARAMS = 46.8e6      #: OpenSTL model zoo, Moving MNIST, "SimVP+gSTA-S" (docs/baselines.md)


def test_the_moving_mnist_configuration_has_openstls_parameter_count():
    m = SimVP(SimVPConfig.mmnist())
    n = sum(p.numel() for p in m.parameters())
    assert abs(n - OPENSTL_MMNIST_PARAMS) / OPENSTL_MMNIST_PARAMS < 0.02, n
    with torch.no_grad():
        assert m.eval().step_logits(torch.rand(1, 10, 1, 64, 64)).shape == (1, 10, 1, 64, 64)


def test_registered_shapes_and_rollout_to_30():
    assert {"simvp", "simvp_tiny"} <= set(list_models())
    m = create_model("simvp_tiny").eval()
    x = torch.rand(2, 5, 128, 128)
    with torch.inference_mode():
        out15, out30 = m.predict(x, 15, num_samples=3), m.predict(x, 30)
    assert out15.shape == (2, 3, 15, 128, 128) and out30.shape == (2, 1, 30, 128, 128)
    assert torch.equal(out15[:, 0], out15[:, 2]) and torch.equal(out30[:, 0, :15], out15[:, 0])
    assert float(out30.min()) >= 0 and float(out30.max()) <= 1
    with pytest.raises(ValueError, match="built for 5 observed frames"):
        m.predict(x[:, :3], 5)


def test_a_fixed_seed_gives_the_same_model_and_forecast():
    torch.manual_seed(3)
    a = create_model("simvp_tiny").eval()
    torch.manual_seed(3)
    b = create_model("simvp_tiny").eval()
    x = torch.rand(1, 5, 32, 32)
    with torch.inference_mode():
        assert torch.equal(a.predict(x, 10), b.predict(x, 10))


def test_a_tiny_simvp_overfits_four_windows(synth_store):
    from lopr_models.data import OGMSequenceDataset
    ds = OGMSequenceDataset(synth_store, observed=5, future=15, rate_hz=10.0)
    ogm = torch.stack([torch.as_tensor(ds[i]["ogm"]) for i in range(4)])[:, :, 48:80, 48:80]   # 32 x 32 crops
    obs, target = ogm[:, :5], ogm[:, 5:]
    torch.manual_seed(0)
    m = create_model("simvp_tiny")
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    losses = []
    for _ in range(150):                          # about 40 steps reach it; stop there
        loss = torch.nn.functional.mse_loss(torch.sigmoid(m.rollout_logits(obs, 15)), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if losses[-1] < losses[0] / 10:
            break
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1], len(losses))


def test_a_checkpoint_round_trip_gives_the_same_forecast(tmp_path):
    from lopr_models import checkpoint as CK
    torch.manual_seed(1)
    m = create_model("simvp_tiny").eval()
    loaded = CK.load_checkpoint(CK.save_checkpoint(m, tmp_path / "ckpt")).eval()
    assert isinstance(loaded, SimVP) and loaded.config == m.config
    x = torch.rand(1, 5, 32, 32)
    with torch.inference_mode():
        assert torch.equal(m.predict(x, 7), loaded.predict(x, 7))
