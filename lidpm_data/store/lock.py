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

On object storage (an fsspec URL, no ``flock``) the same node holds a lease: the holder's details plus a
token and the time it last renewed it, renewed by a background thread every ``ttl / 3`` seconds
(``LIDPM_LOCK_TTL``, default 60). A newcomer is refused while the lease is younger than ``ttl``; a holder
killed with ``kill -9`` stops renewing, and its lease may be taken over ``ttl`` seconds later.

How the lease is written depends on the endpoint (:class:`ConditionalLock`, for S3 and S3-compatible
servers): every write of the lock object is a **conditional PUT** — created with ``If-None-Match: *`` (only
if absent), taken over, renewed and released with ``If-Match: <the ETag read>`` (only if nobody wrote it
since) — so of two writers that read the same state, exactly one write succeeds and the other gets
``412 Precondition Failed``. Whether the endpoint honours the conditions is checked at each acquisition: a
PUT with an ``If-Match`` that matches nothing must be refused. Where it is not (an endpoint that ignores or
rejects conditional headers, or a filesystem other than S3: :class:`LeaseLock`), the lease is written
unconditionally and each writer reads it back after a short pause, only the one whose token is there going
on: that narrows the race of two writers starting together to the pause, it does not close it. The kind a
store got (``flock``, ``conditional-put`` or ``lease``) stays in the lock node (``lock`` attribute) and
``lidpm-data info`` prints it.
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

from ..errors import DataError
from ..storage import StorageError, storage_problem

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
    meta = {"zarr_format": 3, "node_type": "group", "attributes": {"writer": info, "lock": "flock"}}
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


def _may_live(info: dict) -> bool:
    """False only for a holder on this host whose process no longer exists, or this process itself (asked
    only when it does not hold the lock: a lease of its own is a leftover of a release that failed)."""
    if info.get("host") != socket.gethostname() or not isinstance(info.get("pid"), int):
        return True
    if info["pid"] == os.getpid():
        return False
    try:
        os.kill(info["pid"], 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it exists, as another user
        return True
    return True


def command_line() -> str:
    """A short description of this process's command, for the lock file."""
    argv = [Path(sys.argv[0]).name] + sys.argv[1:] if sys.argv and sys.argv[0] else ["python"]
    text = " ".join(argv)
    return text if len(text) <= 200 else text[:197] + "..."


#: Seconds a release waits for the store (a renewal in flight, the release's own write) before the command
#: goes on without it: a lease left behind is taken over at once from this host (its pid is gone), after the
#: TTL from another.
RELEASE_WAIT = 5.0


def _bounded(fn, seconds: float = RELEASE_WAIT) -> None:
    """Run ``fn`` (a best-effort write to the store) for at most ``seconds``; its errors are dropped."""
    import threading

    def run() -> None:
        with contextlib.suppress(Exception):
            fn()

    t = threading.Thread(target=run, daemon=True, name="lidpm-lock-release")
    t.start()
    t.join(seconds)


def _lease_ttl() -> float:
    try:
        return max(1.0, float(os.environ.get("LIDPM_LOCK_TTL", "60")))
    except ValueError:
        return 60.0


class LeaseLock:
    """The writer lock of a folder on object storage (a :class:`~lidpm_data.storage.Location`): a lease in
    ``FOLDER/.lidpm-writer.lock/zarr.json``, renewed while held (see the module docstring)."""

    kind = "lease"

    def __init__(self, loc, command: str, ttl: float | None = None, settle: float = 0.3):
        self.loc = loc
        self.command = command
        self.ttl = _lease_ttl() if ttl is None else float(ttl)
        self.settle = settle
        self.token: str | None = None
        self.lost: str | None = None  # why the lock was lost while held (another writer took it over)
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

    def _body(self, info: dict) -> bytes:
        return json.dumps({"zarr_format": 3, "node_type": "group", "attributes": {"writer": info, "lock": self.kind}},
                          separators=(",", ":")).encode()

    def _write(self, info: dict) -> None:
        self.loc.write_bytes(self._node(), self._body(info))

    def _mine(self, token: str) -> dict:
        now = time.time()
        return {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command, "since": now,
                "renewed": now, "token": token}

    def _refuse_if_held(self, info: dict) -> None:
        """StoreLocked when ``info`` is a live lease: renewed less than ``ttl`` ago, by a process that is not
        known to be dead (a holder on this host whose pid is gone left it behind: a command that stopped on a
        storage error could not clear it)."""
        if info.get("token") and time.time() - float(info.get("renewed", 0)) < self.ttl and _may_live(info):
            raise StoreLocked(str(self.loc), f"another writer is working on it: {_describe(info)} (lease renewed "
                                             f"{time.time() - float(info['renewed']):.0f} s ago); wait for it "
                                             "to finish (readers need no lock)")

    def _start_renewing(self, mine: dict) -> None:
        import threading

        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._renew, args=(mine,), daemon=True, name="lidpm-lease")
        self._thread.start()
        _HELD[self.loc.url] = 1

    def _reentered(self) -> bool:
        """This process already holds the lock of this folder (the demo's build, then its completion)."""
        if self.loc.url in _HELD:
            _HELD[self.loc.url] += 1
            self.token = ""
            return True
        return False

    def acquire(self) -> LeaseLock:
        import secrets

        if self._reentered():
            return self
        self._refuse_if_held(self._read())
        mine = self._mine(secrets.token_hex(8))
        self._write(mine)
        self._settle_and_check(mine)
        return self

    def _settle_and_check(self, mine: dict) -> None:
        """The unconditional lease's guard: read it back after a pause; go on only if our token is there."""
        time.sleep(self.settle)
        got = self._read()
        if got.get("token") != mine["token"]:  # another writer wrote its lease at the same moment, after ours
            raise StoreLocked(str(self.loc), f"another writer is working on it: {_describe(got)}; wait for it "
                                             "to finish (readers need no lock)")
        self.token = mine["token"]
        self._start_renewing(mine)

    def _renew(self, mine: dict) -> None:
        while not self._stop.wait(self.ttl / 3):
            with contextlib.suppress(Exception):  # a missed renewal is retried; the lease lasts ttl
                self._write({**mine, "renewed": time.time()})

    def release(self) -> None:
        token = self._stop_holding()
        if token:
            def clear() -> None:
                if self._read().get("token") == token:
                    self._write({})

            _bounded(clear)

    def _stop_holding(self) -> str | None:
        """Forget the lock (stop renewing); the token to clear, or None when this was a nested hold."""
        if self.token is None:
            return None
        token, self.token = self.token, None
        key = self.loc.url
        _HELD[key] = _HELD.get(key, 1) - 1
        if _HELD[key] > 0 or token == "":
            return None
        _HELD.pop(key, None)
        self._stop.set()
        self._thread.join(timeout=RELEASE_WAIT)  # a renewal stuck on an unresponsive store is left behind
        return token

    @property
    def held(self) -> bool:
        return self.token is not None

    def __enter__(self) -> LeaseLock:
        return self.acquire() if self.token is None else self

    def __exit__(self, *exc) -> None:
        self.release()


class _Precondition(Exception):
    """The endpoint refused a conditional write (412 Precondition Failed or 409 ConditionalRequestConflict)."""


#: An ETag no object has (a quoted MD5-sized string of zeros): a PUT conditioned on it must be refused.
_NO_ETAG = '"' + "0" * 32 + '"'
#: Error codes of an endpoint that does not implement a conditional header.
_UNSUPPORTED = {"NotImplemented", "InvalidArgument", "InvalidRequest", "InvalidHeader", "AccessDenied"}


def _s3_error(exc: BaseException) -> tuple[str, int]:
    """(S3 error code, HTTP status) of an exception from s3fs (its cause is botocore's ClientError)."""
    for e in (exc, exc.__cause__):
        resp = getattr(e, "response", None)
        if isinstance(resp, dict):
            return (str(resp.get("Error", {}).get("Code", "")),
                    int(resp.get("ResponseMetadata", {}).get("HTTPStatusCode", 0) or 0))
    return "", 0


class ConditionalLock(LeaseLock):
    """The writer lock on S3 or an S3-compatible endpoint: the lease of :class:`LeaseLock`, every write of it
    a conditional PUT (``If-None-Match: *`` to create, ``If-Match: ETag`` to take over, renew and release),
    so exactly one of two writers racing for it gets it. When the endpoint does not honour the conditions
    (checked on each acquisition), it is the unconditional lease, and :attr:`kind` says so."""

    kind = "conditional-put"

    def __init__(self, loc, command: str, ttl: float | None = None, settle: float = 0.3):
        super().__init__(loc, command, ttl, settle)
        self._etag: str | None = None

    # ---------------------------------------------------------------- S3 calls (through s3fs's client)
    def _key(self) -> tuple[str, str]:
        bucket, key, _ = self.loc.fs.split_path(self.loc._full(self._node()))
        return bucket, key

    def _get(self) -> tuple[bytes | None, str | None]:
        """(bytes, ETag) of the lock object in one GET; (None, None) when absent."""
        from fsspec.asyn import sync

        fs = self.loc.fs
        bucket, key = self._key()

        async def get():
            resp = await fs._call_s3("get_object", Bucket=bucket, Key=key)
            body = resp["Body"]
            try:
                return await body.read(), resp.get("ETag")
            finally:
                body.close()

        try:
            return sync(fs.loop, get)
        except FileNotFoundError:
            return None, None
        except OSError as exc:
            raise StorageError(self.loc.where(self._node()), storage_problem(exc)) from None

    def _put(self, data: bytes, *, if_match: str | None = None, create: bool = False) -> str:
        """A conditional PUT; the new ETag. :class:`_Precondition` when the condition failed, FileNotFoundError
        when ``if_match`` names an object that is gone."""
        cond = {"IfNoneMatch": "*"} if create else {"IfMatch": if_match} if if_match else {}
        bucket, key = self._key()
        try:
            resp = self.loc.fs.call_s3("put_object", Bucket=bucket, Key=key, Body=data, **cond)
        except FileExistsError:  # s3fs's name for a failed If-None-Match
            raise _Precondition() from None
        except FileNotFoundError:
            raise
        except OSError as exc:
            code, status = _s3_error(exc)
            if code in ("PreconditionFailed", "ConditionalRequestConflict") or status in (409, 412):
                raise _Precondition() from None
            raise
        return str(resp.get("ETag") or "")

    @staticmethod
    def _holder(data: bytes | None) -> dict:
        try:
            return dict(json.loads(data).get("attributes", {}).get("writer") or {}) if data else {}
        except (ValueError, AttributeError):
            return {}

    def _honours_conditions(self, data: bytes) -> bool:
        """Whether the endpoint refuses a PUT whose ``If-Match`` matches nothing (``data``: the bytes the
        object holds now, so an endpoint that ignores the header rewrites them unchanged)."""
        try:
            self._put(data, if_match=_NO_ETAG)
        except (_Precondition, FileNotFoundError):
            return True
        except OSError as exc:
            if _s3_error(exc)[0] in _UNSUPPORTED or _s3_error(exc)[1] in (400, 501):
                return False
            raise StorageError(self.loc.where(self._node()), storage_problem(exc)) from None
        return False

    # ---------------------------------------------------------------- the lock
    def acquire(self) -> ConditionalLock:
        import secrets

        if self._reentered():
            return self
        mine = self._mine(secrets.token_hex(8))
        body = self._body(mine)
        for _ in range(3):  # a 412 from a release or renewal just before ours: look again
            data, etag = self._get()
            self._refuse_if_held(self._holder(data))
            try:
                self._put(body, create=etag is None, if_match=etag)
            except (_Precondition, FileNotFoundError):
                continue
            except OSError as exc:
                code, status = _s3_error(exc)
                if code in _UNSUPPORTED or status in (400, 501):  # rejects the header: the plain lease
                    return self._as_lease(mine)
                raise StorageError(self.loc.where(self._node()), storage_problem(exc)) from None
            if not self._honours_conditions(body):  # our PUT was unconditional: the plain lease's guard
                return self._as_lease(mine, written=True)
            got, self._etag = self._get()
            if self._holder(got).get("token") != mine["token"]:  # an endpoint that checks and writes in two steps
                continue
            self.token = mine["token"]
            self._start_renewing(mine)
            return self
        raise StoreLocked(str(self.loc), f"another writer is working on it: {_describe(self._holder(self._get()[0]))}"
                                         "; wait for it to finish (readers need no lock)")

    def _as_lease(self, mine: dict, written: bool = False) -> ConditionalLock:
        """Fall back to the unconditional lease (this endpoint does not honour conditional writes);
        ``written``: our lease is already there (rewritten now, to name the kind)."""
        self.kind = "lease"
        if not written:
            self._refuse_if_held(self._read())
        self._write(mine)
        self._settle_and_check(mine)
        return self

    def _renew(self, mine: dict) -> None:
        if self.kind != "conditional-put":
            return super()._renew(mine)
        while not self._stop.wait(self.ttl / 3):
            body = self._body({**mine, "renewed": time.time()})
            try:
                self._etag = self._put(body, if_match=self._etag)
            except (_Precondition, FileNotFoundError):
                data, etag = self._get_quietly()
                if self._holder(data).get("token") == mine["token"]:  # our own earlier try went through
                    self._etag = etag
                    continue
                if data is not None or etag is not None:
                    self.lost = (f"another writer took the lock over ({_describe(self._holder(data))}) after this "
                                 f"one could not renew it for {self.ttl:.0f} s")
                    return
            except Exception:  # noqa: BLE001  (a missed renewal is retried; the lease lasts ttl)
                continue

    def _get_quietly(self) -> tuple[bytes | None, str | None]:
        try:
            return self._get()
        except DataError:
            return None, None

    def release(self) -> None:
        if self.kind != "conditional-put":
            return super().release()
        if self._stop_holding() and self._etag and not self.lost:
            _bounded(lambda: self._put(self._body({}), if_match=self._etag))


def _lock_for(folder, command: str):
    """A :class:`WriterLock` for a local folder (a path, a ``file://`` URL or a local Location), a
    :class:`LeaseLock` for an fsspec URL or a remote Location."""
    from ..storage import Location, is_url

    if not isinstance(folder, Location) and is_url(folder):
        folder = Location(str(folder))
    if isinstance(folder, Location):
        if folder.is_local:
            return WriterLock(folder.local, command)
        s3 = hasattr(folder.fs, "_call_s3") and hasattr(folder.fs, "split_path")  # s3fs: conditional PUTs
        return ConditionalLock(folder, command) if s3 else LeaseLock(folder, command)
    from ..storage import local_path

    return WriterLock(local_path(folder), command)


@contextlib.contextmanager
def writer_lock(folder, command: str | None = None, tidy: bool = False) -> Iterator[WriterLock | LeaseLock]:
    """Hold the writer lock of ``folder`` (a local path or a :class:`~lidpm_data.storage.Location` / URL) for
    the ``with`` block; :class:`StoreLocked` (a DataError: one line, exit 2) when another process holds it.
    ``tidy`` (output trees, not stores): once the block finished without an error and this process holds the
    lock no more, the lock node goes too, so a finished tree holds only the dataset and its record."""
    lock = _lock_for(folder, command or command_line())
    lock.acquire()
    finished = False
    try:
        yield lock
        finished = True
    finally:
        lock.release()
    lost = getattr(lock, "lost", None)
    if lost:
        raise StoreLocked(str(getattr(lock, "loc", folder)), f"lost the writer lock while writing: {lost}; what "
                                                             "both wrote may be mixed: rerun the command")
    if tidy and finished and isinstance(lock, WriterLock) and str(lock.folder.resolve()) not in _HELD:
        import shutil

        shutil.rmtree(lock.folder / LOCK_NAME, ignore_errors=True)


_KINDS = {"flock": "flock (an OS lock)",
          "conditional-put": "conditional put (a lease written with If-None-Match / If-Match)",
          "lease": "lease (written unconditionally: the endpoint ignores conditional writes)"}


def describe_lock(state: dict) -> str:
    """One line for ``info``: the kind of writer lock and its holder (:func:`lock_state`'s answer)."""
    kind = _KINDS.get(state.get("kind"), "none taken yet" if not state.get("kind") else str(state.get("kind")))
    writer = state.get("writer") or {}
    return f"{kind}; " + (f"held by {_describe(writer)}" if writer else "free")


def lock_state(folder, storage_options: dict | None = None) -> dict:
    """What the lock node of ``folder`` says: ``{"kind": flock | conditional-put | lease | None, "writer":
    holder details ({} when free)}`` (a reader's view: one small read, no lock taken)."""
    from ..storage import Location

    loc = folder if isinstance(folder, Location) else Location(folder, storage_options)
    try:
        attrs = loc.read_json(f"{LOCK_NAME}/zarr.json").get("attributes", {})
    except DataError:
        return {"kind": None, "writer": {}}
    return {"kind": attrs.get("lock"), "writer": dict(attrs.get("writer") or {})}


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
