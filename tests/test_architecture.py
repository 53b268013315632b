"""The layout's promises: no import circle in lopr_models, no import from ogmkit upwards into
lopr_models, the public API at the package root, and ogmkit usable without torch."""
from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, modules: set[str]) -> set[str]:
    """Every project module ``path`` imports, at module level or inside functions (lazy imports
    count: they are a circle waiting for the first call)."""
    name = _module_name(path)
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def _graph(package: str) -> dict[str, set[str]]:
    files = sorted((REPO / package).rglob("*.py"))
    modules = {_module_name(f) for f in files}
    return {_module_name(f): _imports(f, modules) for f in files}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_circle_in_lopr_models():
    # A package's __init__ re-exporting its submodules is not a circle through them.
    g = {m: {t for t in deps if not m.startswith(t + ".")} for m, deps in _graph("lopr_models").items()}
    assert _cycles(g) == []


def test_the_checker_sees_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_ogmkit_never_imports_lopr_models_or_torch():
    offenders = {m: sorted(d) for m, d in _graph("ogmkit").items() if any(x.startswith("lopr_models") for x in d)}
    assert offenders == {}
    for f in (REPO / "ogmkit").rglob("*.py"):
        tree = ast.parse(f.read_text())
        names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names] + \
            [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        assert not any(n == "torch" or n.startswith("torch.") for n in names), f


def test_public_api_at_the_package_root():
    import lopr_models
    from lopr_models import Predictor, create_model, list_models, load_checkpoint, load_model  # noqa: F401

    assert {"fixed_frame", "lopr", "lopr_deterministic", "vaegan"} <= set(list_models())
    assert isinstance(create_model("fixed_frame"), Predictor)
    assert set(lopr_models.__all__) >= {"create_model", "list_models", "load_checkpoint", "Trainer"}
    with pytest.raises(AttributeError):
        lopr_models.no_such_name  # noqa: B018


def test_manifests_are_package_data():
    from importlib import resources

    from ogmkit.splits import manifest_splits

    assert (resources.files("ogmkit") / "manifests" / "nuscenes_splits.json").is_file()
    assert len(manifest_splits("nuscenes")["val"]) == 150 and manifest_splits("no_such_kind") == {}


def test_ogmkit_imports_and_builds_without_torch(synth_nuscenes, tmp_path):
    """torch made unimportable (a meta-path finder that refuses it): the ogmkit CLI imports and builds;
    the lopr CLI says in one line that it needs the models extra."""
    code = f"""
import sys

class NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError(f"No module named {{name!r}} (made unimportable by the test)")

sys.meta_path.insert(0, NoTorch())
import ogmkit.cli.main
from typer.testing import CliRunner
r = CliRunner().invoke(ogmkit.cli.main.app, ["build", "nuscenes", "--dataroot", {str(synth_nuscenes)!r},
                       "--version", "v1.0-synth", "--out", {str(tmp_path / 'o.zarr')!r}, "--scene", "synth-0000",
                       "--no-cameras", "--no-maps", "--workers", "1"])
assert r.exit_code == 0, r.output
assert "torch" not in sys.modules, "torch was imported"
import lopr_models.cli
r = CliRunner().invoke(lopr_models.cli.app, ["list"])
assert r.exit_code == 2 and "needs torch" in r.output, r.output
try:
    import torch  # noqa: F401
except ImportError:
    print("no torch: ok")
"""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "no torch: ok" in r.stdout
    assert (tmp_path / "o.zarr" / "scenes" / "synth-0000").is_dir()
