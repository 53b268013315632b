"""Running a recipe: stages in order, ``jobs`` at a time in processes of their own, resumable."""
from __future__ import annotations

import json
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, Callable, Mapping

from .report import write_report
from .table import write_model_table
from .spec import DONE, RecipeError, closure, expand, load_recipe, refs, resolve
from .stages import run_stage

__all__ = ["run_recipe"]


def exit_with_parent(parent_pid: int, interval: float = 1.0) -> None:
    """Pool-process initializer: end this stage process when the runner that started it is gone.

    A killed ``lopr recipe run`` (Ctrl-C twice, ``kill``, a lost session) would otherwise leave its stage
    processes training on, writing checkpoints into run directories that a restarted run is using.
    A daemon thread polls the parent pid (portable, unlike Linux's ``PR_SET_PDEATHSIG``). The stage's
    own worker processes (a store build's or a synthetic world's pool) are killed first: they would
    otherwise finish their scene on a core that the next run needs."""
    import multiprocessing
    import threading

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(interval)
        for worker in multiprocessing.active_children():
            worker.kill()
        os._exit(70)                        # no cleanup: the stage's own files stay as a resume point

    threading.Thread(target=watch, name="exit-with-runner", daemon=True).start()


class _InProcess:
    """A stand-in for the process pool that runs each stage at once, in this process (``jobs=0``)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn, *args):
        from concurrent.futures import Future

        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as e:          # noqa: BLE001  (re-raised by fut.result())
            fut.set_exception(e)
        return fut


def _failure_line(name: str, error: BaseException, running: list[str]) -> str:
    """What the runner says the moment a stage fails: the error, and what it still waits for."""
    from ogmkit.cli.errors import one_line

    line = f"{name}: failed: {one_line(error)}"
    if running:
        line += (f"; no stage starts now; waiting for {', '.join(running)} to finish (their results are kept; "
                 "Ctrl-C stops them, and a rerun resumes)")
    return line


def run_recipe(path: str | os.PathLike, out: str | os.PathLike, size: str = "full", jobs: int = 1,
               threads: int = 1, reuse: Mapping[str, str] | None = None, stores: Mapping[str, str] | None = None,
               publish: str | os.PathLike | None = None, only: list[str] | None = None,
               say: Callable[[str], None] = print) -> dict:
    """Run (or resume) the recipe at ``path`` in ``out``; see the module docstring.

    ``jobs``: stages at a time, each in a process of its own (0: one at a time in this process).
    ``stores``: stage name -> an existing output to use instead of running the stage (e.g. a store the
    tests already built). ``only``: run just these stages and what they need (the report then covers
    what is done). Returns the summary written to ``out/summary.json``.
    """
    recipe = load_recipe(path, size)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = expand(recipe, dict(reuse or {}))
    if only:
        unknown = [n for n in only if n not in stages]
        if unknown:
            raise RecipeError(f"{recipe['_path']}: no stage {unknown} (stages: {', '.join(stages)})")
        keep = {m for n in only for m in closure(stages, n)}
        stages = {n: st for n, st in stages.items() if n in keep}
    outputs: dict[str, Any] = {}
    info: dict[str, dict] = {}
    for name, value in (stores or {}).items():
        outputs[name] = str(value)
        info[name] = {"kind": "given", "output": str(value), "seconds": 0.0}
    pending = [n for n in stages if n not in outputs]
    for n in list(pending):
        st = stages[n]
        if st["kind"] == "_done":
            outputs[n], info[n] = st["output"], {"kind": "reused", "output": st["output"], "seconds": 0.0}
            pending.remove(n)
        elif (out / n / DONE).is_file():
            done = json.loads((out / n / DONE).read_text())
            outputs[n], info[n] = done["output"], {**done, "skipped": True}
            pending.remove(n)
            say(f"{n}: done earlier ({done['seconds']:.0f} s)")
    running: dict = {}
    t0 = time.perf_counter()
    import multiprocessing as mp

    pool_cm = ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"), initializer=exit_with_parent,
                                  initargs=(os.getpid(),)) if jobs > 0 \
        else _InProcess()
    jobs = max(1, jobs)
    failed: dict[str, BaseException] = {}
    with pool_cm as pool:
        while (pending and not failed) or running:
            for n in ([] if failed else list(pending)):     # after a failure no stage starts
                st = stages[n]
                deps = refs(st) | ({st["of"]} if st["kind"] == "_alias" else set())
                if not deps <= set(outputs):
                    continue
                if st["kind"] == "_alias":
                    pending.remove(n)
                    outputs[n] = outputs[st["of"]]
                    info[n] = {"kind": "alias", "of": st["of"], "output": outputs[n], "seconds": 0.0}
                    continue
                if len(running) >= jobs:       # the ready stage keeps its place: stages start in recipe order
                    break
                pending.remove(n)
                resolved = resolve({k: v for k, v in st.items() if k != "kind"}, outputs)
                resolved["_repo"] = str(Path(recipe["_path"]).parents[1])
                say(f"{n}: started ({st['kind']})")
                running[pool.submit(run_stage, st["kind"], resolved, str(out / n), threads)] = n
            if not running:
                if pending and not failed:
                    raise RecipeError(f"{recipe['_path']}: stages {pending} wait on each other")
                break
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in finished:
                n = running.pop(fut)
                try:
                    done = fut.result()
                except Exception as e:  # noqa: BLE001  (said now, raised once the running stages end)
                    failed[n] = e
                    say(_failure_line(n, e, list(running.values())))
                    continue
                outputs[n], info[n] = done["output"], done
                say(f"{n}: done in {done['seconds']:.0f} s")
    if failed:
        raise next(iter(failed.values()))       # the first failure; every finished stage stays done
    summary = {"recipe": recipe["name"], "file": recipe["_path"], "size": size, "about": recipe.get("about", ""),
               "documents": recipe.get("documents", []), "stages": info,
               "wall_seconds_this_session": round(time.perf_counter() - t0, 1)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    write_report(recipe, summary, out)
    tables = write_model_table(recipe, summary, out) if "table" in recipe.get("report", {}) else []
    if publish is not None:
        dest = Path(publish)
        dest.mkdir(parents=True, exist_ok=True)
        for f in ("results.md", "results.csv", "summary.json"):
            shutil.copyfile(out / f, dest / f)
        for t in tables:            # a table named like the publish folder sits beside it: results/table2.md
            shutil.copyfile(t, (dest.parent if t.stem == dest.name else dest) / t.name)
        say(f"published {out / 'results.md'} to {dest}")
    return summary


