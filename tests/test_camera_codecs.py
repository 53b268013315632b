"""Camera images in the store: the lossy default within its PSNR, lossless codecs bit-exact, stores of
either kind validate and train alike, and keyframe-only downloads keep their real photographs."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import REAL_NUSCENES_CAMERAS, require
from ogmkit.build import BuildConfig, build_store
from ogmkit.schema import DEFAULT_CAMERA_CODEC
from ogmkit.sources.base import SourceSpec
from ogmkit.store import SceneReader, StoreReadError, open_store, validate_store

REPO = Path(__file__).resolve().parents[1]
SCENE = "synth-0000"


def _psnr(a, b) -> float:
    mse = np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2, axis=(-3, -2, -1))
    return 10 * np.log10(255.0 ** 2 / np.maximum(mse, 1e-12))


@pytest.fixture(scope="module")
def spec(synth_nuscenes) -> SourceSpec:
    return SourceSpec("nuscenes", str(synth_nuscenes), "v1.0-synth")


@pytest.fixture(scope="module")
def raw_store(spec, tmp_path_factory) -> Path:
    """``synth_store`` (the default codec) again with raw pixels (zstd)."""
    out = tmp_path_factory.mktemp("raw") / "raw.zarr"
    assert all(r.status == "built" for r in build_store(spec, out, BuildConfig(camera_codec="zstd")))
    return out


def _cameras(store: Path, scene: str = SCENE) -> np.ndarray:
    return np.asarray(SceneReader(open_store(store), scene, checked=True).group["camera"][:])


def test_the_default_is_lossy_and_within_35_db_of_the_raw_pixels(synth_store, raw_store):
    meta = json.loads((synth_store / "scenes" / SCENE / "camera" / "zarr.json").read_text())
    assert meta["codecs"][0]["name"] == "ogmkit.image" and meta["codecs"][0]["configuration"]["format"] == DEFAULT_CAMERA_CODEC
    lossy, raw = _cameras(synth_store), _cameras(raw_store)
    assert lossy.shape == raw.shape and lossy.dtype == np.uint8
    assert not np.array_equal(lossy, raw)
    assert _psnr(lossy, raw).min() >= 35.0
    jpeg_bytes = sum(p.stat().st_size for p in (synth_store / "scenes" / SCENE / "camera" / "c").rglob("*") if p.is_file())
    raw_bytes = sum(p.stat().st_size for p in (raw_store / "scenes" / SCENE / "camera" / "c").rglob("*") if p.is_file())
    assert jpeg_bytes < raw_bytes / 2, (jpeg_bytes, raw_bytes)


def test_lossless_codecs_are_bit_exact(spec, raw_store, tmp_path):
    from ogmkit.build import decode_image, open_source
    out = tmp_path / "png.zarr"
    cfg = BuildConfig(grid_shape=(32, 32), maps=False, camera_codec="png")
    assert [r.status for r in build_store(spec, out, cfg, scenes=[SCENE])] == ["built"]
    raw = _cameras(raw_store)
    np.testing.assert_array_equal(_cameras(out), raw)
    rec = open_source(spec).camera_records(SCENE)["CAM_FRONT"][3]
    np.testing.assert_array_equal(raw[3, 0], decode_image(rec, 224))      # the source image, resized, exactly


def test_a_damaged_image_chunk_is_named_not_returned(synth_store, tmp_path):
    import shutil
    store = tmp_path / "s.zarr"
    shutil.copytree(synth_store, store)
    chunk = next(p for p in sorted((store / "scenes" / SCENE / "camera" / "c").rglob("*")) if p.is_file())
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    with pytest.raises(StoreReadError, match="camera"):
        _cameras(store)
    assert any("camera" in f for f in validate_store(store, deep=True))


def test_stores_of_either_codec_validate_and_train_alike(synth_store, raw_store, latents, vaegan_ckpt, tmp_path):
    from lopr_models.training.lopr import train_lopr
    assert validate_store(synth_store, deep=True) == [] and validate_store(raw_store, deep=True) == []
    d = json.loads((REPO / "configs" / "lopr_cond_tiny.json").read_text())
    d["train"].update(batch_size=2, image_every=0, checkpoint_every=100, warmup_steps=1)
    cfg = tmp_path / "cond.json"
    cfg.write_text(json.dumps(d))
    runs = [train_lopr(store, latents, vaegan_ckpt, tmp_path / name, cfg, steps=2, device="cpu", progress=False)
            for name, store in (("lossy", synth_store), ("raw", raw_store))]
    a, b = (r["last"] for r in runs)
    assert a.keys() == b.keys() and all(np.isfinite(v) for v in a.values())
    for k in a:                                   # the same windows and seeds: only the pixels differ slightly
        assert a[k] == pytest.approx(b[k], rel=0.02, abs=1e-4), (k, a[k], b[k])


def test_bad_camera_options_are_refused(spec, tmp_path):
    from typer.testing import CliRunner

    from ogmkit.cli.main import app
    r = CliRunner().invoke(app, ["build", "nuscenes", "--dataroot", spec.dataroot, "--version", spec.version,
                                 "--out", str(tmp_path / "o.zarr"), "--camera-quality", "0"])
    assert r.exit_code == 2 and "--camera-quality must be 1-100, got 0" in r.output
    with pytest.raises(ValueError, match="camera codec 'gif'"):
        from ogmkit.image_codec import camera_codecs
        camera_codecs("gif", 90)


def test_a_keyframes_only_download_keeps_its_real_photographs(tmp_path):
    """The real cut: 10 keyframes, six cameras as real nuScenes JPEGs, no sweep files at all."""
    from ogmkit.sources.nuscenes_tables import NuScenesTables
    root = require(REAL_NUSCENES_CAMERAS)
    out = tmp_path / "real.zarr"
    reports = build_store(SourceSpec("nuscenes", str(root), "v1.0-mini"), out, BuildConfig(maps=False))
    assert [r.status for r in reports] == ["built"], reports
    r = SceneReader(open_store(out), "scene-0523", checked=True)
    assert r.modalities["camera"] and r.group["camera"].shape == (10, 6, 3, 224, 224)
    assert any("keyframe images only" in n for n in r.attrs["notes"]), r.attrs["notes"]
    tables = NuScenesTables(root, "v1.0-mini")
    channels = r.attrs["camera_channels"]
    want = np.array([[sd["timestamp"] for sd in sorted((sd for sd in tables._rows["sample_data"]
                                                        if sd["channel"] == ch and sd["is_key_frame"]),
                                                       key=lambda sd: sd["timestamp"])] for ch in channels]).T
    np.testing.assert_array_equal(np.asarray(r.group["camera_timestamp"][:]), want)
    images = r.camera_images(4)
    assert images.shape == (6, 3, 224, 224) and images.std() > 20            # photographs, not blank
    offsets = r.camera_offsets_s(4)
    assert offsets.shape == (6,) and np.all(np.abs(offsets) < 0.1)           # keyframe LiDAR and cameras agree


def test_a_schema_2_store_is_still_read_but_not_resumed_into(raw_store, spec, tmp_path):
    """Schema 2 = raw-pixel cameras: readable as before; writing version-3 scenes into it is refused."""
    import shutil

    from ogmkit.schema import SchemaError
    store = tmp_path / "v2.zarr"
    shutil.copytree(raw_store, store)
    meta = json.loads((store / "zarr.json").read_text())
    meta["attributes"]["schema_version"] = 2
    (store / "zarr.json").write_text(json.dumps(meta))
    assert validate_store(store) == []
    np.testing.assert_array_equal(_cameras(store), _cameras(raw_store))
    with pytest.raises(SchemaError, match="schema_version 2 != 3"):
        build_store(spec, store, BuildConfig(), scenes=[SCENE])
