"""The :class:`Store` itself (its parts put together: records, reads, sets, runs, the writer, array I/O), and
opening, creating and recognising a store."""

from __future__ import annotations

from pathlib import Path

from ..errors import DataError
from ..names import normalize_sequence_id
from ..storage import Location
from .arrays import ArrayIO
from .layout import FORMAT_NAME, FORMAT_VERSION
from .runs import Runs
from .scans import ScanReads
from .sets import SetRecords
from .stage_records import StageRecords
from .writer import Writer


class Store(StageRecords, ScanReads, SetRecords, Runs, Writer, ArrayIO):
    """A build store opened read-only (``mode="r"``) or for writing (``mode="a"``); ``path`` is a local path,
    a ``file://`` URL or any fsspec URL (``storage_options`` for its filesystem)."""

    def __init__(self, path: str | Path | Location, mode: str = "r", storage_options: dict | None = None,
                 _migrating: bool = False):
        self.loc = Location(path, storage_options)
        self.mode = mode
        #: a local :class:`Path`, or the URL (credentials removed) of a remote store
        self.path: Path | str = self.loc.local if self.loc.is_local else str(self.loc)
        if self.loc.is_local and self.loc.local.is_file():
            raise DataError(self.path, "is a file, not a store (a store is a folder holding zarr.json)")
        root = self.loc.read_json("zarr.json")
        if not root:
            absent = not self.loc.local.is_dir() if self.loc.is_local else self.loc.is_empty_or_absent()
            if absent:
                raise DataError(self.path, "store does not exist")
            raise DataError(self.path, "not a zarr v3 store (no zarr.json)")
        attrs = root.get("attributes", {})
        if attrs.get("format_name") != FORMAT_NAME:
            raise DataError(self.path, f"not a {FORMAT_NAME} (format_name={attrs.get('format_name')!r})")
        version = attrs.get("format_version")
        if version == 1 and not _migrating:
            raise DataError(self.path, "store format version 1 (one folder per scan, ~18 files each); convert it "
                                       f"in place with: lidpm-data migrate {self.path}")
        if version != FORMAT_VERSION and not (_migrating and version == 1):
            raise DataError(self.path, f"store format version {version} is not {FORMAT_VERSION}; rebuild it "
                                       "with this lidpm")
        self._attrs = attrs
        self._consolidated = (root.get("consolidated_metadata") or {}).get("metadata") or {} if mode == "r" else {}
        self._seq_attrs: dict[str, dict] = {}
        self._init_arrays()
        self._init_scan_reads()
        self._init_stage_records()
        self._init_set_records()

    # ------------------------------------------------------------------ small helpers
    def _group_attrs(self, rel: str) -> dict:
        if rel in self._consolidated:
            return dict(self._consolidated[rel].get("attributes", {}))
        return self.loc.read_json(f"{rel}/zarr.json").get("attributes", {})

    def _require_writable(self) -> None:
        if self.mode == "r":
            raise DataError(self.path, "store is open read-only; use open_store(path, mode='a')")

    def _check_scan(self, seq: str, i: int) -> tuple[str, int]:
        seq = self._seq(seq)
        n = self.n_scans(seq)
        if not 0 <= int(i) < n:
            raise DataError(self.path, f"sequence {seq} has scans 0..{n - 1}, not {i}")
        return seq, int(i)

    def _seq(self, seq: str | int) -> str:
        s = normalize_sequence_id(seq)
        if s not in self.sequences:
            raise DataError(self.path, f"no sequence {s} in the store (has {', '.join(self.sequences) or 'none'})")
        return s

    # ------------------------------------------------------------------ the store and its sequences
    @property
    def config(self) -> dict:
        return dict(self._attrs.get("config", {}))

    @property
    def build_config(self):
        from .build_config import BuildConfig

        return BuildConfig.from_store(self.config)

    @property
    def attrs(self) -> dict:
        return dict(self._attrs)

    @property
    def sequences(self) -> list[str]:
        return sorted(self._attrs.get("sequences", []))

    def sequence_attrs(self, seq: str) -> dict:
        seq = self._seq(seq)
        if seq not in self._seq_attrs:
            self._seq_attrs[seq] = self._group_attrs(f"sequences/{seq}")
        return dict(self._seq_attrs[seq])

    def n_scans(self, seq: str) -> int:
        return int(self.sequence_attrs(seq).get("n_scans", 0))

    def drive_info(self, seq: str) -> dict:
        """What the reader said of the drive (:meth:`lidpm_data.readers.DriveInfo.record`, plus ``scan_period``);
        empty for stores built before readers recorded it."""
        return dict(self.sequence_attrs(seq).get("drive") or {})

    def scan_period(self, seq: str) -> float:
        """Seconds between the drive's scans (its stamps), 0.1 s (a 10 Hz lidar) when the drive has no stamps."""
        return float(self.drive_info(seq).get("scan_period") or 0.1)


def is_store(path: str | Path | Location, storage_options: dict | None = None) -> bool:
    """Whether ``path`` (local or URL) holds a lidpm store (any format version)."""
    try:
        loc = Location(path, storage_options)
        return loc.read_json("zarr.json").get("attributes", {}).get("format_name") == FORMAT_NAME
    except (DataError, OSError, ValueError):
        return False


def create_store(path: str | Path | Location, config: dict, source_root: str | None, created_by: str,
                 storage_options: dict | None = None) -> Store:
    """Create a new empty store at ``path`` (must not exist, or be an empty folder)."""
    import zarr

    from .lock import LOCK_NAME

    loc = Location(path, storage_options)
    where = loc.local if loc.is_local else str(loc)
    if loc.is_local and loc.local.exists() and not loc.local.is_dir():
        raise DataError(where, "exists and is not a lidpm store")
    if any(n != LOCK_NAME for n in loc.listdir()):
        raise DataError(where, "exists and is not a lidpm store")
    zarr.open_group(loc.zarr_store(read_only=False), mode="a", attributes={  # "a": keep the writer lock
        "format_name": FORMAT_NAME, "format_version": FORMAT_VERSION, "created_by": created_by,
        "config": config, "source_root": source_root, "sequences": [],
    })
    return Store(loc, "a")


def open_store(path: str | Path | Location, mode: str = "r", storage_options: dict | None = None) -> Store:
    """Open a build store (a local path or an fsspec URL): ``mode="r"`` read-only, ``mode="a"`` to add runs
    (or for the build itself).

    Raises :class:`DataError` when it is missing, is not a zarr store or has another format version.
    """
    if mode not in ("r", "a"):
        raise ValueError("mode must be 'r' or 'a'")
    return Store(path, mode, storage_options)
