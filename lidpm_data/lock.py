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

On object storage (an fsspec URL, no ``flock``) the same node holds a lease instead (:class:`LeaseLock`):
the holder's details plus a token and the time it last renewed the lease, renewed by a background thread
every ``ttl / 3`` seconds (``LIDPM_LOCK_TTL``, default 60). A newcomer is refused while the lease is younger
than ``ttl``; a holder killed with ``kill -9`` stops renewing, and its lease may be taken over ``ttl``
seconds later. Two writers starting within the same fraction of a second could both write a lease: each
reads the node back after a short pause and only the one whose token is there goes on (object stores give
read-after-write consistency), which narrows that race to the pause; it does not replace a conditional put.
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


def _lease_ttl() -> float:
    try:
        return max(1.0, float(os.environ.get("LIDPM_LOCK_TTL", "60")))
    except ValueError:
        return 60.0


class LeaseLock:
    """The writer lock of a folder on object storage (a :class:`~lidpm_data.storage.Location`): a lease in
    ``FOLDER/.lidpm-writer.lock/zarr.json``, renewed while held (see the module docstring)."""

    def __init__(self, loc, command: str, ttl: float | None = None, settle: float = 0.3):
        self.loc = loc
        self.command = command
        self.ttl = _lease_ttl() if ttl is None else float(ttl)
        self.settle = settle
        self.token: str | None = None
        self._stop = None
        self._thread = None

    def _node(self) -> str:
        return f"{LOCK_NAME}/zarr.json"

    def _read(self) -> dict:
        try:
            meta = self.loc.read_json(self._node())
        except DataError:  # unreadable: treat as free (a holder rewrites it every ttl / 3)
            return {}
        return dict(meta.get("attributes", {}).get("writer") or {})

    def _write(self, info: dict) -> None:
        self.loc.write_json(self._node(), {"zarr_format": 3, "node_type": "group", "attributes": {"writer": info}})

    def acquire(self) -> LeaseLock:
        import secrets
        import threading

        key = self.loc.url
        if key in _HELD:
            _HELD[key] += 1
            self.token = ""
            return self
        info = self._read()
        if info.get("token") and time.time() - float(info.get("renewed", 0)) < self.ttl:
            raise StoreLocked(str(self.loc), f"another writer is working on it: {_describe(info)} (lease renewed "
                                             f"{time.time() - float(info['renewed']):.0f} s ago); wait for it "
                                             "to finish (readers need no lock)")
        token = secrets.token_hex(8)
        now = time.time()
        mine = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command, "since": now,
                "renewed": now, "token": token}
        self._write(mine)
        time.sleep(self.settle)
        got = self._read()
        if got.get("token") != token:  # another writer wrote its lease at the same moment, after ours
            raise StoreLocked(str(self.loc), f"another writer is working on it: {_describe(got)}; wait for it "
                                             "to finish (readers need no lock)")
        self.token = token
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._renew, args=(mine,), daemon=True, name="lidpm-lease")
        self._thread.start()
        _HELD[key] = 1
        return self

    def _renew(self, mine: dict) -> None:
        while not self._stop.wait(self.ttl / 3):
            with contextlib.suppress(Exception):  # a missed renewal is retried; the lease lasts ttl
                self._write({**mine, "renewed": time.time()})

    def release(self) -> None:
        if self.token is None:
            return
        token, self.token = self.token, None
        key = self.loc.url
        _HELD[key] = _HELD.get(key, 1) - 1
        if _HELD[key] > 0 or token == "":
            return
        _HELD.pop(key, None)
        self._stop.set()
        self._thread.join(timeout=10)
        with contextlib.suppress(Exception):
            if self._read().get("token") == token:
                self._write({})

    @property
    def held(self) -> bool:
        return self.token is not None

    def __enter__(self) -> LeaseLock:
        return self.acquire() if self.token is None else self

    def __exit__(self, *exc) -> None:
        self.release()


def _lock_for(folder, command: str):
    """A :class:`WriterLock` for a local folder (a path, a ``file://`` URL or a local Location), a
    :class:`LeaseLock` for an fsspec URL or a remote Location."""
    from .storage import Location, is_url

    if isinstance(folder, Location):
        return WriterLock(folder.local, command) if folder.is_local else LeaseLock(folder, command)
    if is_url(folder):
        return LeaseLock(Location(str(folder)), command)
    from .storage import local_path

    return WriterLock(local_path(folder), command)


@contextlib.contextmanager
def writer_lock(folder, command: str | None = None) -> Iterator[WriterLock | LeaseLock]:
    """Hold the writer lock of ``folder`` (a local path or a :class:`~lidpm_data.storage.Location` / URL) for
    the ``with`` block; :class:`StoreLocked` (a DataError: one line, exit 2) when another process holds it."""
    lock = _lock_for(folder, command or command_line())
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
