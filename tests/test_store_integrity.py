"""Readers never use fill values for missing chunks; ``write_scene`` round trip and its checks."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from ogmkit.grid import GridSpec
from ogmkit.integrity import StoreReadError, checksum_faults, manifest_faults
from ogmkit.scene_writer import WriteError
from ogmkit.schema import SchemaError
from ogmkit.store import SceneReader, open_store, validate_store, write_scene

REPO = Path(__file__).resolve().parents[1]
GRID = GridSpec((128, 128), 1 / 3)


def _scene(T: int = 40, seed: int = 0):
    rng = np.random.default_rng(seed)
    ogm = np.full((T, 128, 128), 0.5, np.float32)
    ogm[:, 60:68, 60:68] = rng.random((T, 8, 8))
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, 0, 3] = np.arange(T) * 0.5
    ts = 1_600_000_000_000_000 + np.arange(T, dtype=np.int64) * 100_000
    return ogm, pose, ts


@pytest.fixture()
def own_store(tmp_path) -> Path:
    store = tmp_path / "own.zarr"
    for k in range(2):
        write_scene(store, f"drive-{k}", *_scene(seed=k), grid=GRID, location="my-city")
    return store


def _first_chunk(store: Path, scene: str, array: str = "ogm") -> Path:
    return sorted(p for p in (store / "scenes" / scene / array / "c").rglob("*") if p.is_file())[0]


# ------------------------------------------------------------------------- no fill values, ever
def test_every_chunk_is_written_even_when_it_holds_only_the_fill_value(tmp_path):
    ogm, pose, ts = _scene()
    ogm[:] = 0.0                                    # all zeros: zarr would skip these chunks by default
    store = tmp_path / "zeros.zarr"
    write_scene(store, "empty", ogm, pose, ts, grid=GRID, map=np.zeros((40, 3, 128, 128), np.uint8))
    assert len(list((store / "scenes/empty/ogm/c").rglob("*"))) >= 2
    assert validate_store(store, deep=True) == []


def test_frame_dataset_refuses_a_chunk_lost_after_opening(own_store):
    """A store damaged while a run reads it (a disk error mid-training) raises on the read."""
    from lopr_models.data.frames import FrameDataset

    ds = FrameDataset(own_store)
    assert ds.read([0]).shape == (1, 128, 128)
    _first_chunk(own_store, "drive-1").unlink()
    k = int(np.flatnonzero(ds.scene_of == 1)[0])
    with pytest.raises(StoreReadError, match=r"drive-1.*array ogm, chunk c/0/0/0 is missing"):
        ds.read([k])


def test_sequence_dataset_and_scene_reader_refuse_missing_chunks(own_store):
    from lopr_models.data import OGMSequenceDataset

    ds = OGMSequenceDataset(own_store, scenes=["drive-0"], observed=5, future=5, rate_hz=10.0)
    reader = SceneReader(open_store(own_store), "drive-0")
    _first_chunk(own_store, "drive-0").unlink()
    with pytest.raises(StoreReadError, match="is missing"):
        ds[0]
    with pytest.raises(StoreReadError, match="is missing"):
        reader.ogm(slice(0, 3))
    with pytest.raises(SchemaError, match="the array's manifest lists it"):     # a new open refuses the scene
        OGMSequenceDataset(own_store, scenes=["drive-0"], observed=5, future=5, rate_hz=10.0)


def test_render_refuses_a_corrupt_chunk(own_store, tmp_path):
    from ogmkit.viz import render_scene

    p = _first_chunk(own_store, "drive-0")
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))
    assert manifest_faults(own_store / "scenes/drive-0") == []          # same size: metadata cannot tell
    assert checksum_faults(own_store / "scenes/drive-0")                 # the checksum can
    with pytest.raises(StoreReadError, match=r"chunk c/0/0/0 does not decode"):
        render_scene(own_store, "drive-0", tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_evaluation_refuses_a_missing_chunk(own_store):
    from lopr_models.evaluation import evaluate

    _first_chunk(own_store, "drive-1").unlink()
    with pytest.raises(SchemaError, match="drive-1"):
        evaluate(own_store, None, ["fixed_frame"], horizons=[5], observed=5, samples=1, rate_hz=10.0,
                 speed_runs=1, gifs=0)


# ------------------------------------------------------------------------------ write_scene
def test_write_scene_round_trip_validates_and_trains(own_store, tmp_path):
    from conftest import tiny_vaegan_config  # noqa: F401  (the tiny config the trainer reads)

    from lopr_models.training import train_vaegan

    ogm, pose, ts = _scene()
    r = SceneReader(open_store(own_store), "drive-0")
    np.testing.assert_allclose(r.ogm(), np.rint(ogm * 254) / 254, atol=1e-6)
    np.testing.assert_array_equal(r.ego_pose(), pose)
    assert r.attrs["rate_hz"] == 10.0 and r.attrs["location"] == "my-city" and r.attrs["source"] == "user"
    assert validate_store(own_store, deep=True) == []
    summary = train_vaegan([str(own_store)], tmp_path / "run", REPO / "configs" / "vaegan_tiny.json", device="cpu",
                           steps=2, progress=False, train_overrides={"num_workers": 0})
    assert summary["step"] == 2 and np.isfinite(list(summary["last"].values())).all()


def test_write_scene_keeps_uint8_and_refuses_to_replace_silently(tmp_path):
    ogm, pose, ts = _scene()
    q = np.rint(ogm * 254).astype(np.uint8)
    store = tmp_path / "s.zarr"
    write_scene(store, "a", q, pose, ts, grid=GRID)
    np.testing.assert_array_equal(open_store(store)["scenes/a/ogm"][:], q)
    with pytest.raises(WriteError, match="already has a scene 'a'"):
        write_scene(store, "a", q, pose, ts)
    write_scene(store, "a", q[:20], pose[:20], ts[:20], overwrite=True)
    assert SceneReader(open_store(store), "a").n_frames == 20


def _bad_inputs():
    ogm, pose, ts = _scene()
    skew = pose.copy()
    skew[:, 0, 1] = 0.3
    return {
        "ogm 2-D": (dict(ogm=ogm[0]), "ogm must be \\(time, y, x\\)"),
        "ogm other grid": (dict(ogm=ogm[:, :64, :64]), "differ from the store's grid"),
        "ogm uint8 0..255": (dict(ogm=np.full((40, 128, 128), 255, np.uint8)), "values up to 255"),
        "ogm percent": (dict(ogm=ogm * 100), "give probabilities in \\[0, 1\\]"),
        "ogm int64": (dict(ogm=np.zeros((40, 128, 128), np.int64)), "dtype int64"),
        "ogm nan": (dict(ogm=np.where(ogm > 0.9, np.nan, ogm)), "non-finite"),
        "pose 3x4": (dict(ego_pose=pose[:, :3]), "\\(time, 4, 4\\)"),
        "pose frames": (dict(ego_pose=pose[:10]), "with 40 frames"),
        "pose not rigid": (dict(ego_pose=skew), "not a rigid transform"),
        "timestamp seconds float": (dict(timestamp=ts / 1e6), "integer microseconds"),
        "timestamp milliseconds": (dict(timestamp=(ts // 1000)), "look like milliseconds"),
        "timestamp not increasing": (dict(timestamp=ts[::-1].copy()), "strictly increasing"),
        "map layers": (dict(map=np.zeros((40, 2, 128, 128), np.uint8)), "drivable_area"),
        "map values": (dict(map=np.full((40, 3, 128, 128), 2, np.uint8)), "0 or 1"),
        "keyframe dtype": (dict(is_keyframe=np.ones(40, np.float32)), "must be bool"),
        "unknown array": (dict(lidar=np.zeros(3)), "unknown array"),
        "camera alone": (dict(camera=np.zeros((2, 1, 3, 224, 224), np.uint8)), "camera arrays come together"),
    }


@pytest.mark.parametrize("case", sorted(_bad_inputs()))
def test_write_scene_names_each_wrong_input(case, tmp_path):
    given, message = _bad_inputs()[case]
    ogm, pose, ts = _scene()
    args = dict(ogm=ogm, ego_pose=pose, timestamp=ts)
    extra = {k: v for k, v in given.items() if k not in args}
    args.update({k: v for k, v in given.items() if k in args})
    store = tmp_path / "s.zarr"
    with pytest.raises(WriteError, match=message):
        write_scene(store, "a", args["ogm"], args["ego_pose"], args["timestamp"], grid=GRID, **extra)
    assert not store.exists(), "a refused scene created the store"


def test_write_scene_needs_a_grid_for_a_new_store_and_the_same_one_after(tmp_path):
    ogm, pose, ts = _scene()
    with pytest.raises(WriteError, match="give grid="):
        write_scene(tmp_path / "s.zarr", "a", ogm, pose, ts)
    write_scene(tmp_path / "s.zarr", "a", ogm, pose, ts, grid=GRID)
    with pytest.raises(WriteError, match="has grid"):
        write_scene(tmp_path / "s.zarr", "b", ogm, pose, ts, grid=GridSpec((128, 128), 0.5))


def test_import_npz_and_zarr(tmp_path, capfd):
    import zarr

    from ogmkit.cli.main import main

    ogm, pose, ts = _scene()
    np.savez(tmp_path / "d.npz", ogm=ogm, ego_pose=pose, timestamp=ts)
    g = zarr.open_group(str(tmp_path / "src.zarr"), mode="w")
    for name in ("x", "y"):
        sub = g.require_group(name)
        for key, value in (("ogm", ogm), ("ego_pose", pose), ("timestamp", ts)):
            sub.create_array(key, data=value)
    for args in (["import", "npz", tmp_path / "d.npz", "--out", tmp_path / "m.zarr", "--resolution", "0.3333333"],
                 ["import", "zarr", tmp_path / "src.zarr", "--out", tmp_path / "m.zarr"]):
        with pytest.raises(SystemExit) as e:
            main([str(a) for a in args])
        assert e.value.code == 0, capfd.readouterr()
    assert sorted(p.name for p in (tmp_path / "m.zarr/scenes").iterdir() if p.is_dir()) == ["d", "x", "y"]
    assert validate_store(tmp_path / "m.zarr") == []
    np.savez(tmp_path / "bad.npz", ogm=ogm, ego_pose=pose, timestamp=ts / 1e6)
    with pytest.raises(SystemExit) as e:
        main(["import", "npz", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "m.zarr")])
    err = capfd.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and "integer microseconds" in err


def test_build_redoes_a_scene_whose_files_no_longer_match(synth_nuscenes, tmp_path):
    from ogmkit.build import BuildConfig, build_store
    from ogmkit.sources.base import SourceSpec

    spec, out = SourceSpec("nuscenes", str(synth_nuscenes), "v1.0-synth"), tmp_path / "b.zarr"
    cfg = BuildConfig(cameras=False)
    build_store(spec, out, cfg, scenes=["synth-0000"])
    _first_chunk(out, "synth-0000").unlink()
    reps = build_store(spec, out, cfg, scenes=["synth-0000"])
    assert [r.status for r in reps] == ["built"] and validate_store(out, deep=True) == []
    shutil.copy(_first_chunk(out, "synth-0000"), tmp_path / "keep")
    p = _first_chunk(out, "synth-0000")
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))                          # same size: redone because the scene is named
    reps = build_store(spec, out, cfg, scenes=["synth-0000"])
    assert [r.status for r in reps] == ["built"] and validate_store(out, deep=True) == []


def test_a_failed_encode_leaves_nothing_a_later_run_takes_as_done(own_store, vaegan_ckpt, tmp_path):
    from lopr_models.data.latent_store import open_latents
    from lopr_models.encode import encode_store

    p = _first_chunk(own_store, "drive-1")
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))                          # drive-0 encodes, drive-1 does not decode
    out = tmp_path / "lat.zarr"
    with pytest.raises(StoreReadError, match="drive-1"):
        encode_store(vaegan_ckpt, own_store, out, dtype="float32")
    scenes = sorted(c.name for c in (out / "scenes").iterdir() if c.is_dir())
    assert scenes == ["drive-0"], scenes             # no half-written drive-1
    assert sorted(open_latents(out)["scenes"].group_keys()) == ["drive-0"]
    fresh = tmp_path / "fresh.zarr"
    with pytest.raises(StoreReadError):
        encode_store(vaegan_ckpt, own_store, fresh, scenes=["drive-1"], dtype="float32")
    assert not fresh.exists(), "a latent store with no scene was left behind"
