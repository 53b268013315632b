"""lopr_models.registry and the Predictor interface: create / save / load round trips, FixedFrame."""
from __future__ import annotations

import json
import pickle
from dataclasses import dataclass, field

import numpy as np
import pytest
import torch
from torch import nn

from lopr_models import checkpoint as CK, models as MZ, registry as R
from lopr_models.models import Predictor
from lopr_models.models.fixed_frame import FixedFrame, FixedFrameConfig


# ------------------------------------------------------------------------------------------------
# A tiny stochastic model with real parameters, registered only for these tests
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Inner:
    scale: float = 0.1
    tags: tuple[str, ...] = ("a", "b")


@dataclass(frozen=True)
class DummyConfig:
    channels: int = 4
    kernel: tuple[int, int] = (3, 3)
    noise: _Inner = field(default_factory=_Inner)
    name: str | None = None


class DummyModel(Predictor):
    def __init__(self, config: DummyConfig):
        super().__init__(config)
        k = config.kernel
        self.conv = nn.Conv2d(1, config.channels, k, padding=(k[0] // 2, k[1] // 2))
        self.head = nn.Conv2d(config.channels, 1, 1)
        self.register_buffer("offset", torch.tensor(0.25))

    @property
    def is_stochastic(self) -> bool:
        return True

    def _predict(self, observed, horizon, num_samples, conditioning, generator):
        b, _, h, w = observed.shape
        frames = []
        x = observed[:, -1:]
        for _ in range(horizon):
            x = torch.sigmoid(self.head(torch.relu(self.conv(x))) + self.offset)
            frames.append(x)
        mean = torch.cat(frames, 1)[:, None].expand(b, num_samples, horizon, h, w)
        eps = torch.randn(mean.shape, generator=generator, device=observed.device)
        return (mean + self.config.noise.scale * eps).clamp(0, 1)


@pytest.fixture
def dummy():
    R.register_model("test_dummy", config=DummyConfig)(DummyModel)
    R.register_model("test_dummy_wide", config=DummyConfig, channels=16)(DummyModel)
    yield "test_dummy"
    R.unregister_model("test_dummy")
    R.unregister_model("test_dummy_wide")


def _observed(b=2, t=3, h=12, w=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, t, h, w, generator=g)


# ------------------------------------------------------------------------------------------------
# Registry
# ------------------------------------------------------------------------------------------------

def test_fixed_frame_is_registered():
    assert "fixed_frame" in MZ.list_models()
    assert MZ.list_models("fixed_*") == ["fixed_frame"]
    m = MZ.create_model("fixed_frame")
    assert isinstance(m, FixedFrame) and m.config == FixedFrameConfig() and m.registry_name == "fixed_frame"
    assert MZ.get_model_entry("fixed_frame").config_cls is FixedFrameConfig


def test_unknown_model_lists_available(dummy):
    with pytest.raises(KeyError) as e:
        MZ.create_model("no_such_model")
    msg = str(e.value)
    assert "no_such_model" in msg and "fixed_frame" in msg and "test_dummy" in msg
    assert isinstance(e.value, R.UnknownModelError)


def test_config_overrides_and_variants(dummy):
    m = MZ.create_model("test_dummy", channels=8, kernel=(5, 3))
    assert m.config == DummyConfig(channels=8, kernel=(5, 3)) and m.conv.out_channels == 8
    assert MZ.create_model("test_dummy_wide").config.channels == 16          # variant default
    assert MZ.create_model("test_dummy_wide", channels=2).config.channels == 2  # override wins
    m = MZ.create_model("test_dummy", config=DummyConfig(channels=3), kernel=(1, 1))
    assert m.config == DummyConfig(channels=3, kernel=(1, 1))
    with pytest.raises(TypeError, match="unknown config field.*'hidden'"):
        MZ.create_model("test_dummy", hidden=3)
    with pytest.raises(TypeError, match="takes a DummyConfig"):
        MZ.create_model("test_dummy", config=FixedFrameConfig())
    with pytest.raises(Exception):  # frozen
        m.config.channels = 5


def test_register_rejects_bad_configs_and_name_clashes():
    @dataclass
    class Mutable:
        x: int = 1

    with pytest.raises(TypeError, match="frozen"):
        R.register_model("test_mutable", config=Mutable)(DummyModel)
    with pytest.raises(TypeError, match="config"):
        R.register_model("test_noconfig")(type("NoCfg", (nn.Module,), {}))
    with pytest.raises(ValueError, match="already registered"):
        R.register_model("fixed_frame", config=DummyConfig)(DummyModel)
    with pytest.raises(TypeError, match="Module"):
        R.register_model("test_func", config=DummyConfig)(lambda c: c)
    assert "test_mutable" not in MZ.list_models()
    with pytest.raises(TypeError, match="frozen"):
        FixedFrame(Mutable())


# ------------------------------------------------------------------------------------------------
# Predictor interface and FixedFrame
# ------------------------------------------------------------------------------------------------

def test_fixed_frame_predict():
    m = MZ.create_model("fixed_frame")
    obs = _observed()
    out = m.predict(obs, horizon=5, num_samples=3)
    assert out.shape == (2, 3, 5, 12, 10) and out.dtype == obs.dtype
    assert torch.equal(out, obs[:, -1][:, None, None].expand_as(out))
    assert not m.is_stochastic and len(list(m.parameters())) == 0 and m.state_dict() == {}
    out[0, 0, 0, 0, 0] = 7.0  # a fresh tensor, not a view of the input
    assert obs[0, -1, 0, 0] != 7.0
    assert m(obs, 2).shape == (2, 1, 2, 12, 10)  # forward == predict, K defaults to 1
    assert m.to("cpu").device == torch.device("cpu")
    assert m.predict(obs.double(), 1).dtype == torch.float64


@pytest.mark.parametrize("bad,match", [
    (lambda o: o[0], "shape"),
    (lambda o: o.to(torch.int64), "floating"),
    (lambda o: o * 2, r"\[0, 1\]"),
    (lambda o: o[:, :0], "at least one"),
])
def test_predict_validates_input(bad, match):
    m = FixedFrame(FixedFrameConfig())
    with pytest.raises((ValueError, TypeError), match=match):
        m.predict(bad(_observed()), 3)


def test_predict_validates_horizon_and_samples():
    m = FixedFrame(FixedFrameConfig())
    for kw in ({"horizon": 0}, {"horizon": 2.5}, {"horizon": 2, "num_samples": 0}):
        with pytest.raises(ValueError):
            m.predict(_observed(), **kw)


def test_stochastic_dummy_uses_generator(dummy):
    m = MZ.create_model("test_dummy")
    obs = _observed()
    a = m.predict(obs, 4, 3, generator=torch.Generator().manual_seed(1))
    b = m.predict(obs, 4, 3, generator=torch.Generator().manual_seed(1))
    c = m.predict(obs, 4, 3, generator=torch.Generator().manual_seed(2))
    assert m.is_stochastic and a.shape == (2, 3, 4, 12, 10)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert not torch.equal(a[:, 0], a[:, 1])  # samples differ


# ------------------------------------------------------------------------------------------------
# Checkpoints
# ------------------------------------------------------------------------------------------------

def test_fixed_frame_checkpoint_round_trip(tmp_path):
    m = MZ.create_model("fixed_frame")
    d = CK.save_checkpoint(m, tmp_path / "ff")
    assert sorted(p.name for p in d.iterdir()) == ["config.json", "model.safetensors"]
    meta = json.loads((d / "config.json").read_text())
    assert meta["model"] == "fixed_frame" and meta["config"] == {}
    assert meta["format"] == CK.FORMAT and meta["format_version"] == CK.FORMAT_VERSION
    m2 = CK.load_checkpoint(d)
    assert isinstance(m2, FixedFrame) and m2.config == m.config and not m2.training
    obs = _observed()
    assert torch.equal(m2.predict(obs, 3, 2), m.predict(obs, 3, 2))
    assert CK.load_training_state(d) is None


def test_dummy_checkpoint_round_trip(tmp_path, dummy):
    torch.manual_seed(0)
    cfg = dict(channels=6, kernel=(3, 5), noise=_Inner(scale=0.05, tags=("x",)), name="run-1")
    m = MZ.create_model("test_dummy", **cfg)
    with torch.no_grad():
        m.offset.fill_(-0.5)  # buffers travel too
    d = CK.save_checkpoint(m, tmp_path / "ckpt")
    m2 = CK.load_checkpoint(d)
    assert type(m2) is DummyModel and m2.registry_name == "test_dummy"
    assert m2.config == m.config and isinstance(m2.config.kernel, tuple)
    assert isinstance(m2.config.noise, _Inner) and m2.config.noise.tags == ("x",)
    sd, sd2 = m.state_dict(), m2.state_dict()
    assert sd.keys() == sd2.keys() and all(torch.equal(sd[k], sd2[k]) for k in sd)
    obs = _observed(seed=3)
    out = m.predict(obs, 3, 2, generator=torch.Generator().manual_seed(9))
    out2 = m2.predict(obs, 3, 2, generator=torch.Generator().manual_seed(9))
    assert torch.equal(out, out2)
    # a variant name is kept, so the variant's defaults need not be re-applied on load
    w = MZ.create_model("test_dummy_wide")
    assert CK.load_checkpoint(CK.save_checkpoint(w, tmp_path / "wide")).config.channels == 16


def test_training_state_round_trip_weights_only(tmp_path, dummy):
    m = MZ.create_model("test_dummy")
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    loss = m.predict(_observed(), 2).mean()
    loss.backward()
    opt.step()
    state = {"step": 12, "epoch": 1, "lr": 1e-3, "optimizer": opt.state_dict(),
             "rng": torch.get_rng_state(), "history": [0.5, 0.25], "note": "ok", "best": None}
    d = CK.save_checkpoint(m, tmp_path / "c", training_state=state)
    assert (d / "training_state.pt").is_file()
    back = CK.load_training_state(d)
    assert back["step"] == 12 and back["history"] == [0.5, 0.25] and back["best"] is None
    assert torch.equal(back["rng"], state["rng"])
    opt2 = torch.optim.Adam(CK.load_checkpoint(d).parameters(), lr=1e-3)
    opt2.load_state_dict(back["optimizer"])  # a real optimizer state comes back usable
    # saving again without a training state removes the stale file
    CK.save_checkpoint(m, d)
    assert CK.load_training_state(d) is None and not (d / "training_state.pt").exists()
    # objects that weights_only loading would refuse are refused when saving
    with pytest.raises(TypeError, match="numpy"):
        CK.save_checkpoint(m, tmp_path / "np", training_state={"x": np.zeros(3)})
    with pytest.raises(TypeError, match="must be a dict"):
        CK.save_checkpoint(m, tmp_path / "list", training_state=[1, 2])


class _Evil:
    def __reduce__(self):
        return (print, ("arbitrary code ran",))


def test_loading_never_unpickles_arbitrary_objects(tmp_path, dummy):
    d = CK.save_checkpoint(MZ.create_model("test_dummy"), tmp_path / "c")
    torch.save({"x": _Evil()}, d / "training_state.pt")  # tampered
    with pytest.raises(pickle.UnpicklingError):
        CK.load_training_state(d)


def test_legacy_torch_weights_checkpoint_still_loads(tmp_path, dummy):
    """Checkpoints written when safetensors was optional hold ``model.pt`` (a weights_only state dict)."""
    m = MZ.create_model("test_dummy", channels=2)
    d = CK.save_checkpoint(m, tmp_path / "pt")
    (d / "model.safetensors").unlink()
    torch.save(m.state_dict(), d / "model.pt")
    meta = json.loads((d / "config.json").read_text())
    (d / "config.json").write_text(json.dumps({**meta, "weights": "model.pt"}))
    m2 = CK.load_checkpoint(d)
    assert all(torch.equal(a, b) for a, b in zip(m.state_dict().values(), m2.state_dict().values()))


def test_checkpoint_errors(tmp_path, dummy):
    with pytest.raises(FileNotFoundError):
        CK.load_checkpoint(tmp_path / "missing")
    d = CK.save_checkpoint(MZ.create_model("test_dummy"), tmp_path / "c")
    meta = json.loads((d / "config.json").read_text())
    # a config saved before a field existed loads with that field's default
    del meta["config"]["name"]
    (d / "config.json").write_text(json.dumps(meta))
    assert CK.load_checkpoint(d).config.name is None
    meta["format_version"] = CK.FORMAT_VERSION + 1
    (d / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format version"):
        CK.load_checkpoint(d)
    meta["format_version"] = CK.FORMAT_VERSION
    meta["model"] = "gone_model"
    (d / "config.json").write_text(json.dumps(meta))
    with pytest.raises(KeyError, match="available models"):
        CK.load_checkpoint(d)
    meta["model"] = "test_dummy"
    meta["config"]["bogus"] = 1
    (d / "config.json").write_text(json.dumps(meta))
    with pytest.raises(TypeError, match="bogus"):
        CK.load_checkpoint(d)
    # weights that do not fit the config are refused (strict loading)
    CK.save_checkpoint(MZ.create_model("test_dummy", channels=2), tmp_path / "small")
    meta = json.loads((tmp_path / "small" / "config.json").read_text())
    meta["config"]["channels"] = 3
    (tmp_path / "small" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(RuntimeError):
        CK.load_checkpoint(tmp_path / "small")
    # an unregistered model class cannot be saved
    with pytest.raises(ValueError, match="not a registered"):
        CK.save_checkpoint(nn.Linear(2, 2), tmp_path / "lin")
