"""How the ``ogmkit`` and ``lopr`` commands end on an error: one line, no traceback.

    ogmkit validate broken.zarr          ->  error: broken.zarr/scenes/a/ogm/c/1/0/0 is missing (...)
    ogmkit --debug validate broken.zarr  ->  the full traceback (also with OGMKIT_DEBUG=1)

An error a user can fix (a damaged store, checkpoint or config, a bad option, a held lock) exits
with code 2; anything else is reported the same way with its type and exit code 1, as an internal
error to report. An error raised in a DataLoader worker arrives wrapped in the worker's traceback
text; only its last line, the original message, is printed.
"""
from __future__ import annotations

import gc
import os
import re
import sys
from typing import Callable, Sequence

__all__ = ["run_cli", "one_line", "fail", "debugging", "USER_ERRORS"]

#: exception types whose message is the whole story (the file and the problem)
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, KeyError, FileNotFoundError, NotADirectoryError,
                                                IsADirectoryError, PermissionError)

_EXC_LINE = re.compile(r"^(?:[A-Za-z_][\w.]*\.)?[A-Z]\w*(?:Error|Exception|Locked|Mismatch): ")


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (a DataLoader worker's wrapped traceback: its last line)."""
    msg = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
    if "Original Traceback" in msg or msg.startswith("Caught "):
        lines = [ln for ln in msg.splitlines() if ln.strip()]
        last = lines[-1].strip() if lines else msg
        msg = _EXC_LINE.sub("", last)
    msg = " ".join(msg.split()).strip("'\"")
    return msg or type(exc).__name__


def debugging() -> bool:
    """``--debug`` was given (or OGMKIT_DEBUG / LOPR_DEBUG is set)."""
    return any(os.environ.get(v, "") not in ("", "0") for v in ("OGMKIT_DEBUG", "LOPR_DEBUG"))


def fail(message: str, code: int = 2):
    """End a command with ``error: <message>`` (one line) and ``code``; under ``--debug``, called
    from an ``except`` block, re-raise the exception being handled instead (its traceback)."""
    import typer

    if debugging() and sys.exc_info()[1] is not None:
        raise sys.exc_info()[1]
    typer.echo(f"error: {' '.join(str(message).split())}", err=True)
    raise typer.Exit(code)


def _user_error_types() -> tuple[type[BaseException], ...]:
    from ..locks import DirLocked
    from ..schema import SchemaError
    from ..sources.base import SourceError
    return USER_ERRORS + (SchemaError, DirLocked, SourceError)


def run_cli(app: Callable, prog: str, argv: Sequence[str] | None = None, env: str = "OGMKIT_DEBUG") -> None:
    """Run a typer ``app`` as the program ``prog``; ``--debug`` anywhere in ``argv`` (or ``env=1``)
    lets errors raise with their traceback."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args or os.environ.get(env, "") not in ("", "0")
    args = [a for a in args if a != "--debug"]
    before = os.environ.get("OGMKIT_DEBUG")
    if debug:
        os.environ["OGMKIT_DEBUG"] = "1"     # so that commands' own error handlers re-raise too (fail())
    try:
        _run(app, prog, args, debug)
    finally:
        if argv is None:
            # The process ends here. Its shutdown runs garbage collections over every object
            # Numba, Zarr or torch made (0.2 s per command with the build's kernels loaded);
            # frozen objects are skipped. Not for in-process calls (tests): those go on living.
            gc.freeze()
        if before is None:
            os.environ.pop("OGMKIT_DEBUG", None)
        else:
            os.environ["OGMKIT_DEBUG"] = before


def _run(app: Callable, prog: str, args: list[str], debug: bool) -> None:
    import typer

    # typer may vendor its own click: take the classes it raises
    click_exception = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")
    try:
        code = app(args=args, prog_name=prog, standalone_mode=False)
    except SystemExit:
        raise
    except click_exception as e:       # a bad option or argument (typer would draw a box)
        if debug:
            raise
        if type(e).__name__ == "NoArgsIsHelpError":
            e.show()
        else:
            hint = f" (see `{e.ctx.command_path} --help`)" if getattr(e, "ctx", None) is not None else ""
            print(f"error: {' '.join(e.format_message().split())}{hint}", file=sys.stderr)
        raise SystemExit(e.exit_code) from None
    except typer.Abort:
        print(f"{prog}: aborted", file=sys.stderr)
        raise SystemExit(1) from None
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    except Exception as e:  # noqa: BLE001  (the one place errors become one line)
        if debug:
            raise
        if isinstance(e, _user_error_types()):
            print(f"error: {one_line(e)}", file=sys.stderr)
            raise SystemExit(2) from None
        print(f"error: {type(e).__name__}: {one_line(e)} (an internal error: rerun with --debug for the traceback "
              "and report it)", file=sys.stderr)
        raise SystemExit(1) from None
    raise SystemExit(code if isinstance(code, int) else 0)
