"""Stage records as the process driving a build keeps them: encoded, one stage of one sequence at a time.

A records object of a store holds ``{"scans": {"000123": record, ...}}`` (see :mod:`lidpm_data.store`). As
Python dicts a record takes about 1.5 KB; :class:`EncodedRecords` keeps the JSON text of the whole ``scans``
mapping in one buffer (about 0.2 KB a record, what the object holds) with the byte span of each record, and
decodes a record only when it is read. Records set since the last :meth:`EncodedRecords.encode` wait in a
small dict, already encoded; :meth:`~EncodedRecords.encode` merges them and returns the bytes to write. Keys are
scan names (``%06d`` of the scan index), as everywhere in the store.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, MutableMapping

import numpy as np

_ABSENT = -1


def _index(name: str) -> int:
    if not (isinstance(name, str) and name.isdigit()):
        raise KeyError(name)
    return int(name)


def _dumps(record: dict) -> bytes:
    return json.dumps(record, separators=(",", ":")).encode()


class EncodedRecords(MutableMapping):
    """``{scan name: record}`` of one stage of one sequence, kept as the JSON the records object holds."""

    def __init__(self, scans: Mapping[str, dict] | None = None):
        self._blob = bytearray(b"{}")
        self._start = np.full(0, _ABSENT, np.int64)  # byte span of each record's value in the buffer
        self._end = np.full(0, _ABSENT, np.int64)
        self._pending: dict[int, bytes | None] = {}
        if scans:
            self._pending = {_index(k): _dumps(v) for k, v in scans.items()}
            self.encode()

    # ------------------------------------------------------------------ the mapping
    def _stored(self, i: int) -> bool:
        return i < len(self._start) and self._start[i] != _ABSENT

    def __getitem__(self, name: str) -> dict:
        i = _index(name)
        if i in self._pending:
            value = self._pending[i]
            if value is None:
                raise KeyError(name)
            return json.loads(value)
        if not self._stored(i):
            raise KeyError(name)
        return json.loads(self._blob[self._start[i]:self._end[i]])

    def __setitem__(self, name: str, record: dict) -> None:
        self._pending[_index(name)] = _dumps(record)

    def __delitem__(self, name: str) -> None:
        i = _index(name)
        if name not in self:
            raise KeyError(name)
        self._pending[i] = None

    def __contains__(self, name: object) -> bool:
        try:
            i = _index(name)  # type: ignore[arg-type]
        except KeyError:
            return False
        if i in self._pending:
            return self._pending[i] is not None
        return self._stored(i)

    def _indices(self) -> list[int]:
        stored = set(np.flatnonzero(self._start != _ABSENT).tolist())
        for i, v in self._pending.items():
            if v is None:
                stored.discard(i)
            else:
                stored.add(i)
        return sorted(stored)

    def __iter__(self) -> Iterator[str]:
        return (f"{i:06d}" for i in self._indices())

    def __len__(self) -> int:
        return len(self._indices())

    def clear(self) -> None:
        self._blob = bytearray(b"{}")
        self._start = np.full(0, _ABSENT, np.int64)
        self._end = np.full(0, _ABSENT, np.int64)
        self._pending = {}

    # ------------------------------------------------------------------ encoding
    @property
    def nbytes(self) -> int:
        """Bytes held (the buffer, the spans and the pending records)."""
        return len(self._blob) + self._start.nbytes + self._end.nbytes + sum(
            len(v) for v in self._pending.values() if v is not None)

    def encode(self) -> bytes:
        """The JSON of the mapping, records in scan order (what ``json.dumps(dict(sorted(...)))`` writes,
        compact); the pending records are merged into the buffer first."""
        if self._pending:
            indices = self._indices()
            cap = (indices[-1] + 1) if indices else 0
            start, end = np.full(cap, _ABSENT, np.int64), np.full(cap, _ABSENT, np.int64)
            out = bytearray(b"{")
            view = memoryview(self._blob)
            for i in indices:
                if len(out) > 1:
                    out += b","
                out += b'"%06d":' % i
                start[i] = len(out)
                value = self._pending.get(i)
                out += value if value is not None else view[self._start[i]:self._end[i]]
                end[i] = len(out)
            out += b"}"
            view.release()
            self._blob, self._start, self._end, self._pending = out, start, end, {}
        return bytes(self._blob)
