"""The ego-motion warp baselines: exact on maps moved by a known ego motion, deterministic, any horizon."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lopr_models import create_model, list_models
from lopr_models.models.ego_warp import warp_last_frame

RES = 1.0 / 3.0
H = W = 32


def pose(x: float, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    m[:2, 3] = x, y
    return m


def world_scene(rng) -> np.ndarray:
    """A large world grid (cells of RES) the ego drives through; returns (WORLD, WORLD) probabilities."""
    return rng.uniform(0.0, 1.0, size=(200, 200)).astype(np.float32)


def ego_view(world: np.ndarray, ego_row: int, ego_col: int) -> np.ndarray:
    """The H x W ego grid when the ego's cell is at (ego_row, ego_col) of the world grid (no rotation):
    row 0 of the ego grid is the far-forward edge, as in ogmkit (x forward = decreasing row)."""
    return world[ego_row - H // 2: ego_row + H // 2, ego_col - W // 2: ego_col + W // 2].copy()


def _window(rows_per_frame: list[int], t_obs: int):
    """A drive forward (world rows decreasing) by a known number of cells per frame: the observed
    grids, every frame's ego pose in the last observed frame, and the true future grids."""
    world = world_scene(np.random.default_rng(0))
    pos = np.cumsum([0] + rows_per_frame)           # cells driven so far, frame by frame
    grids = [ego_view(world, 150 - int(p), 100) for p in pos]
    x = pos * RES                                   # metres forward, world frame
    last = x[t_obs - 1]
    poses = np.stack([pose(xi - last) for xi in x])  # in the last observed ego frame
    return (torch.tensor(np.stack(grids[:t_obs]))[None], torch.tensor(poses)[None],
            np.stack(grids[t_obs:]))


def _entered(k_rows: int) -> np.ndarray:
    """Cells that came into view after driving ``k_rows`` cells forward: the top rows."""
    m = np.zeros((H, W), bool)
    m[:k_rows] = True
    return m


def test_both_warps_are_registered_and_have_no_parameters():
    assert {"ego_warp_cv", "ego_warp_plan"} <= set(list_models())
    for name in ("ego_warp_cv", "ego_warp_plan"):
        m = create_model(name)
        assert sum(p.numel() for p in m.parameters()) == 0 and m.conditioning_keys == ("pose",)
        assert not m.is_stochastic


def test_constant_velocity_is_exact_on_a_map_moved_by_the_ego_except_where_cells_enter():
    observed, poses, truth = _window([3] * 9, t_obs=5)           # 1 m per frame, 5 observed + 5 future
    out = create_model("ego_warp_cv").predict(observed.float(), horizon=5, num_samples=2,
                                              conditioning={"pose": poses})
    assert out.shape == (1, 2, 5, H, W) and torch.equal(out[:, 0], out[:, 1])
    for k in range(5):
        entered = _entered(3 * (k + 1))
        np.testing.assert_array_equal(out[0, 0, k].numpy()[~entered], truth[k][~entered])
        assert np.all(out[0, 0, k].numpy()[entered] == 0.5)


def test_the_planned_warp_follows_an_uneven_trajectory_the_constant_velocity_cannot():
    steps = [3, 3, 3, 3, 1, 4, 2, 5, 3]                          # speed changes after the observed frames
    observed, poses, truth = _window(steps, t_obs=5)
    plan = create_model("ego_warp_plan").predict(observed.float(), 5, conditioning={"pose": poses})[0, 0]
    cv = create_model("ego_warp_cv").predict(observed.float(), 5, conditioning={"pose": poses})[0, 0]
    driven = np.cumsum(steps[4:])
    for k in range(5):
        entered = _entered(int(driven[k]))
        np.testing.assert_array_equal(plan[k].numpy()[~entered], truth[k][~entered])
    assert not torch.equal(plan, cv)


def test_a_quarter_turn_is_exact():
    rng = np.random.default_rng(1)
    last = torch.tensor(rng.uniform(size=(1, H, W)).astype(np.float32))
    turn = torch.tensor([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)[:, None]
    out = warp_last_frame(last, turn, RES)                      # the future frame yawed +90 deg (left)
    # a 90 deg yaw of a centred even grid maps cells onto cells: the grid rotates by a quarter
    np.testing.assert_array_equal(out[0, 0].numpy(), np.rot90(last[0].numpy(), k=-1))


def test_rollout_to_30_deterministic_and_clear_errors():
    observed, poses, _ = _window([3] * 34, t_obs=5)
    m = create_model("ego_warp_cv")
    a = m.predict(observed.float(), 30, conditioning={"pose": poses[:, :5]})
    b = m.predict(observed.float(), 30, conditioning={"pose": poses[:, :5]})
    assert a.shape == (1, 1, 30, H, W) and torch.equal(a, b)
    assert float(a[0, 0, -1].eq(0.5).float().mean()) == 1.0            # 30 m forward: all new ground
    with pytest.raises(ValueError, match="needs conditioning\\['pose'\\]"):
        m.predict(observed.float(), 5)
    with pytest.raises(ValueError, match="needs the poses of 5 observed \\+ 30 future frames"):
        create_model("ego_warp_plan").predict(observed.float(), 30, conditioning={"pose": poses[:, :10]})


def test_the_evaluation_harness_feeds_the_warps_their_poses(synth_store):
    from lopr_models.evaluation import evaluate
    models = [(n, create_model(n)) for n in ("fixed_frame", "ego_warp_cv", "ego_warp_plan")]
    res = evaluate(synth_store, None, models, horizons=(15,), samples=1, max_sequences=2, batch_size=2,
                   speed_runs=1, recon_frames=None)
    assert [r.horizons[15].n_sequences for r in res] == [2, 2, 2]
    scores = [r.horizons[15].is_mean for r in res]
    assert all(np.isfinite(scores)) and scores[1] != scores[0]        # the warp moves the grid


def test_observed_frames_moved_to_the_last_observed_ego_frame_stand_still():
    """to_last_observed: every observed frame of a drive, seen from the last observed ego frame, is
    the last frame where the frame saw that world (cells the earlier frame did not see: unknown)."""
    from lopr_models.ego_frame import to_last_observed

    steps = [3, 1, 4, 2, 2, 2]
    observed, poses, _ = _window(steps, t_obs=5)
    aligned = to_last_observed(observed.float(), poses[:, :5], RES)[0].numpy()
    last = observed[0, -1].numpy()
    driven = np.cumsum(steps[:4][::-1])[::-1]                    # cells the ego drove from frame t to the last
    for t in range(4):
        unseen = _entered(int(driven[t]))                        # ahead of what frame t saw
        np.testing.assert_array_equal(aligned[t][~unseen], last[~unseen])
        assert np.all(aligned[t][unseen] == 0.5)
    np.testing.assert_array_equal(aligned[4], last)


@pytest.mark.parametrize("option, warp", [("cv", "ego_warp_cv"), ("plan", "ego_warp_plan")])
def test_the_fixed_frame_in_the_last_observed_ego_frame_is_the_ego_warp(option, warp):
    """MODEL::ego=cv|plan runs MODEL in the last observed ego frame; the fixed frame run there and
    moved to the future ego frames is exactly the ego warp (any poses, turns included)."""
    from lopr_models.checkpoint import describe_model, load_model

    g = torch.Generator().manual_seed(0)
    observed = torch.rand(2, 5, H, W, generator=g)
    yaw = torch.linspace(-0.3, 0.2, 10, dtype=torch.float64)
    poses = torch.stack([torch.tensor(pose(0.7 * (t - 4), 0.2 * (t - 4) ** 2 / 4, float(yaw[t]) - float(yaw[4])))
                         for t in range(10)])[None].repeat(2, 1, 1, 1)
    model = load_model(f"fixed_frame::ego={option}")
    assert describe_model(f"fixed_frame::ego={option}")[0] == f"fixed_frame+ego:{option}"
    assert model.conditioning_keys == ("pose",) and not model.is_stochastic
    out = model.predict(observed, 5, 3, conditioning={"pose": poses})
    ref = create_model(warp).predict(observed, 5, 3, conditioning={"pose": poses})
    assert torch.equal(out, ref)
    with pytest.raises(ValueError, match="ego=cv"):
        load_model("fixed_frame::ego=sideways")
    with pytest.raises(ValueError, match="conditioning\\['pose'\\]"):
        model.predict(observed, 5, 1)


def _coarse_window(res: float, cells_per_frame: int, frames: int):
    """A drive forward on a world of ``res``-metre cells: all its grids and world-from-ego poses."""
    world = world_scene(np.random.default_rng(1))
    pos = np.arange(frames) * cells_per_frame
    grids = np.stack([ego_view(world, 150 - int(p), 100) for p in pos])
    return grids, np.stack([pose(p * res) for p in pos])


def test_the_warps_take_the_cell_size_of_the_store_they_forecast():
    """On a store of 0.5 m cells, the default (1/3 m) geometry moves each frame by 4.5 cells instead of
    3; use_grid gives every part of a model (wrapped and filled ones too) the store's geometry."""
    from ogmkit.grid import GridSpec
    from lopr_models.checkpoint import load_model
    from lopr_models.models.base import use_grid

    grids, world_poses = _coarse_window(0.5, 3, 10)
    last_inv = np.linalg.inv(world_poses[4])
    poses = torch.tensor(np.stack([last_inv @ p for p in world_poses]))[None]
    observed, truth = torch.tensor(grids[:5])[None].float(), grids[5:]
    grid = GridSpec(shape=(H, W), resolution_m=0.5)
    default = create_model("ego_warp_cv").predict(observed, 5, conditioning={"pose": poses})[0, 0].numpy()
    adopted = use_grid(create_model("ego_warp_cv"), grid)
    out = adopted.predict(observed, 5, conditioning={"pose": poses})[0, 0].numpy()
    for k in range(5):
        seen = ~_entered(3 * (k + 1))
        np.testing.assert_array_equal(out[k][seen], truth[k][seen])
        assert not np.array_equal(default[k][seen], truth[k][seen])
    nested = use_grid(load_model("fixed_frame::ego=cv::fill=ego_warp_plan"), grid)
    assert nested.config.resolution_m == nested.seen.config.resolution_m == nested.fill.config.resolution_m == 0.5
    lopr = use_grid(create_model("lopr_tiny", ego_frame="constant_velocity"),
                    GridSpec(shape=(H, W), resolution_m=0.25, ego_offset_m=(-2.0, 0.0)))
    assert lopr.ego_geometry == (0.25, (-2.0, 0.0))


def test_the_harness_gives_the_models_the_stores_grid(tmp_path):
    from ogmkit.grid import GridSpec
    from ogmkit.store import write_scene
    from lopr_models.evaluation import evaluate

    grids, world_poses = _coarse_window(0.5, 2, 24)
    store = tmp_path / "coarse.zarr"
    write_scene(store, "drive", (grids * 254).round().astype(np.uint8), world_poses,
                np.arange(24, dtype=np.int64) * 100_000, grid=GridSpec(shape=(H, W), resolution_m=0.5))
    warp = create_model("ego_warp_cv")
    res = evaluate(store, None, [("ego_warp_cv", warp)], horizons=(15,), samples=1, batch_size=2,
                   speed_runs=1, recon_frames=None)
    assert res[0].horizons[15].n_sequences > 0 and warp.config.resolution_m == 0.5
