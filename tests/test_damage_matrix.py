"""The damage matrix: every kind of ordinary damage x every command that reads the damaged thing.

Stores, checkpoints and configs are damaged the way an interrupted copy, a hand edit or a disk error
does (generated cases, one function per kind), then every command that reads them runs through the
real entry points (``ogmkit.cli.main.main`` / ``lopr_models.cli.main``, in process). Each run must exit
non-zero, print no traceback, and name the damaged store / file. ``ogmkit validate`` must reject
every damaged store whose metadata shows the damage, and ``validate --deep`` every one.

The share of passing cases is what docs/store.md quotes; ``test_matrix_size`` keeps the case count
honest.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SCENE = "synth-0000"          # the damaged scene of synth_store (the first of two)


# ------------------------------------------------------------------------------------------- helpers
def _edit_json(path: Path, edit: Callable[[dict], None]) -> None:
    d = json.loads(path.read_text())
    edit(d)
    path.write_text(json.dumps(d))


def _chunks(array_dir: Path) -> list[Path]:
    return sorted(p for p in (array_dir / "c").rglob("*") if p.is_file())


def _flip_bytes(path: Path) -> None:
    b = bytearray(path.read_bytes())
    for i in range(len(b) // 3, len(b) // 3 + 8):
        b[i] ^= 0xA5
    path.write_bytes(bytes(b))


def run_cli(capfd, prog: str, args: list[str]) -> tuple[int, str]:
    """Run ``ogmkit`` or ``lopr`` in process; returns (exit code, stdout + stderr)."""
    if prog == "ogmkit":
        from ogmkit.cli.main import main
    else:
        from lopr_models.cli import main
    capfd.readouterr()
    try:
        main([str(a) for a in args])
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    out = capfd.readouterr()
    return code, out.out + out.err


def assert_clean_failure(code: int, text: str, names: str) -> None:
    assert code != 0, f"exit 0 on damaged input:\n{text[-2000:]}"
    assert "Traceback" not in text, text[-3000:]
    errors = [ln for ln in text.splitlines() if ln.startswith(("error:", "FAULT:")) or "Error:" in ln]
    assert errors, f"no error line:\n{text[-2000:]}"
    assert names in text, f"the message does not name {names!r}:\n{text[-2000:]}"


# --------------------------------------------------------------------------------------- store damage
def _scene(store: Path) -> Path:
    return store / "scenes" / SCENE


STORE_DAMAGE: dict[str, Callable[[Path], None]] = {
    "ogm_chunk_deleted": lambda s: _chunks(_scene(s) / "ogm")[0].unlink(),
    "ogm_chunk_truncated": lambda s: (lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]))(
        _chunks(_scene(s) / "ogm")[-1]),
    "ogm_chunks_bit_rot": lambda s: [_flip_bytes(p) for p in _chunks(_scene(s) / "ogm")],   # metadata intact
    "map_chunk_deleted": lambda s: _chunks(_scene(s) / "map")[-1].unlink(),
    "camera_chunk_deleted": lambda s: _chunks(_scene(s) / "camera")[2].unlink(),
    "pose_array_removed": lambda s: shutil.rmtree(_scene(s) / "ego_pose"),
    "scene_metadata_deleted": lambda s: (_scene(s) / "zarr.json").unlink(),
    "scene_metadata_not_json": lambda s: (_scene(s) / "zarr.json").write_text('{"attributes": {"n_frames": 6'),
    "n_frames_disagrees": lambda s: _edit_json(_scene(s) / "zarr.json",
                                               lambda d: d["attributes"].update(n_frames=d["attributes"]["n_frames"] + 7)),
    "pose_shorter_than_ogm": lambda s: _edit_json(_scene(s) / "ego_pose" / "zarr.json",
                                                  lambda d: d.update(shape=[d["shape"][0] - 5] + d["shape"][1:])),
    "ogm_dtype_edited": lambda s: _edit_json(_scene(s) / "ogm" / "zarr.json", lambda d: d.update(data_type="float32")),
    "chunk_manifest_dropped": lambda s: _edit_json(_scene(s) / "ogm" / "zarr.json",
                                                   lambda d: d["attributes"].pop("ogmkit_chunks")),
    "root_grid_disagrees": lambda s: _edit_json(s / "zarr.json",
                                                lambda d: d["attributes"]["grid"].update(shape=[96, 96])),
    "root_metadata_truncated": lambda s: (s / "zarr.json").write_text((s / "zarr.json").read_text()[:40]),
    "schema_version_unknown": lambda s: _edit_json(s / "zarr.json", lambda d: d["attributes"].update(schema_version=99)),
    "no_scenes": lambda s: [shutil.rmtree(p) for p in (s / "scenes").iterdir() if p.is_dir()],
}
#: damage a metadata-only check cannot see (the bytes changed, their sizes did not)
METADATA_INTACT = {"ogm_chunks_bit_rot"}


def store_commands(store: Path, tmp: Path, vaegan_ckpt: Path, latents: Path) -> dict[str, tuple[str, list]]:
    split = tmp / "split.txt"
    split.write_text(SCENE + "\n")
    return {
        "validate": ("ogmkit", ["validate", store]),
        "validate_deep": ("ogmkit", ["validate", "--deep", store]),
        "viz": ("ogmkit", ["viz", store, "--scene", SCENE, "--out", tmp / "v.gif", "--frames", "0:40", "--maps",
                           "--cameras"]),
        "train_vaegan": ("lopr", ["train", "vaegan", "--data", store, "--out", tmp / "run", "--config",
                                  REPO / "configs" / "vaegan_tiny.json", "--scene", SCENE, "--steps", "2", "--workers",
                                  "0", "--device", "cpu", "--quiet", "--set", "batch_size=16"]),
        "encode": ("lopr", ["encode", "--model", vaegan_ckpt, "--data", store, "--out", tmp / "lat.zarr",
                            "--scene", SCENE, "--device", "cpu"]),
        "eval": ("lopr", ["eval", "--data", store, "--models", "fixed_frame", "--split", split, "--horizons", "5",
                          "--samples", "1", "--gifs", "0", "--speed-runs", "1", "--out", tmp / "ev"]),
        "predict": ("lopr", ["predict", "--model", "fixed_frame", "--data", store, "--scene", SCENE, "--out",
                             tmp / "p.png", "--horizon", "5", "--samples", "1", "--device", "cpu"]),
        "train_lopr": ("lopr", ["train", "lopr", "--data", store, "--latents", latents, "--vaegan", vaegan_ckpt,
                                "--out", tmp / "lrun", "--config", REPO / "configs" / "lopr_tiny.json", "--scene",
                                SCENE, "--steps", "2", "--workers", "0", "--device", "cpu", "--quiet", "--set",
                                "batch_size=4"]),
    }


STORE_COMMANDS = ("validate", "validate_deep", "viz", "train_vaegan", "encode", "eval", "predict", "train_lopr")


@pytest.fixture(scope="module")
def damaged_stores(synth_store, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("damaged")
    out = {}
    for kind, damage in STORE_DAMAGE.items():
        copy = root / f"{kind}.zarr"
        shutil.copytree(synth_store, copy)
        damage(copy)
        out[kind] = copy
    return out


def test_the_good_store_passes_every_command(synth_store, vaegan_ckpt, latents, tmp_path, capfd):
    """The matrix's control: the undamaged store gets exit 0 from every command."""
    for name, (prog, args) in store_commands(synth_store, tmp_path, vaegan_ckpt, latents).items():
        code, text = run_cli(capfd, prog, args)
        assert code == 0, (name, text[-2000:])


@pytest.mark.parametrize("command", STORE_COMMANDS)
@pytest.mark.parametrize("kind", sorted(STORE_DAMAGE))
def test_store_damage(kind, command, damaged_stores, vaegan_ckpt, latents, tmp_path, capfd):
    store = damaged_stores[kind]
    if command == "validate" and kind in METADATA_INTACT:
        pytest.skip("metadata-intact damage is validate --deep's to find (asserted below)")
    prog, args = store_commands(store, tmp_path, vaegan_ckpt, latents)[command]
    before = {p: p.stat().st_size for p in store.rglob("*") if p.is_file()}
    code, text = run_cli(capfd, prog, args)
    assert_clean_failure(code, text, store.name)
    after = {p: p.stat().st_size for p in store.rglob("*") if p.is_file()}
    assert after == before, "a command wrote into the damaged store"


def test_plain_validate_passes_metadata_intact_damage(damaged_stores, capfd):
    """What plain validate cannot see (same sizes, other bytes) is why --deep exists."""
    for kind in METADATA_INTACT:
        code, _ = run_cli(capfd, "ogmkit", ["validate", damaged_stores[kind]])
        assert code == 0, kind


# ----------------------------------------------------------------------------------- checkpoint damage
@pytest.fixture(scope="module")
def lopr_ckpt(tmp_path_factory) -> Path:
    """An untrained tiny LOPR checkpoint (its VAE-GAN embedded)."""
    from conftest import tiny_vaegan_config

    from lopr_models import checkpoint as CK, models as MZ
    from lopr_models.models.lopr import LOPRConfig
    from lopr_models.training.lopr import load_lopr_config

    fields, _, _ = load_lopr_config(REPO / "configs" / "lopr_tiny.json")
    torch.manual_seed(0)
    model = MZ.create_model("lopr", config=LOPRConfig(**fields, vaegan=tiny_vaegan_config()))
    return CK.save_checkpoint(model, tmp_path_factory.mktemp("lopr_ckpt") / "ckpt")


def _foreign_weights(ck: Path, other: Path) -> None:
    shutil.copy(other / "model.safetensors", ck / "model.safetensors")


def _wrong_type(ck: Path) -> None:
    def edit(d):
        cfg = d["config"]
        key = next(k for k, v in cfg.items() if isinstance(v, int) and not isinstance(v, bool))
        cfg[key] = "abc"
    _edit_json(ck / "config.json", edit)


def _only_pickle(ck: Path) -> None:
    torch.save({"w": torch.zeros(2)}, ck / "model.pt")
    for f in ("config.json", "model.safetensors"):
        (ck / f).unlink()


CHECKPOINT_DAMAGE: dict[str, Callable[[Path, Path], None]] = {
    "weights_truncated": lambda ck, other: (lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]))(
        ck / "model.safetensors"),
    "foreign_weights": _foreign_weights,
    "weights_missing": lambda ck, other: (ck / "model.safetensors").unlink(),
    "config_not_json": lambda ck, other: (ck / "config.json").write_text('{"format": "lopr_models.checkpoint",'),
    "config_wrong_type": lambda ck, other: _wrong_type(ck),
    "only_a_pickle": lambda ck, other: _only_pickle(ck),
}
CHECKPOINT_COMMANDS = ("eval", "predict", "encode", "train_lopr")


def checkpoint_command(command: str, ck: Path, store: Path, latents: Path, tmp: Path) -> tuple[str, list]:
    tmp.mkdir(parents=True, exist_ok=True)
    split = tmp / "split.txt"
    split.write_text(SCENE + "\n")
    return {
        "eval": ("lopr", ["eval", "--data", store, "--models", ck, "--split", split, "--horizons", "5", "--samples",
                          "1", "--gifs", "0", "--speed-runs", "1", "--out", tmp / "ev"]),
        "predict": ("lopr", ["predict", "--model", ck, "--data", store, "--scene", SCENE, "--out", tmp / "p.png",
                             "--horizon", "5", "--samples", "1", "--device", "cpu"]),
        "encode": ("lopr", ["encode", "--model", ck, "--data", store, "--out", tmp / "lat.zarr", "--scene", SCENE,
                            "--device", "cpu"]),
        "train_lopr": ("lopr", ["train", "lopr", "--data", store, "--latents", latents, "--vaegan", ck, "--out",
                                tmp / "run", "--config", REPO / "configs" / "lopr_tiny.json", "--steps", "2",
                                "--workers", "0", "--device", "cpu", "--quiet"]),
    }[command]


def test_good_checkpoints_pass_every_command(lopr_ckpt, vaegan_ckpt, synth_store, latents, tmp_path, capfd):
    """The control of the checkpoint matrix; predict takes a conditioned checkpoint too."""
    from conftest import tiny_vaegan_config

    from lopr_models import checkpoint as CK, models as MZ

    for command in CHECKPOINT_COMMANDS:
        ck = vaegan_ckpt if command in ("encode", "train_lopr") else lopr_ckpt
        code, text = run_cli(capfd, *checkpoint_command(command, ck, synth_store, latents, tmp_path / command))
        assert code == 0, (command, text[-2000:])
    cond = CK.save_checkpoint(MZ.create_model("lopr_map_traj", vaegan=tiny_vaegan_config(), d_model=48, n_heads=6,
                                              n_layers=1, n_layers_prior=1, n_layers_posterior=1, d_ff=96),
                              tmp_path / "cond")
    code, text = run_cli(capfd, *checkpoint_command("predict", cond, synth_store, latents, tmp_path / "c"))
    assert code == 0 and '"map"' in text and '"trajectory"' in text, text[-2000:]


@pytest.mark.parametrize("command", CHECKPOINT_COMMANDS)
@pytest.mark.parametrize("kind", sorted(CHECKPOINT_DAMAGE))
def test_checkpoint_damage(kind, command, lopr_ckpt, vaegan_ckpt, synth_store, latents, tmp_path, capfd):
    good, other = (vaegan_ckpt, lopr_ckpt) if command in ("encode", "train_lopr") else (lopr_ckpt, vaegan_ckpt)
    ck = tmp_path / f"{kind}-ckpt"
    shutil.copytree(good, ck)
    CHECKPOINT_DAMAGE[kind](ck, other)
    code, text = run_cli(capfd, *checkpoint_command(command, ck, synth_store, latents, tmp_path))
    assert_clean_failure(code, text, ck.name)


# --------------------------------------------------------------------------------------- config damage
def _config_damage(kind: str, src: Path, dst: Path) -> None:
    text = src.read_text()
    d = json.loads(text)
    if kind == "not_json":
        dst.write_text(text.replace('"train": {', '"train": {,', 1))
        return
    if kind == "unknown_key":
        d["train"]["batch_sise"] = d["train"].pop("batch_size")
    elif kind == "wrong_type":
        d["train"]["batch_size"] = "eight"
    elif kind == "out_of_range":
        d["train"]["batch_size"] = 0
    elif kind == "unknown_section":
        d["trian"] = d.pop("train")
    dst.write_text(json.dumps(d, indent=2))


CONFIG_DAMAGE = ("not_json", "unknown_key", "wrong_type", "out_of_range", "unknown_section")
TRAINERS = ("vaegan", "lopr")


@pytest.mark.parametrize("trainer", TRAINERS)
@pytest.mark.parametrize("kind", CONFIG_DAMAGE)
def test_config_damage(kind, trainer, synth_store, latents, vaegan_ckpt, tmp_path, capfd):
    cfg = tmp_path / f"{kind}-{trainer}.json"
    _config_damage(kind, REPO / "configs" / f"{trainer}_tiny.json", cfg)
    common = ["--out", tmp_path / "run", "--config", cfg, "--steps", "2", "--workers", "0", "--device", "cpu",
              "--quiet"]
    args = ["train", "vaegan", "--data", synth_store] if trainer == "vaegan" else \
        ["train", "lopr", "--data", synth_store, "--latents", latents, "--vaegan", vaegan_ckpt]
    code, text = run_cli(capfd, "lopr", args + common)
    assert_clean_failure(code, text, cfg.name)
    assert not (tmp_path / "run").exists(), "a refused run left a run directory behind"


# ------------------------------------------------------------------------------ latent store damage
def _latent_chunks(lat: Path, array: str = "mu") -> list[Path]:
    return _chunks(lat / "scenes" / SCENE / array)


LATENT_DAMAGE: dict[str, Callable[[Path], None]] = {
    "mu_chunk_deleted": lambda lat: _latent_chunks(lat)[0].unlink(),
    "mu_chunk_truncated": lambda lat: (lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]))(
        _latent_chunks(lat)[0]),
    "mu_chunks_bit_rot": lambda lat: [_flip_bytes(p) for p in _latent_chunks(lat)],
    "chunk_manifest_dropped": lambda lat: _edit_json(lat / "scenes" / SCENE / "mu" / "zarr.json",
                                                     lambda d: d["attributes"].pop("ogmkit_chunks")),
    "root_metadata_truncated": lambda lat: (lat / "zarr.json").write_text((lat / "zarr.json").read_text()[:40]),
    "scene_missing": lambda lat: shutil.rmtree(lat / "scenes" / SCENE),
}


@pytest.mark.parametrize("kind", sorted(LATENT_DAMAGE))
def test_latent_store_damage(kind, synth_store, latents, vaegan_ckpt, tmp_path, capfd):
    """What `lopr encode` wrote, damaged, refused by `lopr train lopr` (its reader)."""
    lat = tmp_path / f"{kind}.zarr"
    shutil.copytree(latents, lat)
    LATENT_DAMAGE[kind](lat)
    code, text = run_cli(capfd, "lopr", ["train", "lopr", "--data", synth_store, "--latents", lat, "--vaegan",
                                         vaegan_ckpt, "--out", tmp_path / "run", "--config",
                                         REPO / "configs" / "lopr_tiny.json", "--steps", "2", "--workers", "0",
                                         "--device", "cpu", "--quiet", "--set", "batch_size=4"])
    assert_clean_failure(code, text, lat.name)


def test_matrix_size():
    """At least 10 store x every reader, 5 checkpoint x every loader, 4 config x every trainer."""
    assert len(STORE_DAMAGE) >= 10 and len(CHECKPOINT_DAMAGE) >= 5 and len(CONFIG_DAMAGE) >= 4
    assert len(STORE_DAMAGE) * len(STORE_COMMANDS) + len(CHECKPOINT_DAMAGE) * len(CHECKPOINT_COMMANDS) \
        + len(CONFIG_DAMAGE) * len(TRAINERS) + len(LATENT_DAMAGE) >= 150


def test_debug_shows_the_traceback(damaged_stores, tmp_path, capfd, monkeypatch):
    """``--debug`` (anywhere on the line) lets the error raise with its traceback."""
    from ogmkit.schema import SchemaError

    monkeypatch.setenv("OGMKIT_DEBUG", "0")
    monkeypatch.setenv("LOPR_DEBUG", "0")
    store = damaged_stores["ogm_chunk_deleted"]
    args = ["viz", store, "--scene", SCENE, "--out", tmp_path / "v.png"]
    code, text = run_cli(capfd, "ogmkit", args)
    assert code == 2 and text.count("\n") == 1, text
    from ogmkit.cli.main import main
    with pytest.raises(SchemaError, match="is missing"):
        main([str(a) for a in args] + ["--debug"])
    assert __import__("os").environ["OGMKIT_DEBUG"] == "0"          # --debug does not outlive the command
