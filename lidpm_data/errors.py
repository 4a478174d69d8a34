"""The one error type for bad input.

Every reader and writer raises :class:`DataError` for input it cannot accept. The message always
names the file (or folder) and the problem, so the command line can print it as one line and exit 2.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path


def _as_path(path) -> Path | str:
    """A local path as :class:`Path`; a URL (``s3://...``, a remote path object) as its display string."""
    text = str(path)
    return text if "://" in text and not text.startswith("file://") else Path(path if isinstance(path, Path)
                                                                               else text)


class LidpmError(Exception):
    """Base class of the errors lidpm reports to users (the CLI prints them and exits 2)."""


class DataError(LidpmError, ValueError):
    """Input that lidpm cannot use: names ``path`` and ``problem``."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else _as_path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)

    def __reduce__(self):  # pickle with (path, problem): errors travel between dask workers
        return (type(self), (self.path, self.problem))


@contextlib.contextmanager
def naming_path(path: str | Path) -> Iterator[None]:
    """Give an ``OSError`` raised without a file name (zarr's writes, a full disk mid-``write``) the path
    of what was being written, so the one-line report can name it."""
    try:
        yield
    except OSError as exc:
        if exc.filename is None and exc.errno is not None:
            raise type(exc)(exc.errno, exc.strerror, str(path)) from exc
        raise
