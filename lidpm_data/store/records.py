"""Stage records as the process driving a build keeps them: encoded, one stage of one sequence at a time.

A records object of a store is the ``zarr.json`` of an empty group holding ``{"scans": {"000123": record,
...}}`` in its attributes (see :mod:`lidpm_data.store`). As Python dicts a record takes about 1.5 KB;
:class:`EncodedRecords` keeps the object's bytes themselves in one buffer (about 0.2 KB a record) with the byte
span of each record, decodes a record only when it is read, and edits the buffer in place: a record set or
removed waits (encoded) until :meth:`EncodedRecords.object_bytes`, which splices it in at its place in scan
order. The buffer is then written as it is — the same bytes ``json.dumps`` writes for the dict with sorted keys,
compact — so the driver's memory holds each record once, without a second copy at each flush.
Keys are scan names (``%06d`` of the scan index), as everywhere in the store.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, MutableMapping

import numpy as np

PREFIX = b'{"attributes":{"scans":{'
SUFFIX = b'}},"zarr_format":3,"node_type":"group"}'
_ABSENT = -1


def _index(name: object) -> int:
    if not (isinstance(name, str) and name.isdigit()):
        raise KeyError(name)
    return int(name)


def _dumps(record: dict) -> bytes:
    return json.dumps(record, separators=(",", ":")).encode()


class EncodedRecords(MutableMapping):
    """``{scan name: record}`` of one stage of one sequence, kept as the bytes of its records object."""

    def __init__(self, scans: Mapping[str, dict] | None = None):
        self._blob = bytearray(PREFIX)
        items = sorted((_index(k), _dumps(v)) for k, v in (scans or {}).items())
        cap = items[-1][0] + 1 if items else 0
        # per scan index: where its pair ("000123":{...}) starts, and where its value starts and ends
        self._pair, self._start, self._end = (np.full(cap, _ABSENT, np.int64) for _ in range(3))
        for k, (i, value) in enumerate(items):
            if k:
                self._blob += b","
            self._pair[i] = len(self._blob)
            self._blob += b'"%06d":' % i
            self._start[i] = len(self._blob)
            self._blob += value
            self._end[i] = len(self._blob)
        self._blob += SUFFIX
        self._pending: dict[int, bytes | None] = {}

    # ------------------------------------------------------------------ the mapping
    def _stored(self, i: int) -> bool:
        return i < len(self._pair) and self._pair[i] != _ABSENT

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
        if name not in self:
            raise KeyError(name)
        self._pending[_index(name)] = None

    def __contains__(self, name: object) -> bool:
        try:
            i = _index(name)
        except KeyError:
            return False
        if i in self._pending:
            return self._pending[i] is not None
        return self._stored(i)

    def _indices(self) -> list[int]:
        present = set(np.flatnonzero(self._pair != _ABSENT).tolist())
        for i, v in self._pending.items():
            if v is None:
                present.discard(i)
            else:
                present.add(i)
        return sorted(present)

    def __iter__(self) -> Iterator[str]:
        return (f"{i:06d}" for i in self._indices())

    def __len__(self) -> int:
        return len(self._indices())

    def clear(self) -> None:
        self.__init__()

    # ------------------------------------------------------------------ the buffer
    @property
    def nbytes(self) -> int:
        """Bytes held (the buffer, the spans and the pending records)."""
        return len(self._blob) + 3 * self._pair.nbytes + sum(len(v) for v in self._pending.values() if v)

    def object_bytes(self) -> bytearray:
        """The records object (``zarr.json``), the pending records spliced in first. The buffer itself, not a
        copy: write it before the next change."""
        for i in sorted(self._pending):
            value = self._pending[i]
            if value is None:
                self._remove(i)
            elif self._stored(i):
                self._splice(int(self._start[i]), int(self._end[i]), value, int(self._start[i]) + 1)
            else:
                self._insert(i, value)
        self._pending = {}
        return self._blob

    def _splice(self, a: int, b: int, data: bytes, first: int) -> None:
        """Replace ``blob[a:b]`` by ``data`` and move every span at ``first`` or beyond."""
        self._blob[a:b] = data
        delta = len(data) - (b - a)
        if delta:
            for arr in (self._pair, self._start, self._end):
                arr[arr >= first] += delta

    def _neighbours(self, i: int) -> tuple[int | None, int | None]:
        """The stored scan indices just before and just after ``i``."""
        before = np.flatnonzero(self._pair[:min(i, len(self._pair))] != _ABSENT)
        after = np.flatnonzero(self._pair[i + 1:] != _ABSENT)
        return (int(before[-1]) if len(before) else None), (int(after[0]) + i + 1 if len(after) else None)

    def _insert(self, i: int, value: bytes) -> None:
        if i >= len(self._pair):
            grow = max(i + 1, 2 * len(self._pair)) - len(self._pair)
            self._pair, self._start, self._end = (np.concatenate([a, np.full(grow, _ABSENT, np.int64)])
                                                  for a in (self._pair, self._start, self._end))
        before, after = self._neighbours(i)
        key = b'"%06d":' % i
        if after is not None:  # in front of the next pair: "key":value,
            at = int(self._pair[after])
            self._splice(at, at, key + value + b",", at)
            self._pair[i], self._start[i] = at, at + len(key)
        elif before is not None:  # after the last pair: ,"key":value
            at = int(self._end[before])
            self._splice(at, at, b"," + key + value, at + 1)  # the last value still ends at ``at``
            self._pair[i], self._start[i] = at + 1, at + 1 + len(key)
        else:  # the only pair
            at = len(PREFIX)
            self._splice(at, at, key + value, at)
            self._pair[i], self._start[i] = at, at + len(key)
        self._end[i] = self._start[i] + len(value)

    def _remove(self, i: int) -> None:
        if not self._stored(i):
            return
        before, after = self._neighbours(i)
        if after is not None:  # the pair and its comma
            a, b = int(self._pair[i]), int(self._pair[after])
        elif before is not None:  # the comma before it and the pair
            a, b = int(self._end[before]), int(self._end[i])
        else:
            a, b = int(self._pair[i]), int(self._end[i])
        self._pair[i] = self._start[i] = self._end[i] = _ABSENT
        self._splice(a, b, b"", b)
