"""The ``ogmkit`` application: one typer sub-app per command group."""
from __future__ import annotations

import typer

from . import build, store, synth, viz

app = typer.Typer(help="ogmkit: LiDAR occupancy-grid-map sequences from driving logs.", no_args_is_help=True)
app.add_typer(synth.app, name="synth")
app.add_typer(build.app, name="build")
app.add_typer(viz.app, name="viz")
app.command("info")(store.info)
app.command("validate")(store.validate)


@app.command()
def version():
    """Print the ogmkit version."""
    from .. import __version__
    typer.echo(__version__)


if __name__ == "__main__":
    app()
