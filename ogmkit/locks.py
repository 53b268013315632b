"""One writer per directory: an exclusive ``flock`` held for the life of a job.

    with DirLock("runs/x", lock_name=".lopr.lock", what="training run"):
        ...                                   # a second writer gets DirLocked naming the holder

The lock file records ``pid N on HOST``; the OS releases the lock when the process dies, so a killed
job never leaves a stale lock that blocks the next (a leftover file is only a name). ``flock`` is
local to one machine (and to NFS clients that forward it); on a file system without it, one writer
per directory is the scheduler's job.
"""
from __future__ import annotations

import fcntl
import os
from pathlib import Path

__all__ = ["DirLock", "DirLocked"]


class DirLocked(RuntimeError):
    """The directory is held by another writer; the message names it."""


class DirLock:
    """Exclusive writer lock on a directory (context manager; see the module docstring)."""

    lock_name = ".ogmkit.lock"
    what = "job"

    def __init__(self, path: str | os.PathLike, lock_name: str | None = None, what: str | None = None):
        self.path = Path(path)
        if lock_name is not None:
            self.lock_name = lock_name
        if what is not None:
            self.what = what
        self._fh = None

    error = DirLocked

    def __enter__(self):
        self.path.mkdir(parents=True, exist_ok=True)
        fh = open(self.path / self.lock_name, "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise self.error(f"{self.path} is being written by another {self.what} ({holder}); "
                             "wait for it to finish or stop it") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {os.uname().nodename}")
        fh.flush()
        self._fh = fh
        return self

    @classmethod
    def holder(cls, path: str | os.PathLike, lock_name: str | None = None) -> str | None:
        """Who holds the lock of ``path`` (``"pid N on HOST"``), or None when nobody does. Takes no lock."""
        lock = Path(path) / (lock_name or cls.lock_name)
        if not lock.is_file():
            return None
        with open(lock, "a+") as fh:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                fh.seek(0)
                return fh.read().strip() or "another process"
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
        return None

    def __exit__(self, *exc):
        if self._fh is not None:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None
