"""``lopr recipe run``: reproduce a documented result from its recipe file (``recipes/``)."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .options import fail

__all__ = ["recipe_app"]

recipe_app = typer.Typer(help="Recipes: the JSON files every documented result comes from (recipes/).",
                         no_args_is_help=True)


@recipe_app.command("run")
def run(
    recipe: Annotated[Path, typer.Argument(help="A recipe file, e.g. recipes/lopr_vs_fixed_frame.json.")],
    out: Annotated[Path, typer.Option("--out", help="Work directory (one folder per stage; resumable).")],
    size: Annotated[str, typer.Option("--size", help="full, or a size the recipe defines (tiny: a smoke run).")] = "full",
    jobs: Annotated[int, typer.Option("--jobs", min=1, help="Stages run at a time (separate processes).")] = 1,
    threads: Annotated[int, typer.Option("--threads", min=1, help="torch threads per stage.")] = 1,
    from_: Annotated[Optional[list[str]], typer.Option(
        "--from", help="NAME=DIR: take the stages of recipe NAME from its finished run in DIR (repeatable).")] = None,
    stage: Annotated[Optional[list[str]], typer.Option(
        "--stage", help="Run only this stage and the stages it needs (repeatable).")] = None,
    publish: Annotated[Optional[Path], typer.Option(
        "--publish", help="Copy results.md, results.csv and summary.json here (e.g. docs/results/NAME).")] = None,
):
    """Run (or resume) a recipe: every stage from the store to the results table (OUT/results.md)."""
    from ..recipes import RecipeError, run_recipe

    reuse = {}
    for item in from_ or []:
        name, sep, d = item.partition("=")
        if not sep:
            fail(f"--from expects NAME=DIR, got {item!r}")
        reuse[name] = d
    try:
        run_recipe(recipe, out, size=size, jobs=jobs, threads=threads, reuse=reuse, publish=publish,
                   only=stage or None, say=lambda m: typer.echo(m, err=True))
    except RecipeError as e:
        fail(str(e))
    typer.echo((out / "results.md").read_text())


@recipe_app.command("list")
def list_(folder: Annotated[Path, typer.Argument(help="The recipes folder.")] = Path("recipes")):
    """The recipes of a folder and what each documents."""
    from ..recipes import load_recipe

    for f in sorted(folder.glob("*.json")):
        r = load_recipe(f)
        typer.echo(f"{f}: {', '.join(r.get('documents', [])) or '-'}")
