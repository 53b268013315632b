"""lopr_models.evaluate and ``lopr eval``: the Table 2 layout on the synthetic store."""
from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from lopr_models import metrics as M
from lopr_models.cli import app
from lopr_models.data import OGMSequenceDataset
from lopr_models.evaluation import evaluate, measure_memory, measure_speed, paired_difference, write_results
from lopr_models.models import Predictor
from lopr_models import create_model, save_checkpoint

runner = CliRunner()


@dataclass(frozen=True)
class _NoisyConfig:
    scale: float = 0.2


class _Noisy(Predictor):
    """Stochastic: sample k is the last frame plus uniform noise of width k * scale, so sample 0 is the
    fixed-frame forecast and best of K must pick it (not registered; passed as a (label, model) pair)."""

    @property
    def is_stochastic(self) -> bool:
        return True

    def _predict(self, observed, horizon, num_samples, conditioning, generator):
        b, _, h, w = observed.shape
        last = observed[:, -1][:, None, None].expand(b, num_samples, horizon, h, w)
        eps = torch.rand(last.shape, generator=generator, device=observed.device) - 0.5
        width = self.config.scale * torch.arange(num_samples, dtype=last.dtype).view(1, -1, 1, 1, 1)
        return (last + width * eps).clamp(0, 1)


def _flat(output: str) -> str:
    """CLI output without rich's box drawing and line wrapping."""
    return re.sub(r"[\s│╭╮╰╯─]+", " ", output)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def test_lopr_eval_fixed_frame(synth_store, tmp_path):
    ckpt = save_checkpoint(create_model("fixed_frame"), tmp_path / "ckpt-ff")
    out = tmp_path / "results"
    res = runner.invoke(app, ["eval", "--data", str(synth_store), "--split", "train",
                              "--models", f"fixed_frame,{ckpt}", "--horizons", "15,30", "--samples", "10",
                              "--out", str(out), "--gifs", "1", "--speed-runs", "3", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    md = (out / "results.md").read_text()
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    head = _cells(lines[0])
    assert head == ["Model", "K", "IS 5→15", "IS 5→30", "IS_recon", "Hz", "Memory (MB)", "MSE 5→15", "SSIM 5→15",
                    "F1 5→15"]
    rows = [_cells(ln) for ln in lines[2:]]
    assert [r[0] for r in rows] == ["fixed_frame", "fixed_frame:ckpt-ff"]
    for r in rows:
        assert r[1] == "1"                                   # deterministic: one sample
        m = re.fullmatch(r"([0-9.]+) ± ([0-9.]+)", r[2])
        assert m and float(m.group(1)) > 0 and math.isfinite(float(m.group(2)))
        assert r[3].startswith("n/a")                        # 5 -> 30 needs 69 frames, the scenes have 60
        assert r[4] == "—"                                   # fixed frame has no latent space
        assert float(r[5]) > 0 and float(r[6]) > 0
        for cell in r[7:]:
            assert re.fullmatch(r"[0-9.]+ ± [0-9.]+", cell), cell
    assert rows[0][2] == rows[1][2]                           # the checkpoint is the same model
    assert "no window of 5 + 30 frames at 10 Hz" in md

    with open(out / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 2
    for col in ("model", "K", "hz", "memory_mb", "n_5_15", "is_5_15_mean", "is_5_15_sem", "mse_5_15_mean",
                "ssim_5_15_mean", "f1_5_15_mean", "n_5_30", "is_5_30_mean", "note_5_30"):
        assert col in table[0]
    r = table[0]
    assert r["model"] == "fixed_frame" and r["K"] == "1" and r["n_5_15"] == "22" and r["n_5_30"] == "0"
    for col in ("hz", "memory_mb", "is_5_15_mean", "is_5_15_sem", "mse_5_15_mean", "ssim_5_15_mean", "f1_5_15_mean"):
        assert math.isfinite(float(r[col])), col
    assert float(r["is_5_15_mean"]) > 0 and 0 < float(r["ssim_5_15_mean"]) <= 1
    assert r["is_5_30_mean"] == "" and "no window" in r["note_5_30"]
    gifs = sorted((out / "gifs").glob("*.gif"))
    assert len(gifs) == 2 and all(g.stat().st_size > 1000 for g in gifs)
    assert (out / "results.json").is_file()


def test_values_match_direct_computation(synth_store, tmp_path):
    """Fixed frame IS / MSE of the harness = the metrics applied by hand to the same windows."""
    model = create_model("fixed_frame")
    res = evaluate(synth_store, "train", [("ff", model)], horizons=(15,), max_sequences=3, samples=10)
    hm = res[0].horizons[15]
    assert hm.n_sequences == 3 and res[0].samples == 1
    ds = OGMSequenceDataset(synth_store, split="train", future=15)
    idx = np.unique(np.linspace(0, len(ds) - 1, 3).round().astype(int))
    per_seq, per_mse, tc, tc_true = [], [], [], []
    for i in idx:
        x = ds[int(i)]["ogm"].numpy()
        pred = np.repeat(x[4:5], 15, axis=0)
        per_seq.append(M.image_similarity(pred, x[5:]).mean())
        per_mse.append(M.mse(pred, x[5:]).mean())
        tc.append(M.image_similarity(x[4], x[4]))                  # a frozen forecast: every pair is (x4, x4)
        tc_true.append(M.image_similarity(x[6:], x[5:-1]).mean())
    mean, sem = M.summarize(np.array(per_seq))
    assert hm.is_mean == pytest.approx(mean) and hm.is_sem == pytest.approx(sem)
    assert hm.mse_mean == pytest.approx(np.mean(per_mse))
    assert len(hm.is_curve_mean) == 15
    assert hm.is_per_sequence == pytest.approx(per_seq)
    assert hm.tc_mean == pytest.approx(np.mean(tc)) and hm.tc_true_mean == pytest.approx(np.mean(tc_true))
    assert hm.tc_true_mean > hm.tc_mean        # the truth moves, the fixed frame does not


def test_paired_difference_compares_window_by_window(synth_store):
    """Two models of one call are scored on the same windows: the paired difference is the mean of
    the per-window differences, with its own standard error, and a model against itself is 0."""
    noisy = _Noisy(_NoisyConfig())
    res = evaluate(synth_store, "train", [("ff", create_model("fixed_frame")), ("noisy", noisy)], horizons=(15,),
                   samples=3, max_sequences=4, speed_runs=1)
    a, b = res[1].horizons[15], res[0].horizons[15]
    d = paired_difference(a, b)
    diff = np.array(a.is_per_sequence) - np.array(b.is_per_sequence)
    assert d["n"] == 4 and d["mean"] == pytest.approx(a.is_mean - b.is_mean)
    assert d["sem"] == pytest.approx(diff.std(ddof=1) / 2) and d["wins"] == int((diff < 0).sum())
    from lopr_models.evaluation.harness import clustered_sem

    scenes = a.scene_per_sequence
    assert len(scenes) == 4 and scenes == b.scene_per_sequence and all(isinstance(v, str) for v in scenes)
    assert d["n_scenes"] == len(set(scenes))
    assert d["sem_scene"] == pytest.approx(clustered_sem(diff, scenes), nan_ok=True)
    same = paired_difference(b, b)
    assert (same["mean"], same["sem"], same["wins"], same["n"]) == (0.0, 0.0, 0, 4)
    short = res[0].horizons[15].__class__(15, 5, is_per_sequence=[1.0])
    with pytest.raises(ValueError, match="same windows"):
        paired_difference(a, short)


def test_the_scene_clustered_standard_error():
    """One window per scene gives the plain standard error; two identical windows per scene give the
    plain standard error of one window per scene (the copies add no information), not a smaller one."""
    from lopr_models.evaluation.harness import clustered_sem

    x = np.array([1.0, -2.0, 0.5, 3.0, -1.0])
    plain = x.std(ddof=1) / np.sqrt(x.size)
    assert clustered_sem(x, list("abcde")) == pytest.approx(plain)
    twice = np.repeat(x, 2)
    assert twice.std(ddof=1) / np.sqrt(twice.size) < 0.8 * plain
    assert clustered_sem(twice, np.repeat(list("abcde"), 2)) == pytest.approx(plain)
    assert np.isnan(clustered_sem(x, ["a"] * 5))


def test_stochastic_best_of_k(synth_store, tmp_path):
    noisy = _Noisy(_NoisyConfig())
    res = evaluate(synth_store, "train", [("noisy", noisy)], horizons=(15, 30), samples=4, max_sequences=4, gifs=1,
                   out=tmp_path, speed_runs=2)
    r = res[0]
    assert r.samples == 4 and r.stochastic
    assert r.horizons[15].n_sequences == 4 and r.horizons[30].n_sequences == 0 and r.horizons[30].note
    # the same by hand: one batch of the 4 windows, the same generator seed
    ds = OGMSequenceDataset(synth_store, split="train", future=15)
    idx = np.unique(np.linspace(0, len(ds) - 1, 4).round().astype(int))
    x = torch.stack([ds[int(i)]["ogm"] for i in idx])
    pred = noisy.predict(x[:, :5], 15, 4, generator=torch.Generator().manual_seed(0)).numpy()
    is_bkt = M.image_similarity(pred, x[:, None, 5:].numpy())
    best, choice = M.best_of_k(is_bkt)
    assert r.horizons[15].is_mean == pytest.approx(best.mean(axis=1).mean())
    assert (best.mean(axis=1) <= is_bkt.mean(axis=2).min(axis=1) + 1e-12).all()
    chosen = pred[np.arange(4), choice]
    assert r.horizons[15].mse_mean == pytest.approx(M.mse(chosen, x[:, 5:].numpy()).mean())
    assert len(r.gifs) == 1
    paths = write_results(res, tmp_path, [15, 30], meta=dict(store="s", split="train"))
    assert "| noisy | 4 |" in paths["md"].read_text()


def test_speed_and_memory():
    model = create_model("fixed_frame")
    x = torch.rand(1, 5, 64, 64)
    s = measure_speed(model, x, horizon=15, runs=3, warmup=1, warmup_s=0.0)
    assert s["hz"] > 0 and s["runs"] == 3
    m = measure_memory(model, x, horizon=15)
    if math.isfinite(m["memory_mb"]):
        # at least the input; the (15, 64, 64) float32 output is 0.23 MiB
        assert m["memory_mb"] >= x.numel() * 4 / 2**20


@pytest.mark.parametrize("args, message", [
    (["--models", "no_such_model"], "unknown model 'no_such_model'"),
    (["--split", "nope"], "unknown split 'nope'"),
    (["--split", "val"], "names none"),
    (["--horizons", "15,x"], "comma-separated integers"),
])
def test_lopr_eval_errors(synth_store, tmp_path, args, message):
    base = {"--data": str(synth_store), "--split": "train", "--models": "fixed_frame", "--out": str(tmp_path)}
    for k, v in zip(args[::2], args[1::2]):
        base[k] = v
    res = runner.invoke(app, ["eval", *[x for kv in base.items() for x in kv], "--gifs", "0"])
    assert res.exit_code == 2, res.output
    assert message in _flat(res.output), res.output


def test_lopr_eval_bad_store(tmp_path):
    res = runner.invoke(app, ["eval", "--data", str(tmp_path / "missing.zarr"), "--models", "fixed_frame",
                              "--out", str(tmp_path)])
    assert res.exit_code == 2 and "missing.zarr does not exist" in _flat(res.output)
    (tmp_path / "empty.zarr").mkdir()
    res = runner.invoke(app, ["eval", "--data", str(tmp_path / "empty.zarr"), "--models", "fixed_frame",
                              "--out", str(tmp_path)])
    assert res.exit_code == 2 and "not a Zarr store" in _flat(res.output)


def test_is_recon_column_for_models_with_a_latent_space(synth_store, tmp_path):
    """A LOPR model (untrained, tiny) decodes through its VAE-GAN: lopr eval reports its IS_recon."""
    import csv as _csv
    from pathlib import Path as _Path

    from conftest import tiny_vaegan_config
    from lopr_models.evaluation import evaluate, write_results
    from lopr_models.models.lopr import LOPRConfig
    from lopr_models import create_model
    from lopr_models.training.lopr import load_lopr_config

    # the tiny config with the tiny VAE-GAN (the paper-size one took 100 s here)
    fields, _, _ = load_lopr_config(_Path(__file__).resolve().parents[1] / "configs" / "lopr_tiny.json")
    model = create_model("lopr_deterministic",
                         config=LOPRConfig(**{**fields, "stochastic": False}, vaegan=tiny_vaegan_config()))
    assert model.config.vaegan.base_channels == tiny_vaegan_config().base_channels
    res = evaluate(synth_store, None, ["fixed_frame", ("lopr_tiny", model)], horizons=(15,), samples=1,
                   max_sequences=4, speed_runs=2, recon_frames=20)
    fixed, lopr = res
    assert fixed.is_recon != fixed.is_recon                       # NaN: no latent space
    assert lopr.is_recon > 0 and lopr.is_recon_sem >= 0
    paths = write_results(res, tmp_path, (15,))
    table = paths["md"].read_text() if hasattr(paths["md"], "read_text") else open(paths["md"]).read()
    assert "IS_recon" in table
    rows = list(_csv.DictReader(open(paths["csv"])))
    assert rows[0]["is_recon"] == "" and float(rows[1]["is_recon"]) > 0


def test_an_interrupted_evaluation_resumes_after_its_last_batch(synth_store, tmp_path):
    """Killed on its third batch, the evaluation resumes after the second (OUT/.eval_progress) and
    gives what an uninterrupted run gives, the stochastic model's samples included; the progress is
    removed at the end, and another evaluation in the same folder starts over."""
    kw = dict(horizons=(15,), samples=3, max_sequences=6, batch_size=2, speed_runs=1, recon_frames=None, gifs=1)
    whole = evaluate(synth_store, "train", [("noisy", _Noisy(_NoisyConfig()))], out=tmp_path / "a", **kw)[0]
    assert whole.horizons[15].n_sequences == 6

    def interrupted(out, **changes):
        noisy, calls = _Noisy(_NoisyConfig()), []
        real = noisy.predict

        def dies_on_the_third_batch(*a, **k):
            calls.append(1)
            if len(calls) == 3:
                raise KeyboardInterrupt
            return real(*a, **k)
        noisy.predict = dies_on_the_third_batch
        with pytest.raises(KeyboardInterrupt):
            evaluate(synth_store, "train", [("noisy", noisy)], out=out, **{**kw, **changes})
        del noisy.predict
        return noisy

    noisy = interrupted(tmp_path / "b")
    said = []
    resumed = evaluate(synth_store, "train", [("noisy", noisy)], out=tmp_path / "b", progress=said.append, **kw)[0]
    assert any("resuming after 4 of 6 windows" in m for m in said), said
    assert resumed.horizons[15].is_per_sequence == whole.horizons[15].is_per_sequence
    assert resumed.horizons[15].mse_mean == whole.horizons[15].mse_mean and len(resumed.gifs) == 1
    assert not (tmp_path / "b" / ".eval_progress").exists()
    noisy = interrupted(tmp_path / "c")
    said = []
    evaluate(synth_store, "train", [("noisy", noisy)], out=tmp_path / "c", progress=said.append, **{**kw, "samples": 2})
    assert not any("resuming" in m for m in said)


def test_scene_errors_are_rebuilt_for_an_evaluation_written_before_scenes_were_recorded(synth_store, tmp_path):
    """A results.json without the windows' scenes (written by an older harness): the report recovers
    them from the store, since the harness scores evenly spaced windows, and gets the same error."""
    import json

    from lopr_models.recipes.scenes import with_scene_errors

    res = evaluate(synth_store, None, [("ff", "fixed_frame"), ("noisy", _Noisy(_NoisyConfig()))], horizons=(5,),
                   samples=2, max_sequences=6, speed_runs=1)
    write_results(res, tmp_path, (5,), meta={"store": str(synth_store), "split": "all"})
    new = {"a": "noisy", "b": "ff", "horizon": 5, **paired_difference(res[1].horizons[5], res[0].horizons[5])}
    assert new["n_scenes"] == 2 and new["sem_scene"] == new["sem_scene"]
    path = tmp_path / "results.json"
    data = json.loads(path.read_text())
    for r in data["results"]:
        del r["horizons"]["5"]["scene_per_sequence"]
    path.write_text(json.dumps(data))
    old = [{k: v for k, v in new.items() if k not in ("sem_scene", "n_scenes")}]
    again = with_scene_errors(old, tmp_path, {})
    assert again[0]["n_scenes"] == 2 and again[0]["sem_scene"] == pytest.approx(new["sem_scene"])
    data["meta"]["store"] = str(tmp_path / "gone.zarr")               # the store is gone: nothing is invented
    path.write_text(json.dumps(data))
    assert with_scene_errors(old, tmp_path, {}) == old
