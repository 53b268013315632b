"""Reading the JSON files of the project (configs, recipes, checkpoint metadata) with errors that name
the file: a missing file, or a syntax error with its line and column."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["read_json"]


def read_json(path: str | os.PathLike, what: str = "file", error: type[Exception] = ValueError) -> Any:
    """The parsed content of ``path``. ``FileNotFoundError("<what> <path> does not exist")`` when it is
    absent; ``error("<path>: not JSON (line L, column C: ...)")`` when it does not parse."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} {p} does not exist") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{p}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
