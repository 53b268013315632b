"""Every table of figures in the model documentation names the recipe file it comes from, and every
recipe and result table a page names exists."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = ["docs/lopr.md", "docs/vaegan.md", "docs/conditioning.md", "docs/training.md", "docs/baselines.md",
        "docs/online.md", "docs/diffusion.md"]
NUMBER = re.compile(r"\|\s*[-+]?\d+\.\d+")
#: a table's figures must be named within this many lines above it (its caption) or below it
LOOK_BACK, LOOK_AHEAD = 12, 3


def _tables(lines: list[str]) -> list[tuple[int, int]]:
    out, start = [], None
    for i, ln in enumerate(lines + [""]):
        if ln.startswith("|") and start is None:
            start = i
        elif not ln.startswith("|") and start is not None:
            out.append((start, i))
            start = None
    return out


@pytest.mark.parametrize("doc", DOCS)
def test_every_table_of_figures_names_its_recipe(doc):
    lines = (REPO / doc).read_text().splitlines()
    for a, b in _tables(lines):
        if not any(NUMBER.search(ln) for ln in lines[a:b]) or lines[a].split("|")[1].strip() == "field":
            continue                                    # a table of names or of settings, not of figures
        context = "\n".join(lines[max(0, a - LOOK_BACK):a] + lines[b:b + LOOK_AHEAD])
        assert re.search(r"recipes/[a-z_]+\.json", context), f"{doc}:{a + 1}: a table of figures without its recipe"


@pytest.mark.parametrize("doc", DOCS + ["README.md", "docs/architecture.md"])
def test_named_recipes_and_result_tables_exist(doc):
    text = (REPO / doc).read_text()
    for name in re.findall(r"recipes/([a-z_]+)\.json", text):
        assert (REPO / "recipes" / f"{name}.json").is_file(), f"{doc} names recipes/{name}.json"
    for name in re.findall(r"results/([a-z_]+)/results\.md", text):
        assert (REPO / "docs" / "results" / name / "results.md").is_file(), f"{doc} names docs/results/{name}"


def test_every_result_table_has_its_recipe():
    for d in (REPO / "docs" / "results").iterdir():
        if d.is_dir():
            assert (REPO / "recipes" / f"{d.name}.json").is_file(), d
            assert {"results.md", "results.csv", "summary.json"} <= {f.name for f in d.iterdir()}, d
