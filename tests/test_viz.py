"""ogmkit viz: every kind of output rendered from the synthetic store and checked."""
from __future__ import annotations

import numpy as np
from PIL import Image
from typer.testing import CliRunner

from ogmkit.cli.main import app
from ogmkit.grid import GridSpec
from ogmkit.store import SceneReader, open_store
from ogmkit.viz import UNKNOWN_RGB, GridPainter, render_forecast

runner = CliRunner()


def gif_frames(path):
    im = Image.open(path)
    out = []
    for i in range(im.n_frames):
        im.seek(i)
        out.append(np.asarray(im.convert("RGB")))
    return out


def test_scene_gif_frame_count_size_and_motion(synth_store, tmp_path):
    out = tmp_path / "scene.gif"
    r = runner.invoke(app, ["viz", str(synth_store), "--scene", "synth-0000", "--frames", "0:40", "--stride", "2",
                            "--out", str(out)])
    assert r.exit_code == 0, r.output
    frames = gif_frames(out)
    assert len(frames) == 20
    assert frames[0].shape == (512, 512, 3)
    # The ego drives: the picture changes between frames.
    assert np.mean(np.any(frames[0] != frames[-1], axis=-1)) > 0.02
    assert all(np.any(a != b) for a, b in zip(frames, frames[1:]))


def test_scene_png_with_cameras_maps_and_trajectory(synth_store, tmp_path):
    out = tmp_path / "frame.png"
    r = runner.invoke(app, ["viz", str(synth_store), "--scene", "synth-0001", "--frames", "30", "--cameras",
                            "--maps", "--trajectory", "2", "--out", str(out)])
    assert r.exit_code == 0, r.output
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[0] == 512 and img.shape[1] > 512 + 500            # grid + camera mosaic
    assert (np.abs(img[:, :512].astype(int) - [220, 30, 200]).sum(-1) == 0).sum() > 20   # trajectory dots
    assert (np.abs(img[:, :512].astype(int) - [255, 140, 0]).sum(-1) == 0).sum() > 50    # the ego


def test_scene_mp4(synth_store, tmp_path):
    import imageio.v2 as imageio
    out = tmp_path / "scene.mp4"
    r = runner.invoke(app, ["viz", str(synth_store), "--scene", "synth-0000", "--frames", "0:30", "--out", str(out)])
    assert r.exit_code == 0, r.output
    with imageio.get_reader(out) as rd:
        frames = [f for f in rd]
    assert len(frames) == 30 and frames[0].shape[:2] == (512, 512)
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 1.0


def test_unknown_is_distinct_from_free_and_occupied():
    g = GridSpec()
    p = np.full(g.shape, 0.5, np.float32)
    p[:10] = 0.0
    p[10:20] = 1.0
    img = GridPainter(g, zoom=1, ego_box=None).ogm(p)
    assert (img[0, 0] == 255).all() and (img[15, 0] == 0).all() and (img[100, 0] == UNKNOWN_RGB).all()


def test_sweep_view(synth_nuscenes, tmp_path):
    import json
    sd = json.loads((synth_nuscenes / "v1.0-synth" / "sample_data.json").read_text())
    token = next(r["token"] for r in sd if r["is_key_frame"] and "LIDAR_TOP" in r["filename"])
    out = tmp_path / "sweep.png"
    r = runner.invoke(app, ["viz", "sweep", str(synth_nuscenes), "--sample-data", token, "--out", str(out)])
    assert r.exit_code == 0, r.output
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape == (512, 1030, 3)
    left = img[:, :512].astype(int)
    green = (np.abs(left - [40, 160, 40]).sum(-1) == 0).sum()
    red = (np.abs(left - [210, 30, 30]).sum(-1) == 0).sum()
    assert green > 1000 and red > 100


def test_forecast_strip_and_gif(synth_store, tmp_path):
    sr = SceneReader(open_store(synth_store), "synth-0000")
    seq = sr.ogm(slice(0, 40, 2))
    obs, tgt = seq[:5], seq[5:]
    samples = np.stack([tgt, np.repeat(obs[-1:], len(tgt), 0)])
    is_values = np.arange(samples.shape[0] * len(tgt), dtype=float).reshape(samples.shape[0], len(tgt))
    gif = render_forecast(obs, tgt, samples, sr.grid, tmp_path / "f.gif", is_values=is_values)
    frames = gif_frames(gif)
    assert len(frames) == 5 + 15
    assert frames[0].shape == (384, 3 * 384 + 2 * 4, 3)
    assert np.any(frames[6] != frames[19])
    png = render_forecast(obs, tgt, samples, sr.grid, tmp_path / "f.png")
    assert np.asarray(Image.open(png)).shape[0] == 20 * 384


def test_viz_errors_are_clear(synth_store, tmp_path):
    r = runner.invoke(app, ["viz", str(synth_store), "--scene", "nope", "--out", str(tmp_path / "x.gif")])
    assert r.exit_code == 2 and "nope" in r.output
    r = runner.invoke(app, ["viz", str(synth_store), "--scene", "synth-0000", "--out", str(tmp_path / "x.bmp")])
    assert r.exit_code == 2 and "unsupported format" in r.output
