"""Array I/O of the store: the chunk codec zarr and this package share, zarr's own metadata for arrays this
package writes itself, and the rows and small per-scan arrays read and written straight as chunk objects
(anything of another layout goes through zarr).

:class:`ArrayIO` is the part of :class:`~lidpm_data.store.Store` that opens zarr nodes and moves chunks."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import DataError
from ..lazy import LazyModule
from .layout import EMPTY_GROUP, MAP_CHUNK, chunk_key

np = LazyModule("numpy")  # imported on first use: info reads JSON only

_SHUFFLE = {"float": "shuffle", "int": "bitshuffle"}  # byte shuffle for floats, bit shuffle for indices


def codec(kind: str):
    """zarr's Blosc codec for the arrays of ``kind`` (``float`` or ``int``) this package writes."""
    from zarr.codecs import BloscCodec

    return BloscCodec(cname="lz4", clevel=5, shuffle=_SHUFFLE[kind])


def blosc(kind: str):
    """numcodecs' Blosc with :func:`codec`'s settings: the same bytes zarr's codec writes."""
    import numcodecs

    shuffle = {"shuffle": numcodecs.Blosc.SHUFFLE, "bitshuffle": numcodecs.Blosc.BITSHUFFLE}[_SHUFFLE[kind]]
    return numcodecs.Blosc(cname="lz4", clevel=5, shuffle=shuffle)


_TEMPLATES: dict[tuple, dict] = {}
_DEFAULT_KEYS = {"name": "default", "configuration": {"separator": "/"}}
_LITTLE_ENDIAN = {"name": "bytes", "configuration": {"endian": "little"}}


def direct_layout(meta: dict, chunk_shape: list[int]) -> bool:
    """Whether array metadata ``meta`` is the layout this module decodes straight from its chunk files:
    regular chunks of ``chunk_shape``, default ``c/i/j`` keys, little-endian bytes then Blosc."""
    codecs = meta.get("codecs", [])
    return (meta.get("node_type") == "array"
            and meta.get("chunk_grid", {}).get("configuration", {}).get("chunk_shape") == chunk_shape
            and meta.get("chunk_key_encoding") == _DEFAULT_KEYS
            and len(codecs) == 2 and codecs[0] == _LITTLE_ENDIAN and codecs[1].get("name") == "blosc")


def array_metadata(kind: str, dtype: np.dtype, shape: tuple, chunks: tuple) -> dict:
    """The ``zarr.json`` zarr itself writes for an array of this kind and dtype (asked once per process from a
    throw-away array), with ``shape`` and ``chunks`` filled in."""
    import copy
    import tempfile

    key = (kind, np.dtype(dtype).str, len(shape))
    if key not in _TEMPLATES:
        import zarr

        with tempfile.TemporaryDirectory() as tmp:
            zarr.create_array(zarr.storage.LocalStore(tmp), shape=(1,) * len(shape), chunks=(1,) * len(shape),
                              dtype=dtype, compressors=[codec(kind)])
            _TEMPLATES[key] = json.loads((Path(tmp) / "zarr.json").read_text())
    meta = copy.deepcopy(_TEMPLATES[key])
    meta["shape"] = list(shape)
    meta["chunk_grid"]["configuration"]["chunk_shape"] = list(chunks)
    return meta


def take_rows(array, rows: np.ndarray, gap: int = MAP_CHUNK) -> np.ndarray:
    """``array[rows]`` for increasing ``rows``, reading only the spans they cover."""
    rows = np.asarray(rows, dtype=np.int64)
    if len(rows) == 0:
        return np.zeros((0,) + tuple(array.shape[1:]), dtype=array.dtype)
    cut = np.flatnonzero(np.diff(rows) > gap) + 1
    parts = []
    for seg in np.split(rows, cut):
        lo, hi = int(seg[0]), int(seg[-1]) + 1
        block = np.asarray(array[lo:hi])
        parts.append(block[seg - lo])
    return np.concatenate(parts)


class ArrayIO:
    """Part of :class:`~lidpm_data.store.Store`: zarr's store and nodes (opened on first use, once per Store
    object), stage rows and per-scan groups read and written straight as chunk objects."""

    def _init_arrays(self) -> None:
        self._zstore = None
        self._root_group = None
        self._arrays: dict[str, Any] = {}
        self._direct: dict[str, dict] = {}

    def _zstore_rw(self):
        """zarr's store over the location (created on first use)."""
        if self._zstore is None:
            self._zstore = self.loc.zarr_store(read_only=(self.mode == "r"))
        return self._zstore

    @property
    def _root(self):
        """The zarr root group (opened on first use, without consolidated metadata: always current)."""
        if self._root_group is None:
            import zarr

            self._root_group = zarr.open_group(self._zstore_rw(), mode="r" if self.mode == "r" else "r+",
                                               use_consolidated=False)
        return self._root_group

    def _array(self, rel: str):
        """A zarr array of the store (its metadata read once per Store object)."""
        if rel not in self._arrays:
            import zarr

            self._arrays[rel] = zarr.open_array(self._zstore_rw(), path=rel, mode="r" if self.mode == "r" else "r+")
        return self._arrays[rel]

    def _row_meta(self, rel: str) -> tuple[dict, bool]:
        """(array metadata, whether each row is one plain chunk this module encodes and decodes itself)."""
        if rel not in self._direct:
            meta = self.loc.read_json(f"{rel}/zarr.json")
            if not meta:
                raise DataError(self.path, f"missing array {rel}")
            shape = [int(n) for n in meta.get("shape", [])]
            chunks = meta.get("chunk_grid", {}).get("configuration", {}).get("chunk_shape")
            self._direct[rel] = meta
            meta["_rows_direct"] = bool(len(shape) >= 2 and chunks == [1, *shape[1:]] and direct_layout(meta, chunks))
        meta = self._direct[rel]
        return meta, meta["_rows_direct"]

    def _read_row(self, rel: str, i: int, n: int) -> np.ndarray:
        """Rows ``[0, n)`` of scan ``i`` of the stage array ``rel``: decoded straight from the scan's chunk
        when the array has the one-chunk-per-row layout this module writes, else through zarr."""
        meta, direct = self._row_meta(rel)
        if not direct:
            return np.asarray(self._array(rel)[i, :n])
        import numcodecs

        full = np.zeros(meta["shape"][1:], dtype=np.dtype(meta["data_type"]).newbyteorder("<"))
        data = self.loc.read_bytes(f"{rel}/{chunk_key(i, len(meta['shape']))}")
        if data is not None:  # a row never written reads as zeros (the fill value)
            numcodecs.Blosc().decode(data, out=full)
        return full[:n]

    def _group_array(self, rel: str, name: str) -> np.ndarray | None:
        """Array ``name`` of the per-scan group ``rel`` (None when absent): a single-chunk little-endian Blosc
        array (what :meth:`_write_group` writes) is decoded straight from its chunk, anything else read
        through zarr."""
        meta = self.loc.read_json(f"{rel}/{name}/zarr.json")
        if not meta:
            return None
        shape = tuple(int(n) for n in meta.get("shape", ()))
        if not shape or not direct_layout(meta, [max(1, shape[0]), *shape[1:]]):
            return np.asarray(self._array(f"{rel}/{name}")[:])
        import numcodecs

        out = np.empty(shape, dtype=np.dtype(meta["data_type"]).newbyteorder("<"))
        if out.size == 0:
            return out
        data = self.loc.read_bytes(f"{rel}/{name}/" + "c/" + "/".join(["0"] * len(shape)))
        if data is None:  # zarr: a chunk never written reads as the fill value
            out.fill(meta.get("fill_value") or 0)
            return out
        numcodecs.Blosc().decode(data, out=out)
        return out

    def _write_group(self, rel: str, arrays: dict[str, tuple[np.ndarray, str]], record: dict) -> None:
        """One per-scan group ``rel`` in one go (its parent group exists): each array a single chunk encoded
        by the same Blosc codec as zarr's, with zarr's own metadata, then the group's attributes (``done``).
        Leftovers of an earlier attempt go first, the group's metadata before anything else; then an empty
        group, each array's chunk before its metadata, the record last: whatever a kill leaves is a valid
        zarr group that is not done, and a failed write (a full disk) removes what it wrote."""
        self._remove_group(rel)
        try:
            self.loc.write_bytes(f"{rel}/zarr.json", json.dumps(EMPTY_GROUP).encode())
            for name, (data, kind) in arrays.items():
                data = np.ascontiguousarray(data)
                chunks = (max(1, data.shape[0]),) + data.shape[1:]
                meta = array_metadata(kind, data.dtype, data.shape, chunks)
                if data.size:  # no array ever reads as fill values
                    key = f"{rel}/{name}/c/" + "/".join(["0"] * data.ndim)
                    self.loc.write_bytes(key, blosc(kind).encode(data.astype(data.dtype.newbyteorder("<"),
                                                                              copy=False)))
                self.loc.write_bytes(f"{rel}/{name}/zarr.json", json.dumps(meta, indent=2).encode())
            group = {"attributes": {**record, "done": True}, "zarr_format": 3, "node_type": "group"}
            self.loc.write_bytes(f"{rel}/zarr.json", json.dumps(group, indent=2).encode())
        except (OSError, DataError):
            try:  # best effort (deleting needs no free space): leave the scan missing, no partial group
                self._remove_group(rel)
            except (OSError, DataError):
                pass
            raise

    def _remove_group(self, rel: str) -> None:
        """Delete a group, its ``zarr.json`` first: a kill midway leaves it absent, never done over partial
        arrays."""
        self.loc.remove(f"{rel}/zarr.json")
        self.loc.remove(rel)
