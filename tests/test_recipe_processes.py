"""A recipe's stage processes end with the runner that started them (a killed ``lopr recipe run`` must
not leave stages training on, writing into run directories a restarted run uses)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

RUNNER = '''
import multiprocessing as mp, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from lopr_models.recipes.runner import exit_with_parent


def stage_with_a_worker() -> int:
    """A stage that starts its own worker process (as a store build does) and works on."""
    worker = mp.get_context("spawn").Process(target=time.sleep, args=(120,))
    worker.start()
    return worker.pid


if __name__ == "__main__":
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=exit_with_parent,
                             initargs=(os.getpid(), 0.05)) as pool:
        print(pool.submit(os.getpid).result(), pool.submit(stage_with_a_worker).result(), flush=True)
        pool.submit(time.sleep, 120)
        time.sleep(120)
'''


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state not in ("Z", "X")               # a zombie nobody reaps has ended


def test_stage_process_and_its_workers_end_when_the_runner_is_killed(tmp_path):
    if not Path("/proc/self/status").exists():
        import pytest
        pytest.skip("needs /proc to watch the stage process")
    script = tmp_path / "runner.py"
    script.write_text(RUNNER)
    runner = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    try:
        child, worker = map(int, runner.stdout.readline().split())
        assert _alive(child) and _alive(worker)
        runner.send_signal(signal.SIGKILL)          # no cleanup in the runner: the pool cannot stop its worker
        runner.wait(10)
        deadline = time.monotonic() + 15
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child), "the stage process outlived its runner"
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(worker), "the stage's own worker outlived the runner"
    finally:
        runner.kill()
