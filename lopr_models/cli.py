"""The ``lopr`` command line (training, encoding, evaluation commands join as the model zoo grows)."""
from __future__ import annotations

import typer

app = typer.Typer(help="lopr: train and evaluate L-OGM forecasting models.", no_args_is_help=True)


@app.command()
def version():
    """Print the lopr_models version."""
    from . import __version__
    typer.echo(__version__)


if __name__ == "__main__":
    app()
