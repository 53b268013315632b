"""The ``lopr`` command line::

    lopr list                                   # registered models
    lopr train vaegan|lopr ...                  # resumable; torchrun --nproc_per_node=N -m lopr_models.cli train ...
    lopr encode --model VAEGAN --data STORE --out LATENTS.zarr
    lopr eval --data STORE --models fixed_frame,RUN_DIR --horizons 15,30 --samples 10 --out results/
    lopr predict --model RUN_DIR --data STORE --scene NAME --out forecast.gif
    lopr recipe run recipes/NAME.json --out DIR

Every command that takes a model accepts a registered name, a checkpoint directory or a run directory.
Errors a user can fix end with a one-line ``error: ...`` on stderr and exit code 2 (``--debug``: the
traceback); see :mod:`ogmkit.cli.errors`.
"""
from __future__ import annotations

import typer

from .encode import encode
from .evaluate import eval_
from .predict import predict
from .recipe import recipe_app
from .train import train_app

app = typer.Typer(help="lopr: train and evaluate L-OGM forecasting models.", no_args_is_help=True)


@app.callback()
def _needs_torch() -> None:
    """Every command needs torch (the "models" extra); say so in one line when it is missing."""
    try:
        import torch  # noqa: F401  (every command imports it anyway)
    except ImportError:
        from .options import fail
        fail("lopr_models needs torch: install it (pip install torch), then pip install 'ogmkit[models]'")


@app.command()
def version():
    """Print the lopr_models version."""
    from .. import __version__
    typer.echo(__version__)


@app.command("list")
def list_(pattern: str = typer.Argument(None, help="Shell-style filter, e.g. 'lopr*'.")):
    """List the registered models (names every command accepts)."""
    from ..models import list_models
    for name in list_models(pattern):
        typer.echo(name)


app.command("eval")(eval_)
app.command("encode")(encode)
app.command("predict")(predict)
app.add_typer(train_app, name="train")
app.add_typer(recipe_app, name="recipe")

def main(argv=None) -> None:
    """The ``lopr`` program: errors end in one line (``--debug`` or LOPR_DEBUG=1: with the traceback)."""
    from ogmkit.cli.errors import run_cli

    from ..checkpoint import CheckpointError  # noqa: F401  (a ValueError: reported as a user error)
    run_cli(app, "lopr", argv, env="LOPR_DEBUG")


if __name__ == "__main__":
    main()
