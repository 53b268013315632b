"""CLI entry points, driven with typer's CliRunner."""
from __future__ import annotations

import json

from typer.testing import CliRunner

from ogmkit.cli.main import app

runner = CliRunner()


def test_synth_nuscenes_cli(tmp_path):
    out = tmp_path / "ds"
    r = runner.invoke(app, ["synth", "nuscenes", "--out", str(out), "--scenes", "1", "--seconds", "0.5",
                            "--no-cameras", "--location", "singapore-queenstown"])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "synth_manifest.json").read_text())
    assert m["scenes"][0]["location"] == "singapore-queenstown" and m["scenes"][0]["sweeps"] == 10
    # A second run on the same folder is refused with a clear message and exit code 2.
    r = runner.invoke(app, ["synth", "nuscenes", "--out", str(out), "--seconds", "0.5", "--no-cameras"])
    assert r.exit_code == 2 and "exists and is not empty" in " ".join(r.output.split())


def test_synth_rejects_unknown_location(tmp_path):
    r = runner.invoke(app, ["synth", "nuscenes", "--out", str(tmp_path / "x"), "--location", "mars"])
    assert r.exit_code != 0 and "unknown location" in " ".join(r.output.split())
