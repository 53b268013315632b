"""Parallel builds: scenes shipped as descriptors (no tables in the workers), capped thread pools,
largest scenes first."""
from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ogmkit.build import BuildConfig, LocalExecutor, _jobs, build_scene, build_store, open_source
from ogmkit.sources.base import SourceSpec
from ogmkit.sources.descriptor import SceneDescriptor
from ogmkit.store import SceneReader, open_store

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def spec(synth_nuscenes) -> SourceSpec:
    return SourceSpec("nuscenes", str(synth_nuscenes), "v1.0-synth")


def test_a_descriptor_build_equals_the_table_build_without_the_tables(spec, monkeypatch):
    """Cameras and maps included; the tables are made unreachable for the descriptor build."""
    from ogmkit.sources.nuscenes import NuScenesSource

    cfg = BuildConfig()
    scene = open_source(spec).scenes()[1]
    want = build_scene(spec, scene, cfg)
    desc = pickle.loads(pickle.dumps(open_source(spec).describe(scene)))

    def no_tables(self):
        raise AssertionError("a descriptor build opened the dataset's tables")
    monkeypatch.setattr(NuScenesSource, "tables", property(no_tables))
    monkeypatch.setattr("ogmkit.build._SOURCES", {})
    got = build_scene(desc, scene, cfg)
    assert set(got.arrays) == set(want.arrays) and {"camera", "map"} <= set(got.arrays)
    for k in want.arrays:
        np.testing.assert_array_equal(got.arrays[k], want.arrays[k], err_msg=k)
    assert got.attrs == want.attrs


def test_a_descriptor_is_plain_data_and_builds_where_the_devkit_cannot_be_imported(spec, tmp_path):
    desc = open_source(spec).describe(open_source(spec).scenes()[0])
    blob = pickle.dumps(desc)
    assert b"nuscenes.nuscenes" not in blob and b"NuScenes" not in blob
    assert len(blob) < 2_000_000, len(blob)
    (tmp_path / "d.pkl").write_bytes(blob)
    code = (f"import sys, pickle; sys.modules['nuscenes'] = None\n"   # any import of the devkit fails
            f"from ogmkit.build import BuildConfig, build_scene\n"
            f"d = pickle.load(open({str(tmp_path / 'd.pkl')!r}, 'rb'))\n"
            f"r = build_scene(d, d.name, BuildConfig(maps=False))\n"
            f"print(r.arrays['ogm'].shape[0], 'camera' in r.arrays)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == [str(len(desc.timestamps)), "True"]


@pytest.fixture(scope="module")
def one_process(spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("one") / "one.zarr"
    return build_store(spec, out, BuildConfig(cameras=False)), open_store(out)


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_workers_run_with_capped_threads_and_build_what_one_process_builds(spec, one_process, tmp_path,
                                                                          start_method):
    """Forked workers (Linux's default) and spawned ones (macOS, Windows) alike."""
    assert LocalExecutor(2).threads >= 1 and LocalExecutor(1, threads=3).threads == 3
    reports, a = one_process
    ex = LocalExecutor(2, threads=1, start_method=start_method)
    two = build_store(spec, tmp_path / "two.zarr", BuildConfig(cameras=False), executor=ex)
    assert [r.status for r in two] == ["built", "built"]
    assert all(r.threads == {"numba": 1, "blas": 1} for r in two), [r.threads for r in two]
    b = open_store(tmp_path / "two.zarr")
    for r in reports:
        ra, rb = SceneReader(a, r.name), SceneReader(b, r.name)
        np.testing.assert_array_equal(ra.group["ogm"][:], rb.group["ogm"][:])
        np.testing.assert_array_equal(ra.group["map"][:], rb.group["map"][:])


def test_the_start_method_is_fork_on_linux_and_can_be_chosen(monkeypatch):
    from ogmkit.build import default_start_method
    monkeypatch.delenv("OGMKIT_START_METHOD", raising=False)
    assert default_start_method() == ("fork" if sys.platform.startswith("linux") else "spawn")
    monkeypatch.setenv("OGMKIT_START_METHOD", "spawn")
    assert LocalExecutor(2).start_method == "spawn"


def test_jobs_go_largest_first_and_stay_specs_in_process(spec):
    src = open_source(spec)
    names = src.scenes()
    in_proc = _jobs(src, spec, names, in_process=True)
    assert [j for _, j in in_proc] == [spec] * len(names)
    shipped = _jobs(src, spec, names, in_process=False)
    assert all(isinstance(j, SceneDescriptor) for _, j in shipped)
    work = [j.work for _, j in shipped]
    assert work == sorted(work, reverse=True) and sorted(s for s, _ in shipped) == sorted(names)


def test_an_in_process_build_leaves_the_callers_torch_threads_as_they_were(spec, tmp_path):
    """Numba's kernels share torch's OpenMP runtime; a build in the caller's process must not leave
    torch running on every core afterwards (it did: 1 thread before, 2 after, on this 2-core machine)."""
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        build_store(spec, tmp_path / "s.zarr", BuildConfig(cameras=False, maps=False))
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def _inherited_state() -> tuple[bool, bool, int]:
    import gc
    from ogmkit.kernels.raycast import ism_state_kernel
    return "zarr" in sys.modules, bool(ism_state_kernel.signatures), gc.get_freeze_count()


def test_forked_workers_inherit_the_kernels_and_zarr_and_the_parent_unfreezes():
    """A worker forked from the warm main process must not import Zarr or load Numba's target again
    (0.2 s and 0.3 s of CPU per worker); the parent's objects are frozen only while it forks."""
    import gc
    if sys.platform != "linux":
        pytest.skip("fork workers are the Linux default")
    before = gc.get_freeze_count()
    ex = LocalExecutor(2, threads=1, start_method="fork").start()
    try:
        assert gc.get_freeze_count() == before
        has_zarr, compiled, frozen = ex._pool.submit(_inherited_state).result()
        assert has_zarr and compiled and frozen > 0
    finally:
        ex.close()


def test_the_cli_freezes_the_collector_only_when_it_is_the_program(tmp_path):
    """``gc.freeze()`` on the way out skips the shutdown collections of a command's process; an
    in-process call (a test, a notebook) must keep its collector as it was."""
    import gc
    from ogmkit.cli.main import main
    before = gc.get_freeze_count()
    with pytest.raises(SystemExit) as e:
        main(["validate", str(tmp_path / "absent.zarr")])
    assert e.value.code == 1 and gc.get_freeze_count() == before     # 1: the store has faults
    code = "import gc, sys; from ogmkit.cli.errors import run_cli; import typer; app = typer.Typer(); " \
           "app.command()(lambda: None); sys.argv = ['x']; \n" \
           "try:\n    run_cli(app, 'x')\nexcept SystemExit:\n    print(gc.get_freeze_count() > 0)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True"
