"""A forecast refined by the diffusion decoder through a model spec (``RUN::diffusion=DEC&...``): the
spec parses without building, the wrapper keeps the inner model's shapes, its samples are reproducible
for a seed, and bad options fail in one line."""
from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

from lopr_models import checkpoint as CK  # noqa: E402
from lopr_models.models.diffusion_decoder import DiffusionDecoder, DiffusionDecoderConfig  # noqa: E402
from lopr_models.models.refined import DiffusionRefined, parse_refinement  # noqa: E402


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def decoder_dir(tmp_path_factory):
    torch.manual_seed(0)
    return CK.save_checkpoint(DiffusionDecoder(DiffusionDecoderConfig.tiny()), tmp_path_factory.mktemp("dec") / "ck")


def test_a_refined_spec_forecasts_k_reproducible_samples_of_the_inner_shape(decoder_dir):
    spec = f"prednet_tiny::diffusion={decoder_dir}&sampler=ddim&steps=3"
    label, source = CK.describe_model(spec)
    assert label == "prednet_tiny+diffusion:ddim-3" and source.startswith("prednet_tiny::")
    m = CK.load_model(spec)
    assert isinstance(m, DiffusionRefined) and m.model_label == label and m.is_stochastic
    x = torch.rand(1, 5, 32, 32)
    with torch.inference_mode():
        a = m.predict(x, 6, num_samples=2, generator=torch.Generator().manual_seed(1))
        b = m.predict(x, 6, num_samples=2, generator=torch.Generator().manual_seed(1))
        plain = m.inner.predict(x, 6, num_samples=2)
    assert a.shape == plain.shape == (1, 2, 6, 32, 32) and torch.equal(a, b)
    assert not torch.equal(a[:, 0], a[:, 1])              # the noise differs per sample of a deterministic model
    assert not torch.allclose(a, plain) and 0 <= float(a.min()) and float(a.max()) <= 1


def test_the_refinement_options_and_their_errors(decoder_dir):
    cfg = parse_refinement(f"diffusion={decoder_dir}&sampler=ddpm&steps=all")
    assert cfg.sampler == "ddpm" and cfg.steps is None
    assert parse_refinement("diffusion=x").steps == 10 and parse_refinement("diffusion=x").sampler == "ddim"
    with pytest.raises(ValueError, match="model option 'samples=3'"):
        parse_refinement("diffusion=x&samples=3")
    with pytest.raises(ValueError, match="need diffusion=DECODER_RUN"):
        parse_refinement("sampler=ddim")
    with pytest.raises(ValueError, match="ddim sampler needs steps"):
        parse_refinement("diffusion=x&steps=all")
    with pytest.raises(FileNotFoundError, match="diffusion decoder /nowhere does not exist"):
        CK.describe_model("prednet_tiny::diffusion=/nowhere")
    with pytest.raises(ValueError, match="not a diffusion decoder"):
        CK.load_model(f"prednet_tiny::diffusion={CK.save_checkpoint(CK.load_model('prednet_tiny'), decoder_dir.parent / 'p')}")


@pytest.mark.parametrize("command", ["eval", "predict"])
def test_a_missing_diffusers_is_a_one_line_error(command, decoder_dir, synth_store, tmp_path):
    """Without the 'diffusion' extra, a refined spec fails before any data is read, in one line that
    names the extra (not an internal error with a traceback)."""
    import subprocess
    import sys

    spec = f"fixed_frame::diffusion={decoder_dir}&sampler=ddim&steps=2"
    args = (["eval", "--data", str(synth_store), "--models", spec, "--out", str(tmp_path / "ev")] if command == "eval"
            else ["predict", "--data", str(synth_store), "--scene", "any", "--model", spec, "--out", str(tmp_path / "p.gif")])
    code = ("import sys; sys.modules['diffusers'] = None; sys.argv = ['lopr'] + sys.argv[1:]; "
            "from lopr_models.cli import main; main()")
    r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert "pip install 'ogmkit[diffusion]'" in r.stderr


def test_spec_options_come_from_one_table_in_any_order_and_unknown_ones_are_named(decoder_dir):
    from lopr_models.checkpoint import describe_model
    from lopr_models.spec_options import SPEC_OPTIONS

    assert set(SPEC_OPTIONS) == {"ego", "decode", "temperature", "diffusion"}
    first = describe_model(f"fixed_frame::diffusion={decoder_dir}&sampler=ddim&steps=5")
    assert describe_model(f"fixed_frame::sampler=ddim&steps=5&diffusion={decoder_dir}")[0] == first[0]
    assert first[0] == "fixed_frame+diffusion:ddim-5"
    assert describe_model("fixed_frame::ego=plan")[0] == "fixed_frame+ego:plan"
    with pytest.raises(ValueError, match="unknown option in 'blur=3'"):
        describe_model("fixed_frame::blur=3")
    with pytest.raises(ValueError, match="more than one option"):
        describe_model("fixed_frame::ego=cv&decode=full")
    with pytest.raises(ValueError, match="model option 'ego=sideways': expected ego=cv"):
        describe_model("fixed_frame::ego=sideways")


def test_the_spec_table_of_the_docs_names_every_option():
    import re
    from pathlib import Path

    from lopr_models.spec_options import SPEC_OPTIONS

    doc = (Path(__file__).resolve().parents[1] / "docs" / "lopr_models.md").read_text()
    table = doc.split("| spec | the model |", 1)[1].split("\n\n", 1)[0]
    assert set(re.findall(r"::(\w+)=", table)) == set(SPEC_OPTIONS) | {"fill"}
