"""The ``ogmkit`` command line: typer sub-apps assembled in :mod:`ogmkit.cli.main`."""
