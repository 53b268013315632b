"""lopr_models.data: windowing, rates, splits, modalities, augmentations and their inverses, loaders."""
from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lopr_models import data as D
from ogmkit.grid import GridSpec
from ogmkit.store import SceneReader, open_store

N_FRAMES = 60   # the synthetic test scenes: 3 s at 20 Hz


@pytest.fixture(scope="module")
def readers(synth_store):
    root = open_store(synth_store)
    return {n: SceneReader(root, n) for n in ("synth-0000", "synth-0001")}


# ------------------------------------------------------------------------------------------------
# Windowing and rates
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("rate, step, stride, per_scene", [
    (10.0, None, 2, (59 - 19 * 2) // 2 + 1),     # 11 windows at 10 Hz, one per 10 Hz frame
    (10.0, 5, 2, (59 - 19 * 2) // 5 + 1),        # 5
    (20.0, None, 1, (59 - 19) // 1 + 1),         # 41 at the store's own rate
    (None, 3, 1, (59 - 19) // 3 + 1),
])
def test_window_counts_and_indices(synth_store, rate, step, stride, per_scene):
    ds = D.OGMSequenceDataset(synth_store, rate_hz=rate, window_step=step)
    assert len(ds) == 2 * per_scene
    assert ds.windows_per_scene() == {"synth-0000": per_scene, "synth-0001": per_scene}
    assert per_scene == D.windows_in_scene(N_FRAMES, 20, stride, step or stride)
    for scene in ("synth-0000", "synth-0001"):
        starts = [w.start for w in ds.windows if w.scene == scene]
        assert starts == [k * (step or stride) for k in range(per_scene)]
    for w in ds.windows:
        assert w.stride == stride
        assert w.start + 19 * stride <= N_FRAMES - 1      # never past the scene's end: no crossing


@given(n=st.integers(0, 300), length=st.integers(1, 40), stride=st.integers(1, 4), step=st.integers(1, 10))
@settings(max_examples=200, deadline=None)
def test_windows_in_scene_formula(n, length, stride, step):
    brute = sum(1 for s in range(0, n, step) if s + (length - 1) * stride <= n - 1)
    assert D.windows_in_scene(n, length, stride, step) == brute


def test_items_are_the_scene_frames(synth_store, readers):
    ds = D.OGMSequenceDataset(synth_store, rate_hz=10.0, trajectory=True)
    for i in (0, len(ds) // 2 - 1, len(ds) // 2, len(ds) - 1):
        w = ds.windows[i]
        item = ds[i]
        r = readers[w.scene]
        want = r.ogm(slice(w.start, w.start + 19 * w.stride + 1, w.stride))
        assert item["ogm"].dtype == torch.float32 and item["ogm"].shape == (20, 128, 128)
        np.testing.assert_array_equal(item["ogm"].numpy(), want)
        assert item["scene"] == w.scene and item["start"] == w.start and item["stride"] == 2
        # planned trajectory relative to the current (last observed) frame, same stride
        t_cur = w.start + 4 * w.stride
        np.testing.assert_allclose(item["trajectory"].numpy(), r.planned_trajectory(t_cur, 15, w.stride), atol=1e-4)
        assert item["trajectory"].shape == (15, 3) and item["trajectory"].dtype == torch.float32
        np.testing.assert_allclose(item["pose"][4].numpy(), np.eye(4), atol=1e-6)


def test_rate_must_divide(synth_store):
    with pytest.raises(ValueError, match=r"not an integer multiple of the requested 15 Hz"):
        D.OGMSequenceDataset(synth_store, rate_hz=15.0)
    with pytest.raises(ValueError, match=r"not an integer multiple of the requested 30 Hz"):
        D.OGMSequenceDataset(synth_store, rate_hz=30.0)
    assert D.stride_for(20.0, 10.0) == 2
    assert D.stride_for(19.98, 10.0) == 2       # measured rates
    assert D.stride_for(10.0, 10.0) == 1        # Waymo
    assert D.stride_for(20.0, None) == 1
    with pytest.raises(ValueError, match="2.1"):
        D.stride_for(2.1, 10.0, where="keyframes")  # a keyframe store cannot give 10 Hz


def test_no_window_fits(synth_store):
    with pytest.raises(D.NoWindowsError, match=r"5 \+ 30 frames at 10 Hz \(69 store frames.*longest: 60 frames"):
        D.OGMSequenceDataset(synth_store, observed=5, future=30, rate_hz=10.0)


def test_splits_select_scenes(synth_store, tmp_path):
    ds = D.OGMSequenceDataset(synth_store, split="train")            # auto: nuscenes, then synthetic manifest
    assert set(ds.windows_per_scene()) == {"synth-0000", "synth-0001"}
    ds = D.OGMSequenceDataset(synth_store, split="train", split_kind="synthetic")
    assert len(ds) == 22
    with pytest.raises(ValueError, match="names none"):
        D.OGMSequenceDataset(synth_store, split="val")                # val is index % 5 == 4
    with pytest.raises(ValueError, match="unknown split"):
        D.OGMSequenceDataset(synth_store, split="nope")
    f = tmp_path / "one.json"
    f.write_text(json.dumps(["synth-0001"]))
    ds = D.OGMSequenceDataset(synth_store, split=str(f))
    assert set(ds.windows_per_scene()) == {"synth-0001"}
    assert {w.scene for w in ds.windows} == {"synth-0001"}
    ds = D.OGMSequenceDataset(synth_store, scenes=["synth-0000"])
    assert {w.scene for w in ds.windows} == {"synth-0000"}
    with pytest.raises(KeyError, match="synth-0042"):
        D.OGMSequenceDataset(synth_store, scenes=["synth-0042"])


def test_two_stores(synth_store):
    ds = D.OGMSequenceDataset([synth_store, synth_store])
    assert len(ds) == 44 and {w.store for w in ds.windows} == {0, 1}
    assert ds[30]["store"] == 1


# ------------------------------------------------------------------------------------------------
# Modalities
# ------------------------------------------------------------------------------------------------

def test_cameras_maps_location(synth_store, readers):
    ds = D.OGMSequenceDataset(synth_store, cameras=True, maps=True)
    i = len(ds) - 1                       # synth-0001, location singapore-onenorth
    w = ds.windows[i]
    item = ds[i]
    r = readers[w.scene]
    assert item["camera"].shape == (5, 6, 3, 224, 224) and item["camera"].dtype == torch.uint8
    for k in range(5):
        np.testing.assert_array_equal(item["camera"][k].numpy(), r.camera_images(w.start + k * w.stride))
    assert item["map"].shape == (20, 3, 128, 128) and item["map"].dtype == torch.uint8
    np.testing.assert_array_equal(item["map"].numpy(), r.group["map"][w.start:w.start + 39:2])
    assert item["location"].shape == (len(D.LOCATIONS),)
    assert D.LOCATIONS[:4] == ("boston-seaport", "singapore-onenorth", "singapore-queenstown",
                               "singapore-hollandvillage")
    assert int(item["location"].argmax()) == 1 and item["location"].sum() == 1
    assert int(ds[0]["location"].argmax()) == 0          # synth-0000: boston-seaport
    assert D.location_one_hot("location_zz")[-1] == 1     # unknown -> "other"


def test_reversed_cameras_are_those_of_the_new_observed_frames(synth_store, readers):
    ds = D.OGMSequenceDataset(synth_store, cameras=True)
    w = ds.windows[3]
    item = ds.get(3, augmentation="reverse+mirror")
    r = readers[w.scene]
    for k in range(5):   # new observed frame k is old frame 19 - k; images are not mirrored
        np.testing.assert_array_equal(item["camera"][k].numpy(), r.camera_images(w.start + (19 - k) * w.stride))


def test_one_slice_per_array(synth_store):
    ds = D.OGMSequenceDataset(synth_store, cameras=True, maps=True, trajectory=True)
    calls: dict[str, int] = {}

    class Counting:
        def __init__(self, name, a):
            self.name, self.a = name, a

        def __getitem__(self, sel):
            calls[self.name] = calls.get(self.name, 0) + 1
            assert isinstance(sel, slice)
            return self.a[sel]

        def get_orthogonal_selection(self, sel):
            calls[self.name] = calls.get(self.name, 0) + 1
            return self.a.get_orthogonal_selection(sel)

    arrays = ds._scene_arrays(0, "synth-0000")
    for k in list(arrays):
        arrays[k] = Counting(k, arrays[k])
    ds[5]
    assert calls == {"ogm": 1, "map": 1, "ego_pose": 1, "camera_index": 1, "camera": 1}
    # chunk arithmetic of the docstring: 20 frames at stride 2 (39 store frames) touch <= 3 chunks of 32
    assert max(D.chunks_touched(s, 20, 2) for s in range(200)) == 3
    assert max(D.chunks_touched(s, 35, 2) for s in range(200)) == 4


def test_pickle_drops_handles(synth_store):
    ds = D.OGMSequenceDataset(synth_store)
    a = ds[0]["ogm"]
    assert ds.store_index._handles
    clone = pickle.loads(pickle.dumps(ds))
    assert clone.store_index._handles == {}
    np.testing.assert_array_equal(clone[0]["ogm"].numpy(), a.numpy())


def test_dataloader_two_workers(synth_store):
    ds = D.OGMSequenceDataset(synth_store, maps=True, trajectory=True, cameras=True, augment=True, seed=3)
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True, num_workers=2,
                                         generator=torch.Generator().manual_seed(0))
    batches = []
    for b in loader:
        batches.append(b)
        if len(batches) == 2:
            break
    b = batches[0]
    assert b["ogm"].shape == (4, 20, 128, 128) and b["ogm"].dtype == torch.float32
    assert b["map"].shape == (4, 20, 3, 128, 128)
    assert b["camera"].shape == (4, 5, 6, 3, 224, 224)
    assert b["trajectory"].shape == (4, 15, 3) and b["pose"].shape == (4, 20, 4, 4)
    assert b["augmentation"].shape == (4, D.NUM_AUGMENTATIONS) and (b["augmentation"].sum(1) == 1).all()
    assert b["location"].shape == (4, len(D.LOCATIONS))
    assert isinstance(b["scene"], list) and all(s.startswith("synth-") for s in b["scene"])
    assert b["start"].dtype == torch.int64
    # each batch element is the item of its window under its augmentation
    i = ds.windows.index(D.Window(int(b["store"][0]), b["scene"][0], int(b["start"][0]), 2))
    ref = ds.get(i, augmentation=D.Augmentation.from_one_hot(b["augmentation"][0]))
    np.testing.assert_array_equal(ref["ogm"].numpy(), b["ogm"][0].numpy())


# ------------------------------------------------------------------------------------------------
# Augmentations
# ------------------------------------------------------------------------------------------------

def test_codes():
    assert len(D.AUGMENTATIONS) == 16 and len(set(D.AUGMENTATIONS)) == 16
    assert D.AUGMENTATIONS[:8] == ("identity", "rot90", "rot180", "rot270", "mirror", "mirror+rot90",
                                   "mirror+rot180", "mirror+rot270")
    assert D.AUGMENTATIONS[8] == "reverse" and D.AUGMENTATIONS[15] == "reverse+mirror+rot270"
    for c in range(16):
        a = D.Augmentation(c)
        assert a.code == 8 * a.reverse + 4 * a.mirror + a.rot
        assert D.Augmentation.of(a.name) == a == D.Augmentation.from_parts(a.rot, a.mirror, a.reverse)
        v = a.one_hot()
        assert v.dtype == np.float32 and v.sum() == 1 and v[c] == 1
        assert D.Augmentation.from_one_hot(torch.from_numpy(v)) == a
    with pytest.raises(ValueError):
        D.Augmentation(16)
    with pytest.raises(ValueError, match="unknown augmentation"):
        D.Augmentation.of("flip")


def test_supported_augmentations():
    assert D.supported_augmentations(GridSpec((128, 128), 0.5)) == list(range(16))
    rect = D.supported_augmentations(GridSpec((128, 64), 0.5))
    assert {D.AUGMENTATIONS[c] for c in rect} == {"identity", "rot180", "mirror", "mirror+rot180", "reverse",
                                                 "reverse+rot180", "reverse+mirror", "reverse+mirror+rot180"}
    ahead = D.supported_augmentations(GridSpec((128, 128), 0.5, ego_offset_m=(-10.0, 0.0)))
    assert {D.AUGMENTATIONS[c] for c in ahead} == {"identity", "mirror", "reverse", "reverse+mirror"}
    with pytest.raises(ValueError, match="centred"):
        D.augment_grids(np.zeros((2, 128, 128)), "rot90", grid=GridSpec((128, 128), 0.5, ego_offset_m=(-10.0, 0.0)))


def _random_sample(rng, T=8, H=16, W=16, observed=3):
    yaw = np.cumsum(rng.normal(0, 0.1, T))
    xy = np.cumsum(rng.normal(1.0, 0.5, (T, 2)), axis=0)
    P = np.tile(np.eye(4), (T, 1, 1))
    P[:, 0, 0], P[:, 0, 1], P[:, 1, 0], P[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    P[:, :2, 3] = xy
    P[:, 2, 3] = rng.normal(0, 0.1, T)
    rel = np.linalg.inv(P[observed - 1]) @ P
    return dict(ogm=rng.random((T, H, W)).astype(np.float32), map=(rng.random((T, 3, H, W)) > 0.5).astype(np.uint8),
                pose=rel, trajectory=rel[observed:, :3, 3].copy(), augmentation=D.Augmentation(0).one_hot())


@pytest.mark.parametrize("code", range(16))
def test_inverse_restores_the_input(code):
    rng = np.random.default_rng(code)
    s = _random_sample(rng)
    a = D.apply_augmentation(s, code, observed=3)
    assert a["augmentation"][code] == 1
    back = D.invert_augmentation(a, code, observed=3)
    np.testing.assert_array_equal(back["ogm"], s["ogm"])
    np.testing.assert_array_equal(back["map"], s["map"])
    np.testing.assert_allclose(back["pose"], s["pose"], atol=1e-9)
    np.testing.assert_allclose(back["trajectory"], s["trajectory"], atol=1e-9)
    assert back["augmentation"][0] == 1
    if code:
        assert not np.array_equal(a["ogm"], s["ogm"])
    # augmented poses stay rigid, the current frame stays the identity
    R = a["pose"][:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(a["pose"][2], np.eye(4), atol=1e-9)
    # the same on torch tensors, batched, and on points alone (spatial codes)
    t = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in s.items()}
    tb = D.invert_augmentation(D.apply_augmentation(t, code, observed=3), code, observed=3)
    assert torch.equal(tb["ogm"], t["ogm"]) and torch.allclose(tb["pose"], t["pose"], atol=1e-9)
    np.testing.assert_array_equal(D.apply_augmentation(t, code, 3)["ogm"].numpy(), a["ogm"])
    x = rng.random((2, 4, 5, 16, 16))
    np.testing.assert_array_equal(D.invert_grids(D.augment_grids(x, code), code), x)
    p = rng.normal(size=(7, 3))
    np.testing.assert_allclose(D.invert_points(D.augment_points(p, code), code), p)


def test_mirror_and_rotation_by_hand():
    grid = GridSpec((128, 128), 1 / 3)
    rel = np.tile(np.eye(4), (3, 1, 1))
    rel[2, :3, 3] = (5.1, 3.1, 0.0)            # the future frame is forward-left of the current one (not on a cell border)
    ogm = np.full((3, 128, 128), 0.5, np.float32)
    r, c = grid.cell_index(np.array([5.1, 3.1]))
    ogm[1, r, c] = 1.0
    s = dict(ogm=ogm, pose=rel, trajectory=rel[2:, :3, 3])
    m = D.apply_augmentation(s, "mirror", observed=2, grid=grid)
    np.testing.assert_allclose(m["trajectory"][0], (5.1, -3.1, 0.0))          # forward-right
    r2, c2 = grid.cell_index(m["trajectory"][0, :2])
    assert m["ogm"][1, r2, c2] == 1.0 and (r2, c2) == (r, 127 - c)
    q = D.apply_augmentation(s, "rot90", observed=2, grid=grid)
    np.testing.assert_allclose(q["trajectory"][0], (-3.1, 5.1, 0.0), atol=1e-12)  # forward -> left
    r3, c3 = grid.cell_index(q["trajectory"][0, :2])
    assert q["ogm"][1, r3, c3] == 1.0
    with pytest.raises(ValueError, match="needs the window's poses"):
        D.apply_augmentation(dict(trajectory=rel[2:, :3, 3]), "reverse", observed=2)


@pytest.mark.parametrize("code", range(16))
def test_trajectory_lands_on_the_augmented_cell(synth_store, code):
    """Mark, in the frame that becomes the current one, the cell of the ego position that becomes
    future point j; after augmentation the augmented trajectory's point j must hit the marked cell."""
    ds = D.OGMSequenceDataset(synth_store, trajectory=True, location=False)
    grid = ds.grid
    item = ds.get(4, augmentation=0)
    pose = item["pose"].numpy().astype(np.float64)
    T, O = 20, 5
    aug = D.Augmentation(code)
    frame = (lambda i: T - 1 - i) if aug.reverse else (lambda i: i)
    ogm = np.full((T, 128, 128), 0.5, np.float32)
    for j in (0, 7, 14):
        # position of original frame frame(O + j) in the ego frame of original frame frame(O - 1)
        p = (np.linalg.inv(pose[frame(O - 1)]) @ pose[frame(O + j)])[:3, 3]
        r, c = grid.cell_index(p[:2])
        assert grid.contains_cell(np.array([r, c]))
        ogm[frame(O - 1), r, c] = 1.0
    out = ds.get(4, augmentation=code)
    a = D.apply_augmentation(dict(ogm=ogm, pose=pose, trajectory=item["trajectory"].numpy()), code, O, grid)
    np.testing.assert_allclose(a["trajectory"], out["trajectory"].numpy(), atol=1e-4)
    np.testing.assert_allclose(a["pose"], out["pose"].numpy(), atol=1e-4)
    for j in (0, 7, 14):
        r, c = grid.cell_index(a["trajectory"][j, :2])
        assert a["ogm"][O - 1, r, c] == 1.0, (aug.name, j)
    # the dataset applies the same transform to the OGMs it reads
    np.testing.assert_array_equal(out["ogm"].numpy(), D.augment_grids(item["ogm"].numpy(), code))


def test_dataset_augmentation_draws(synth_store):
    ds = D.OGMSequenceDataset(synth_store, augment=True, seed=11)
    codes = [int(ds[i]["augmentation"].argmax()) for i in range(len(ds))]
    assert len(set(codes)) > 4
    assert codes == [int(ds[i]["augmentation"].argmax()) for i in range(len(ds))]   # same seed, same draws
    ds.set_epoch(1)
    assert codes != [int(ds[i]["augmentation"].argmax()) for i in range(len(ds))]
    only = D.OGMSequenceDataset(synth_store, augment=["identity", "mirror"], seed=0)
    assert {int(only[i]["augmentation"].argmax()) for i in range(len(only))} <= {0, 4}
    plain = D.OGMSequenceDataset(synth_store)
    assert all(int(plain[i]["augmentation"].argmax()) == 0 for i in range(3))


def test_docs_example_runs(synth_store):
    """The dataset example of docs/lopr_models.md, on the synthetic store."""
    from pathlib import Path
    text = (Path(__file__).resolve().parents[1] / "docs" / "lopr_models.md").read_text()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    assert 'store = "data.zarr"' in code
    code = code.replace('store = "data.zarr"', f"store = {str(synth_store)!r}")
    env: dict = {}
    exec(compile(code, "docs/lopr_models.md", "exec"), env)
    assert env["original"].shape == (20, 128, 128) and len(env["ds"]) == 22
