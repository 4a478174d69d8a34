"""Where stores and datasets live: a local folder or an fsspec URL (``s3://bucket/path``, ``gs://...``,
``file://...``).

:class:`Location` is a folder with the few operations the store needs (read, atomic write, list, remove, a
zarr store over it); :func:`as_path` gives a pathlib-like object for the dataset readers (a plain
:class:`~pathlib.Path` for local paths, a :class:`RemotePath` for URLs).

Credentials and endpoints come from where the filesystem library looks for them (for S3: the environment,
``AWS_ENDPOINT_URL``, ``~/.aws``) or from ``storage_options`` (``--storage-options`` JSON, the ``storage:``
section of ``--config``). Storage options are never written anywhere: they are left out of ``str``/``repr``
and of everything this module returns for display (:func:`display_url` also strips ``user:password@`` from
URLs); they travel to dask workers only inside pickled task arguments.
"""

from __future__ import annotations

import contextlib
import json
import os
import posixpath
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .errors import DataError

_URL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*://")
#: Installable packages of the usual fsspec protocols (for the "install it" message).
_PACKAGES = {"s3": "s3fs", "s3a": "s3fs", "gs": "gcsfs", "gcs": "gcsfs", "az": "adlfs", "abfs": "adlfs"}


def is_url(path: str | Path | Any) -> bool:
    """A URL with a protocol other than ``file://`` (``file://`` URLs are local paths)."""
    return isinstance(path, (str, RemotePath, Location)) and bool(_URL.match(str(path))) and \
        not str(path).startswith("file://")


def local_path(path: str | Path) -> Path:
    """``file:///x`` -> ``/x``; a plain path unchanged."""
    s = str(path)
    return Path(s[len("file://"):]) if s.startswith("file://") else Path(s)


def display_url(url: str) -> str:
    """``url`` without ``user:password@`` (safe to print or record)."""
    return re.sub(r"^([a-zA-Z][a-zA-Z0-9+.-]*://)[^/@]*@", r"\1", str(url))


def parse_storage_options(text: str | None) -> dict:
    """``--storage-options`` JSON (an object) -> dict; None -> {}."""
    if not text:
        return {}
    try:
        opts = json.loads(text)
    except ValueError as exc:
        raise DataError(None, f"--storage-options: not valid JSON ({exc.msg} at column {exc.colno})") from None
    if not isinstance(opts, dict):
        raise DataError(None, "--storage-options: expected a JSON object, e.g. '{\"endpoint_url\": \"http://...\"}'")
    return opts


def config_storage_options(path: str | Path | None) -> dict:
    """The ``storage:`` section of a YAML config file ({} without a file or a section)."""
    if path is None:
        return {}
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError):
        return {}  # the config's own reader reports unreadable files
    opts = data.get("storage") if isinstance(data, dict) else None
    if opts is None:
        return {}
    if not isinstance(opts, dict):
        raise DataError(path, "storage: expected a mapping of fsspec storage options")
    return dict(opts)


#: Client settings lidpm gives S3 (``s3://``, ``s3a://``) unless the storage options set them: every request
#: times out after ``connect_timeout`` / ``read_timeout`` seconds and botocore retries a failed one (timeouts,
#: dropped connections, HTTP 5xx, throttling) ``max_attempts - 1`` times with exponential backoff and jitter
#: (``standard`` mode: a random wait of up to 1, 2, 4 s before the retries). s3fs retries timeouts and
#: dropped connections once more around that, 5 attempts in all (waits 0.1 x 1.7^k s): a request gives up
#: after about 20 tries and 10 minutes at worst, and a store stalled for a few minutes is waited out.
S3_CLIENT = {"connect_timeout": 10, "read_timeout": 30, "retries": {"mode": "standard", "max_attempts": 4}}
#: s3fs settings lidpm gives S3 unless the storage options set them: ``max_concurrency`` 1 reads an object
#: with one GET (s3fs's default, 10, first asks for the object's size with a HEAD to split big objects into
#: parallel ranged GETs: a second request for every read of lidpm's objects, which are a few MB at most).
S3_FILESYSTEM = {"max_concurrency": 1}


def client_options(url: str, storage_options: dict | None = None) -> dict:
    """The storage options a filesystem of ``url`` is created with: the given ones over lidpm's defaults
    (:data:`S3_CLIENT` and :data:`S3_FILESYSTEM` for S3; no listings cache anywhere)."""
    # no listings cache: zarr writes through its own filesystem instance, and a cached listing of a folder
    # would hide an object written since (fsspec answers "missing" from a parent listing it holds)
    opts = {"use_listings_cache": False, **(storage_options or {})}
    if str(url).split("://", 1)[0] in ("s3", "s3a"):
        opts = {**S3_FILESYSTEM, **opts, "config_kwargs": {**S3_CLIENT, **dict(opts.get("config_kwargs") or {})}}
    return opts


def filesystem(url: str, storage_options: dict | None = None):
    """(fsspec filesystem, path inside it) of a URL; a clear error when its package is missing."""
    import fsspec

    opts = client_options(url, storage_options)
    try:
        fs, path = fsspec.core.url_to_fs(url, **opts)
    except ImportError:
        proto = url.split("://", 1)[0]
        pkg = _PACKAGES.get(proto, f"the fsspec implementation of {proto}://")
        raise DataError(display_url(url), f"reading {proto}:// needs {pkg} (pip install {pkg})") from None
    except ValueError as exc:
        raise DataError(display_url(url), f"unusable URL or storage options ({exc})") from None
    return fs, path.rstrip("/")


class StorageError(DataError):
    """A storage service's or the network's error that outlasted the client's retries (:data:`S3_CLIENT`)."""


def _os_error(where: str, exc: Exception) -> DataError:
    return StorageError(where, storage_problem(exc))


_ENDPOINT = re.compile(r"\b[a-zA-Z][a-zA-Z0-9+.-]*://[^/\s\"']+")
#: Modules whose exceptions are a storage service's or the network's, not lidpm's.
_TRANSPORT_MODULES = ("botocore", "aiobotocore", "aiohttp", "s3fs", "gcsfs", "adlfs", "urllib3", "fsspec")


def storage_problem(exc: BaseException) -> str:
    """``storage error: TYPE: first line of the message`` with endpoints (``scheme://host:port``) left out."""
    text = str(exc).splitlines()[0] if str(exc).strip() else ""
    return f"storage error: {type(exc).__name__}: {_ENDPOINT.sub('<endpoint>', text)}".rstrip(": ")


def is_transport_error(exc: BaseException) -> bool:
    """An error of the storage service or the network (a timeout, a dropped connection, a refused request
    that the client's retries did not get through), as opposed to bad input or a bug."""
    import asyncio

    for e in (exc, exc.__cause__, exc.__context__):
        if e is None or isinstance(e, DataError):
            continue
        if isinstance(e, (TimeoutError, asyncio.TimeoutError, ConnectionError)):
            return True
        if type(e).__module__.split(".")[0] in _TRANSPORT_MODULES:
            return True
    return False


_RESUME = "; what was finished is kept: run the command again to resume"


@contextlib.contextmanager
def remote_errors(where: str) -> Iterator[None]:
    """For a command that writes ``where`` (a store): a storage service's or the network's error raised
    inside (after the client's retries, see :data:`S3_CLIENT`) becomes one :class:`StorageError` naming the
    object (or else ``where``) and the error, and saying that a rerun resumes."""
    try:
        yield
    except StorageError as exc:
        raise StorageError(exc.path if exc.path is not None else where, exc.problem + _RESUME) from None
    except DataError:
        raise
    except Exception as exc:  # noqa: BLE001 - re-raised unless it is the storage's
        if not is_transport_error(exc):
            raise
        raise StorageError(where, storage_problem(exc) + _RESUME) from None


class Location:
    """A folder: local (``Path``) or remote (an fsspec URL + storage options). Picklable; the filesystem is
    created lazily in each process."""

    def __init__(self, url: str | Path | Location, storage_options: dict | None = None):
        if isinstance(url, Location):
            storage_options = url.storage_options if storage_options is None else storage_options
            url = url.url
        self.storage_options = dict(storage_options or {})
        if is_url(url):
            self.url = str(url).rstrip("/")
            self.local: Path | None = None
        else:
            self.local = local_path(url).absolute()
            self.url = str(self.local)
        self._fs = None
        self._root = ""

    # -------------------------------------------------------------- identity
    def __str__(self) -> str:
        return display_url(self.url)

    def __repr__(self) -> str:  # never the storage options (they may hold credentials)
        return f"Location({display_url(self.url)!r})"

    def __getstate__(self) -> dict:
        return {"url": self.url, "local": self.local, "storage_options": self.storage_options}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._fs, self._root = None, ""

    def __eq__(self, other) -> bool:
        return isinstance(other, Location) and other.url == self.url

    def __hash__(self) -> int:
        return hash(self.url)

    @property
    def is_local(self) -> bool:
        return self.local is not None

    @property
    def name(self) -> str:
        return posixpath.basename(self.url.rstrip("/"))

    def child(self, rel: str) -> Location:
        if self.local is not None:
            return Location(self.local / rel)
        return Location(f"{self.url}/{rel.strip('/')}", self.storage_options)

    @property
    def fs(self):
        if self._fs is None:
            self._fs, self._root = filesystem(self.url, self.storage_options)
        return self._fs

    def _full(self, rel: str) -> str:
        self.fs  # noqa: B018  (sets _root)
        return f"{self._root}/{rel.strip('/')}" if rel.strip("/") else self._root

    def where(self, rel: str = "") -> str:
        """Displayable name of ``rel`` inside this location (for error messages)."""
        return str(self.local / rel) if self.local is not None else f"{display_url(self.url)}/{rel}".rstrip("/")

    # -------------------------------------------------------------- bytes
    def read_bytes(self, rel: str) -> bytes | None:
        """The object's bytes, None when it does not exist."""
        if self.local is not None:
            try:
                return (self.local / rel).read_bytes()
            except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
                return None
        try:
            return self.fs.cat_file(self._full(rel))
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise _os_error(self.where(rel), exc) from None

    def read_many(self, rels: list[str]) -> dict[str, bytes | None]:
        """:meth:`read_bytes` of several objects; on object storage the requests go out together."""
        if self.local is not None or len(rels) < 2:
            return {rel: self.read_bytes(rel) for rel in rels}
        full = {self._full(rel): rel for rel in rels}
        try:
            got = self.fs.cat(list(full), on_error="return")
        except OSError as exc:
            raise _os_error(self.where(rels[0]), exc) from None
        out: dict[str, bytes | None] = {}
        for path, rel in full.items():
            data = got.get(path) if isinstance(got, dict) else None
            if isinstance(data, FileNotFoundError) or data is None:
                out[rel] = None
            elif isinstance(data, BaseException):
                raise _os_error(self.where(rel), data)
            else:
                out[rel] = data
        return out

    def read_json(self, rel: str) -> dict:
        """A JSON object ({} when absent); a :class:`DataError` naming it when unreadable."""
        data = self.read_bytes(rel)
        if data is None:
            return {}
        try:
            return json.loads(data)
        except ValueError as exc:
            raise DataError(self.where(rel), f"unreadable metadata: {exc}") from None

    def write_bytes(self, rel: str, data: bytes) -> None:
        """Write an object atomically: readers see the old one or the new one, never a part (local: a
        temporary file renamed into place; object stores: one PUT)."""
        if self.local is not None:
            path = self.local / rel
            made = []  # the folders this write creates (deepest first): a failed write removes them again
            if not path.parent.is_dir():  # one stat in the common case (the folder is there)
                made = [p for p in path.parents if p.is_relative_to(self.local) and not p.exists()]
                path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.partial{os.getpid()}")
            try:
                tmp.write_bytes(data)
                os.replace(tmp, path)
            except OSError:  # e.g. ENOSPC: no temporary file, and no folder made for it, left behind
                tmp.unlink(missing_ok=True)
                for d in made:  # deepest first
                    try:
                        d.rmdir()
                    except OSError:
                        break
                raise
            return
        try:
            self.fs.pipe_file(self._full(rel), data)
        except OSError as exc:
            raise _os_error(self.where(rel), exc) from None

    def write_json(self, rel: str, obj: Any) -> None:
        self.write_bytes(rel, json.dumps(obj, separators=(",", ":")).encode())

    def exists(self, rel: str = "") -> bool:
        if self.local is not None:
            return (self.local / rel).exists()
        try:
            return bool(self.fs.exists(self._full(rel)))
        except OSError as exc:
            raise _os_error(self.where(rel), exc) from None

    def isfile(self, rel: str) -> bool:
        if self.local is not None:
            return (self.local / rel).is_file()
        try:
            return bool(self.fs.isfile(self._full(rel)))
        except OSError as exc:
            raise _os_error(self.where(rel), exc) from None

    def listdir(self, rel: str = "", folders_only: bool = False) -> list[str]:
        """Names directly under ``rel`` (files and folders, or ``folders_only``; [] when absent)."""
        if self.local is not None:
            d = self.local / rel
            if not d.is_dir():
                return []
            return sorted(e.name for e in os.scandir(d) if not folders_only or e.is_dir())
        try:
            items = self.fs.ls(self._full(rel), detail=True, refresh=True)
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise _os_error(self.where(rel), exc) from None
        return sorted({posixpath.basename(str(it["name"]).rstrip("/")) for it in items
                       if not folders_only or it.get("type") == "directory"} - {""})

    def remove(self, rel: str) -> None:
        """Delete a file or a folder tree (nothing when absent)."""
        if self.local is not None:
            import shutil

            p = self.local / rel
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink(missing_ok=True)
            return
        try:
            full = self._full(rel)
            if self.fs.exists(full):
                self.fs.rm(full, recursive=True)
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise _os_error(self.where(rel), exc) from None

    def is_empty_or_absent(self) -> bool:
        if self.local is not None:
            return not self.local.exists() or (self.local.is_dir() and not any(self.local.iterdir()))
        return not self.listdir()

    # -------------------------------------------------------------- zarr
    def zarr_store(self, read_only: bool):
        """zarr's store over this folder: ``LocalStore`` locally, ``FsspecStore`` for URLs."""
        import zarr

        if self.local is not None:
            return zarr.storage.LocalStore(self.local, read_only=read_only)
        self.fs  # noqa: B018  (a clear error when the protocol's package is missing)
        # zarr's own (asynchronous) filesystem instance: the synchronous one above runs on fsspec's loop
        opts = client_options(self.url, self.storage_options)
        return zarr.storage.FsspecStore.from_url(self.url, storage_options=opts, read_only=read_only)


class RemotePath:
    """The part of :class:`pathlib.Path` the dataset readers use, over an fsspec URL (read-only)."""

    def __init__(self, url: str, storage_options: dict | None = None, _fs=None):
        self.url = str(url).rstrip("/")
        self.storage_options = dict(storage_options or {})
        self._fs = _fs

    def __getstate__(self) -> dict:
        return {"url": self.url, "storage_options": self.storage_options, "_fs": None}

    @property
    def fs(self):
        if self._fs is None:
            self._fs, _ = filesystem(self.url, self.storage_options)
        return self._fs

    @property
    def _path(self) -> str:
        return self.url.split("://", 1)[1]

    def __str__(self) -> str:
        return display_url(self.url)

    def __repr__(self) -> str:
        return f"RemotePath({display_url(self.url)!r})"

    def __truediv__(self, rel: str) -> RemotePath:
        return RemotePath(f"{self.url}/{str(rel).strip('/')}", self.storage_options, self._fs)

    def __eq__(self, other) -> bool:
        return isinstance(other, RemotePath) and other.url == self.url

    def __hash__(self) -> int:
        return hash(self.url)

    @property
    def name(self) -> str:
        return posixpath.basename(self.url)

    @property
    def stem(self) -> str:
        return self.name.split(".")[0]

    @property
    def suffix(self) -> str:
        return posixpath.splitext(self.name)[1]

    @property
    def parent(self) -> RemotePath:
        return RemotePath(self.url.rsplit("/", 1)[0], self.storage_options, self._fs)

    def resolve(self) -> RemotePath:
        return self

    def absolute(self) -> RemotePath:
        return self

    def _info(self) -> dict | None:
        try:
            return self.fs.info(self._path)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise _os_error(str(self), exc) from None

    def exists(self) -> bool:
        return self._info() is not None

    def is_dir(self) -> bool:
        info = self._info()
        return info is not None and info.get("type") == "directory"

    def is_file(self) -> bool:
        info = self._info()
        return info is not None and info.get("type") == "file"

    def size(self) -> int:
        info = self._info()
        if info is None:
            raise DataError(str(self), "file does not exist")
        return int(info.get("size") or 0)

    def iterdir(self):
        try:
            items = self.fs.ls(self._path, detail=False)
        except FileNotFoundError:
            return iter(())
        except OSError as exc:
            raise _os_error(str(self), exc) from None
        names = sorted({posixpath.basename(str(p).rstrip("/")) for p in items} - {""})
        return iter([self / n for n in names])

    def read_bytes(self) -> bytes:
        try:
            return self.fs.cat_file(self._path)
        except FileNotFoundError:
            raise DataError(str(self), "file does not exist") from None
        except OSError as exc:
            raise _os_error(str(self), exc) from None

    def open(self, mode: str = "rb"):
        """The remote file as a file object (read in blocks: a header costs one request, not the file)."""
        return self.fs.open(self._path, mode)

    def read_text(self) -> str:
        return self.read_bytes().decode()


def cache_root() -> Path:
    """Where lidpm keeps what it can make again: ``$LIDPM_CACHE`` or ``~/.cache/lidpm``."""
    env = os.environ.get("LIDPM_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "lidpm"


def local_copy(path: Path | RemotePath) -> Path:
    """A local path with ``path``'s content, for libraries that read local files only (rosbags): the path itself
    when it is local; a remote file or folder fetched once per machine into ``cache_root()/remote/`` (named by the
    URL and the remote size, so a changed object is fetched again; written to a temporary name, then renamed, so a
    killed fetch leaves nothing that is taken for whole)."""
    if not isinstance(path, RemotePath):
        return Path(path)
    import hashlib
    import shutil

    info = path._info() or {}
    size = int(info.get("size") or 0)
    key = hashlib.sha1(f"{path}|{size}".encode()).hexdigest()[:16]
    target = cache_root() / "remote" / key / path.name
    if target.exists():
        return target
    tmp = target.parent / f".{path.name}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    with remote_errors(str(path)):
        path.fs.get(path._path + ("/" if path.is_dir() else ""), str(tmp) + ("/" if path.is_dir() else ""),
                    recursive=path.is_dir())
    try:
        os.replace(tmp, target)
    except OSError:  # another process fetched it first
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def as_path(path: str | Path | RemotePath, storage_options: dict | None = None) -> Path | RemotePath:
    """An absolute :class:`~pathlib.Path` for a local path or ``file://`` URL (dask workers may run in another
    directory), a :class:`RemotePath` for other URLs."""
    if isinstance(path, RemotePath):
        return path
    if is_url(path):
        return RemotePath(str(path), storage_options)
    return local_path(path).absolute()


def file_size(path: Path | RemotePath) -> int:
    return path.size() if isinstance(path, RemotePath) else path.stat().st_size
