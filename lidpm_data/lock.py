"""One writer per store (or output folder): an advisory OS lock on a lock node inside it.

:func:`writer_lock` takes an exclusive ``flock`` on the folder ``FOLDER/.lidpm-writer.lock/`` without
waiting. The kernel releases it when the holder's descriptor closes, which includes the process dying by
``kill -9``, so a crash never leaves a stale lock; the folder itself stays and means nothing without a
holder. The holder keeps its identity (pid, host, command, start time) in the folder's ``zarr.json``
(attributes ``writer``, emptied on release), so a second writer is refused with one line naming the holder.
Readers never take it. The lock node is an empty zarr group, so zarr lists it like any group and never
warns about an unknown object in the store.

The lock is per open file description: a child started by ``fork`` would share it, but Python opens
files close-on-exec and the local dask pools start workers by ``spawn``, so only the command that took the
lock holds it. Workers write under their driver's lock.

A local-filesystem lock; an object-storage store needs another implementation of the same two calls
(take, release), e.g. a conditional put of the lock object.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from .errors import DataError

LOCK_NAME = ".lidpm-writer.lock"
_HELD: dict[str, int] = {}  # folders this process holds the lock of -> nesting depth (re-entrant per process)


class StoreLocked(DataError):
    """Another process holds the writer lock of this folder."""


def holder(folder: str | Path) -> dict:
    """What the lock node says about its holder ({} when absent, released or unreadable)."""
    try:
        meta = json.loads((Path(folder) / LOCK_NAME / "zarr.json").read_text())
        return dict(meta.get("attributes", {}).get("writer") or {})
    except (OSError, ValueError, AttributeError):
        return {}


def _write_holder(node: Path, info: dict, create: bool = False) -> None:
    """Write the lock node's ``zarr.json`` atomically; ``create``: only if it does not exist yet (a holder's
    details are never overwritten by a newcomer creating the node)."""
    meta = {"zarr_format": 3, "node_type": "group", "attributes": {"writer": info}}
    tmp = node / f".zarr.json.{os.getpid()}.partial"
    try:
        tmp.write_text(json.dumps(meta, indent=2))
        if create:
            try:
                os.link(tmp, node / "zarr.json")  # fails if it exists
            except FileExistsError:
                pass
            except OSError:  # a filesystem without hard links: the small race is harmless (details only)
                if not (node / "zarr.json").exists():
                    os.replace(tmp, node / "zarr.json")
            tmp.unlink(missing_ok=True)
        else:
            os.replace(tmp, node / "zarr.json")
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def _describe(info: dict) -> str:
    if not info:
        return "another process (no holder details yet)"
    since = info.get("since")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(since)) if isinstance(since, (int, float)) else "?"
    return f"pid {info.get('pid', '?')} on {info.get('host', '?')} ({info.get('command', '?')}) since {when}"


class WriterLock:
    """An exclusive, non-blocking writer lock on ``folder`` (which must exist). Use :func:`writer_lock`."""

    def __init__(self, folder: str | Path, command: str):
        self.folder = Path(folder)
        self.command = command
        self._fd: int | None = None

    def acquire(self) -> WriterLock:
        import fcntl

        key = str(self.folder.resolve())
        if key in _HELD:  # this process already writes here (e.g. the demo's build, then its completion)
            _HELD[key] += 1
            self._fd = -1
            return self
        node = self.folder / LOCK_NAME
        node.mkdir(exist_ok=True)
        if not (node / "zarr.json").is_file():
            _write_holder(node, {}, create=True)
        fd = os.open(node, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                info = holder(self.folder)
                for _ in range(20):  # the holder writes its details just after taking the lock
                    if info:
                        break
                    time.sleep(0.05)
                    info = holder(self.folder)
                raise StoreLocked(self.folder, f"another writer is working on it: {_describe(info)}; "
                                               "wait for it to finish (readers need no lock)") from None
            raise
        info = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command, "since": time.time()}
        try:
            _write_holder(node, info)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        _HELD[key] = 1
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        key = str(self.folder.resolve())
        _HELD[key] = _HELD.get(key, 1) - 1
        if _HELD[key] > 0:
            return
        _HELD.pop(key, None)
        with contextlib.suppress(OSError):
            _write_holder(self.folder / LOCK_NAME, {})  # no stale holder details once released
        os.close(fd)  # closing the descriptor releases the flock

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> WriterLock:
        return self.acquire() if self._fd is None else self

    def __exit__(self, *exc) -> None:
        self.release()


def command_line() -> str:
    """A short description of this process's command, for the lock file."""
    argv = [Path(sys.argv[0]).name] + sys.argv[1:] if sys.argv and sys.argv[0] else ["python"]
    text = " ".join(argv)
    return text if len(text) <= 200 else text[:197] + "..."


@contextlib.contextmanager
def writer_lock(folder: str | Path, command: str | None = None) -> Iterator[WriterLock]:
    """Hold the writer lock of ``folder`` for the ``with`` block; :class:`StoreLocked` (a DataError: one line,
    exit 2) when another process holds it."""
    lock = WriterLock(folder, command or command_line())
    lock.acquire()
    try:
        yield lock
    finally:
        lock.release()


def remove_if_only_lock(folder: str | Path) -> None:
    """Remove ``folder`` when it holds nothing but a released lock node (a writer that failed before writing
    anything leaves no empty folder behind)."""
    import shutil

    folder = Path(folder)
    with contextlib.suppress(OSError):
        if folder.is_dir() and [p.name for p in folder.iterdir()] == [LOCK_NAME] and not _HELD.get(
                str(folder.resolve())):
            shutil.rmtree(folder / LOCK_NAME)
            folder.rmdir()
