"""Damaged configs and checkpoints (issue 23): one-line errors naming the file and the problem, no
silent wrong answer, no unpickling, one writer per run directory, and a failed run that leaves its
run directory byte for byte as it was."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from lopr_models import checkpoint as CK, models as MZ
from lopr_models.encode import load_vaegan
from lopr_models.training import (ConfigError, RunDirLock, RunDirLocked, load_lopr_config, load_vaegan_config,
                                  train_lopr, train_vaegan)

REPO = Path(__file__).resolve().parents[1]
VAEGAN_TINY = json.loads((REPO / "configs" / "vaegan_tiny.json").read_text())
LOPR_TINY = json.loads((REPO / "configs" / "lopr_tiny.json").read_text())
#: one cheap step: no images, no workers, a checkpoint at the end
FAST_TRAIN = {"steps": 1, "batch_size": 2, "image_every": 0, "num_workers": 0, "tensorboard": False}


def _cfg(base: dict, **sections) -> dict:
    out = json.loads(json.dumps(base))
    for name, values in sections.items():
        out.setdefault(name, {}).update(values)
    return out


def _write(path: Path, content) -> Path:
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


def _vaegan_cfg(tmp_path: Path, **sections) -> Path:
    base = _cfg(VAEGAN_TINY, loss={"perceptual": "feature_matching"}, train=FAST_TRAIN)
    return _write(tmp_path / "vaegan.json", _cfg(base, **sections))


def _one_line(e: pytest.ExceptionInfo, starts: str) -> str:
    msg = str(e.value)
    assert msg.startswith(starts) and "\n" not in msg, msg
    return msg


# ------------------------------------------------------------------------------------------------
# Config files and --set: the file (or --set KEY), the dotted key, the expected type
# ------------------------------------------------------------------------------------------------

CONFIG_CASES = [   # (loader, file content, what the message says after "F.json: ")
    ("vaegan", '{"model": {"image_size": 64,}}', "not JSON (line 1, column 29"),
    ("vaegan", {"model": {"image_siz": 64}}, "unknown key 'model.image_siz' (did you mean 'image_size'?); "
                                             "keys of model are image_size, in_channels"),
    ("vaegan", {"modle": {}}, "unknown section 'modle' (did you mean 'model'?)"),
    ("vaegan", {"model": {"image_size": "abc"}}, "model.image_size must be int, got str 'abc'"),
    ("vaegan", {"train": {"steps": True}}, "train.steps must be int, got bool True"),
    ("vaegan", {"model": {"channel_mult": [1, "2"]}}, "model.channel_mult[1] must be int, got str '2'"),
    ("vaegan", {"train": {"betas": [0.5]}}, "train.betas must be a list of 2 (float, float), got list [0.5]"),
    ("vaegan", {"loss": {"lpips_weights": 3}}, "loss.lpips_weights must be str or null, got int 3"),
    ("vaegan", {"model": {"loss": {"beta": -1}}}, "model.loss.beta = -1.0: beta, adv_weight and r1_gamma must be >= 0"),
    ("vaegan", {"train": {"batch_size": 0}}, "train.batch_size = 0: steps >= 0, batch_size >= 1"),
    ("vaegan", {"model": "big"}, "model must be an object, got str"),
    ("vaegan", {"variant": "recon_k"}, "variant must be one of recon, recon_kl, recon_adv, recon_kl_adv, got "
                                       "'recon_k' (did you mean 'recon_kl'?)"),
    ("lopr", {"model": {"d_modle": 48}}, "unknown key 'model.d_modle' (did you mean 'd_model'?)"),
    ("lopr", {"model": {"conditioning": {"map_gird": 2}}}, "unknown key 'model.conditioning.map_gird' (did you "
                                                             "mean 'map_grid'?)"),
    ("lopr", {"model": {"conditioning": {"map_grid": 0}}}, "model.conditioning.map_grid = 0: "),
    ("lopr", {"model": {"stochastic": 1}}, "model.stochastic must be bool, got int 1"),
    ("lopr", {"train": {"window_step": 1.5}}, "train.window_step must be int or null, got float 1.5"),
    ("lopr", {"loss": {"frames": "some"}}, "loss.frames = 'some': frames must be one of"),
]


@pytest.mark.parametrize("family,content,says", CONFIG_CASES)
def test_a_bad_config_file_names_the_file_and_the_key(tmp_path, family, content, says):
    """Every kind of damage gives a ConfigError (a ValueError) whose one line starts with the file, not a
    TypeError from deep inside a __post_init__ ('not all arguments converted during string formatting')."""
    f = _write(tmp_path / "F.json", content)
    load = load_vaegan_config if family == "vaegan" else load_lopr_config
    with pytest.raises(ConfigError) as e:
        load(f)
    assert says in _one_line(e, f"{f}: "), str(e.value)
    assert isinstance(e.value, ValueError)


def test_values_json_writes_differently_are_accepted(tmp_path):
    """An int for a float, 1e3 for an int and a list for a tuple are the same values; comments anywhere."""
    f = _write(tmp_path / "ok.json", {"model": {"channel_mult": [1, 2, 2, 4, 4], "_note": "x"},
                                      "train": {"lr": 1, "steps": 1e3, "betas": [0, 1]}})
    m, t = load_vaegan_config(f)
    assert m.channel_mult == (1, 2, 2, 4, 4) and t.betas == (0.0, 1.0)
    assert type(t.lr) is float and t.lr == 1.0 and type(t.steps) is int and t.steps == 1000


@pytest.mark.parametrize("overrides,says", [
    ({"lr": "abc"}, "--set lr: train.lr must be float, got str 'abc'"),
    ({"lre": 0.1}, "--set lre: unknown key 'train.lre' (did you mean 'lr'?); keys of train are steps, "),
    ({"batch_size": 0, "lr": 0.1}, "--set batch_size: train.batch_size = 0: "),
])
def test_set_overrides_are_named_instead_of_the_file(tmp_path, overrides, says):
    f = _vaegan_cfg(tmp_path)
    for path in (None, f):
        with pytest.raises(ConfigError) as e:
            load_vaegan_config(path, **overrides)
        _one_line(e, says)


# ------------------------------------------------------------------------------------------------
# Checkpoints: each damage names the file; pickles are never run
# ------------------------------------------------------------------------------------------------

class _Evil:
    """A pickle that creates a file when unpickled: the proof that it was."""

    def __init__(self, sentinel: Path):
        self.sentinel = sentinel

    def __reduce__(self):
        return (open, (str(self.sentinel), "w"))


def _edit_config(d: Path, **changes) -> None:
    meta = json.loads((d / "config.json").read_text())
    for k, v in changes.items():
        if k == "image_size":
            meta["config"][k] = v
        else:
            meta[k] = v
    (d / "config.json").write_text(json.dumps(meta))


def _truncate(f: Path, keep: float = 0.5) -> None:
    f.write_bytes(f.read_bytes()[: int(f.stat().st_size * keep)])


def _foreign(d: Path) -> None:
    from safetensors.torch import save_model

    save_model(MZ.create_model("lopr_deterministic", d_model=12, n_heads=2, n_layers=1), str(d / "model.safetensors"))


CHECKPOINT_CASES = {   # damage -> (file named, what it says)
    "truncated weights": (lambda d: _truncate(d / "model.safetensors"), "model.safetensors",
                          ": truncated or not a safetensors file (Error while deserializing header"),
    "foreign weights": (_foreign, "model.safetensors", ": weights do not fit vaegan ("),
    "no weights": (lambda d: (d / "model.safetensors").unlink(), "model.safetensors", ": missing (named by"),
    "no config.json": (lambda d: (d / "config.json").unlink(), "config.json", ": missing, so "),
    "config not JSON": (lambda d: _truncate(d / "config.json", 0.3), "config.json", ": not JSON (line"),
    "unregistered model": (lambda d: _edit_config(d, model="vaegan_xl"), "config.json",
                           ": unknown model 'vaegan_xl'; available models: "),
    "wrong-typed field": (lambda d: _edit_config(d, image_size="abc"), "config.json",
                          ": config.image_size must be int, got str 'abc'"),
}


@pytest.mark.parametrize("case", sorted(CHECKPOINT_CASES))
def test_a_damaged_checkpoint_names_the_file(vaegan_ckpt, tmp_path, case):
    """load_checkpoint and the --vaegan route of `lopr train lopr` (load_vaegan) give the same error."""
    damage, fname, says = CHECKPOINT_CASES[case]
    d = Path(shutil.copytree(vaegan_ckpt, tmp_path / "ckpt"))
    damage(d)
    for load in (CK.load_checkpoint, load_vaegan):
        with pytest.raises(CK.CheckpointError) as e:
            load(d)
        assert says in _one_line(e, str(d / fname)), str(e.value)
    assert "foreign" not in case or "missing keys e.g. " in str(e.value) and "unexpected e.g. " in str(e.value)


def test_pickles_are_refused_never_unpickled(vaegan_ckpt, tmp_path):
    """A directory holding only a pickle is not a checkpoint; a checkpoint whose legacy model.pt or
    training_state.pt is a hostile pickle fails naming the file, and the pickle's code never runs."""
    sentinel = tmp_path / "pickle_ran"
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    torch.save({"model": _Evil(sentinel)}, foreign / "model.pt")
    for load in (CK.load_checkpoint, CK.load_model, load_vaegan):
        with pytest.raises(CK.CheckpointError) as e:
            load(foreign)
        assert "not a lopr_models checkpoint" in _one_line(e, str(foreign)) and "never loaded" in str(e.value)
    with pytest.raises(CK.CheckpointError, match="a pickle file"):
        CK.load_model(foreign / "model.pt")
    d = Path(shutil.copytree(vaegan_ckpt, tmp_path / "ckpt"))
    torch.save({"x": _Evil(sentinel)}, d / "model.pt")
    _edit_config(d, weights="model.pt")
    with pytest.raises(CK.CheckpointUnsafe) as e:
        CK.load_checkpoint(d)
    assert "torch.load(weights_only=True) refuses it" in _one_line(e, f"{d / 'model.pt'}: ")
    torch.save({"x": _Evil(sentinel)}, d / "training_state.pt")
    with pytest.raises(CK.CheckpointUnsafe):
        CK.load_training_state(d)
    assert not sentinel.exists()


# ------------------------------------------------------------------------------------------------
# A failed run leaves its run directory as it was
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def finished_run(synth_store, tmp_path_factory) -> Path:
    """A tiny VAE-GAN run of one step (its checkpoint, log.csv, run.json, events.log)."""
    out = tmp_path_factory.mktemp("finished") / "run"
    train_vaegan(synth_store, out, _vaegan_cfg(out.parent), device="cpu", progress=False)
    return out


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


def _step_dir(run: Path) -> Path:
    return CK.resolve_checkpoint(run)


RUN_CASES = {   # damage (of the run copy and the config file) -> (error, resume modes)
    "config not JSON": (lambda run, f: _write(f, "{"), ConfigError, (True, False)),
    "unknown key": (lambda run, f: _write(f, _cfg(json.loads(f.read_text()), train={"stpes": 2})), ConfigError,
                    (True, False)),
    "wrong type": (lambda run, f: _write(f, _cfg(json.loads(f.read_text()), model={"image_size": "abc"})),
                   ConfigError, (True, False)),
    "out of range": (lambda run, f: _write(f, _cfg(json.loads(f.read_text()), train={"batch_size": 0})),
                     ConfigError, (True, False)),
    "hand-edited checkpoint config": (lambda run, f: _edit_config(_step_dir(run), image_size="abc"),
                                      CK.CheckpointConfigInvalid, (True,)),
    "truncated training state": (lambda run, f: _truncate(_step_dir(run) / "training_state.pt"),
                                 CK.CheckpointError, (True,)),
    "truncated weights": (lambda run, f: _truncate(_step_dir(run) / "model.safetensors"), CK.CheckpointError,
                          (True,)),
}


@pytest.mark.parametrize("case,resume", [(c, r) for c, (_, _, modes) in RUN_CASES.items() for r in modes])
def test_a_failed_vaegan_run_leaves_the_run_directory_as_it_was(finished_run, synth_store, tmp_path, case, resume):
    """Damage is detected before RunDir.reset() (--no-resume), run.json, events.log or any file is written."""
    damage, error, _ = RUN_CASES[case]
    run = Path(shutil.copytree(finished_run, tmp_path / "run"))
    cfg = _vaegan_cfg(tmp_path, train={"steps": 2})
    damage(run, cfg)
    before = _snapshot(run)
    with pytest.raises(error) as e:
        train_vaegan(synth_store, run, cfg, device="cpu", progress=False, resume=resume)
    assert "\n" not in str(e.value) and str(tmp_path) in str(e.value), str(e.value)
    assert _snapshot(run) == before
    assert RunDirLock.holder(run) is None                       # released by the failed run


@pytest.mark.parametrize("resume", [True, False])
def test_bad_set_and_vaegan_fail_before_the_run_directory_is_touched(finished_run, synth_store, vaegan_ckpt,
                                                                     tmp_path, resume):
    """--set errors (both families) and a damaged --vaegan (LOPR) with and without --no-resume; a config
    error on a new --out creates nothing."""
    run = Path(shutil.copytree(finished_run, tmp_path / "run"))
    before = _snapshot(run)
    with pytest.raises(ConfigError, match=r"^--set lr: train\.lr must be float, got str 'abc'$"):
        train_vaegan(synth_store, run, None, device="cpu", progress=False, resume=resume,
                     train_overrides={"lr": "abc"})
    lopr_cfg = _write(tmp_path / "lopr.json", _cfg(LOPR_TINY, train=FAST_TRAIN))
    with pytest.raises(ConfigError, match=r"^--steps: train\.steps = -1: "):
        train_lopr(synth_store, None, vaegan_ckpt, run, lopr_cfg, device="cpu", progress=False, resume=False,
                   steps=-1)
    bad = Path(shutil.copytree(vaegan_ckpt, tmp_path / "bad_vaegan"))
    _truncate(bad / "model.safetensors")
    with pytest.raises(CK.CheckpointError, match="truncated or not a safetensors file"):
        train_lopr(synth_store, None, bad, run, lopr_cfg, device="cpu", progress=False, resume=False)
    # fits the default VAE-GAN (tokens of 256) but not the one given (tokens of 16 x 2 x 2 = 64)
    cond = _write(tmp_path / "cond.json", _cfg(LOPR_TINY, model={"conditioning": {
        "camera_backbone": "tiny", "camera_image_size": 28, "ogm_embed_dim": 256}}))
    load_lopr_config(cond)
    with pytest.raises(ConfigError, match=r"model\.conditioning = .*ogm_embed_dim 256 must be the token size 64"):
        train_lopr(synth_store, None, vaegan_ckpt, run, cond, device="cpu", progress=False, resume=False)
    assert _snapshot(run) == before
    with pytest.raises(ConfigError):
        train_vaegan(synth_store, tmp_path / "new", _write(tmp_path / "bad.json", "[1"), device="cpu",
                     progress=False, resume=resume)
    assert not (tmp_path / "new").exists()


def test_a_failure_after_the_first_notes_still_writes_nothing(finished_run, synth_store, vaegan_ckpt, tmp_path):
    """A fresh LOPR run (--no-resume) notes the embedded VAE-GAN, then fails on a damaged
    train.init_weights checkpoint: the note is held, nothing is wiped, events.log is as it was."""
    run = Path(shutil.copytree(finished_run, tmp_path / "run"))
    init = Path(shutil.copytree(vaegan_ckpt, tmp_path / "init"))
    _truncate(init / "config.json", 0.5)
    cfg = _write(tmp_path / "lopr.json", _cfg(LOPR_TINY, train={**FAST_TRAIN, "augment": "online",
                                                               "init_weights": str(init)}))
    before, notes = _snapshot(run), []
    with pytest.raises(CK.CheckpointError) as e:
        train_lopr(synth_store, None, vaegan_ckpt, run, cfg, device="cpu", progress=False, resume=False,
                   log=notes.append)
    _one_line(e, f"{init / 'config.json'}: not JSON")
    assert any("embedded in the lopr model" in n for n in notes), notes
    assert _snapshot(run) == before


# ------------------------------------------------------------------------------------------------
# One writer per run directory
# ------------------------------------------------------------------------------------------------

_HOLD = "import sys, time; from ogmkit.locks import DirLock; held = DirLock(sys.argv[1], sys.argv[2]).__enter__(); " \
        "print('held', flush=True); time.sleep(60)"


def test_a_second_trainer_fails_fast_and_a_killed_one_can_be_resumed(finished_run, synth_store, tmp_path):
    """Another process holds the run's lock: the trainer fails at once naming the run and the holder, and
    writes nothing; once the holder is SIGKILLed (the OS drops its flock) the run resumes."""
    run = Path(shutil.copytree(finished_run, tmp_path / "run"))
    child = subprocess.Popen([sys.executable, "-c", _HOLD, str(run), RunDirLock.lock_name], stdout=subprocess.PIPE,
                             text=True,
                             env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert child.stdout.readline().strip() == "held"
        before, t0 = _snapshot(run), time.perf_counter()
        with pytest.raises(RunDirLocked) as e:
            train_vaegan(synth_store, run, None, device="cpu", progress=False, steps=2)
        assert time.perf_counter() - t0 < 5
        _one_line(e, f"{run} is being written by another training run (pid {child.pid} on {os.uname().nodename})")
        assert _snapshot(run) == before
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert train_vaegan(synth_store, run, None, device="cpu", progress=False, steps=2)["step"] == 2


def test_the_trainer_holds_the_lock_for_its_whole_session(finished_run, synth_store, tmp_path):
    """The last note of a session ('session done') comes at the end of training: the lock is still held
    then (a second writer is refused), and released after."""
    run = Path(shutil.copytree(finished_run, tmp_path / "run"))
    seen = []

    def log(msg: str) -> None:
        if msg.startswith("session done"):
            try:
                RunDirLock(run).__enter__()            # flock: another open file conflicts, even in-process
                seen.append("free")
            except RunDirLocked as e:
                seen.append(str(e))

    train_vaegan(synth_store, run, None, device="cpu", progress=False, steps=2, log=log)
    assert len(seen) == 1 and f"pid {os.getpid()} on" in seen[0], seen
    assert RunDirLock.holder(run) is None
