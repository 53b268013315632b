"""``lopr recipe run``: reproduce a documented result from its recipe file."""
from __future__ import annotations

import typer

recipe_app = typer.Typer(help="Recipes: the JSON files every documented result comes from (recipes/).",
                         no_args_is_help=True)
