"""The scan records of runs and resampled sets: one object per set and sequence (the ``zarr.json`` of
``runs/NAME/SS`` or ``resampled/NAME/SS``), each scan's record holding one part per output written; sets
written before these records (a done mark in each scan's own ``zarr.json``) are read by listing their scans.

:class:`SetRecords` is the part of :class:`~lidpm_data.store.Store` that keeps them."""

from __future__ import annotations

import json
import time
from collections.abc import MutableMapping

from ..errors import DataError
from ..names import scan_name
from .layout import SET_PARTS
from .stage_records import flush_seconds


class SetRecords:
    """Part of :class:`~lidpm_data.store.Store`: the run and set names, the scan records of each set's
    sequences (read once per Store object), and the order in which a scan's part is begun and ended."""

    def _init_set_records(self) -> None:
        self._top: set[str] | None = None  # a reader's listing of the store's top level
        self._sets: dict[str, MutableMapping[str, dict]] = {}  # "runs/NAME/SS" -> {scan name: record}
        self._sets_dirty: set[str] = set()
        self._sets_unwritten: set[str] = set()  # absent or in the per-scan (done mark) form on disk
        self._child_names: dict[str, list[str]] = {}  # a reader's run and set names

    def _child_groups(self, rel: str) -> list[str]:
        if self.mode == "r":  # a reader lists the store's top level once: no request for an absent runs/
            if rel in self._child_names:
                return self._child_names[rel]
            if self._top is None:
                self._top = set(self.loc.listdir(""))
            if rel.split("/")[0] not in self._top:
                return []
        names = [n for n in self.loc.listdir(rel, folders_only=True) if self.loc.isfile(f"{rel}/{n}/zarr.json")]
        if self.mode == "r":
            self._child_names[rel] = names
        return names

    def _set_records(self, kind: str, name: str, seq: str) -> MutableMapping[str, dict]:
        """{scan name: record} of set ``KIND/NAME``'s sequence ``seq`` (read once per Store object)."""
        rel = f"{kind}/{name}/{seq}"
        if rel not in self._sets:
            self._load_sets(kind, name, [seq], {f"{rel}/zarr.json": self.loc.read_bytes(f"{rel}/zarr.json")})
        return self._sets[rel]

    def set_scans(self, kind: str, name: str) -> dict[tuple[str, int], dict]:
        """{(sequence, scan): record} of every scan with a record in set ``KIND/NAME`` (``runs`` or ``resampled``;
        the objects of all sequences read in one go). A record holds one entry per part written (SET_PARTS)."""
        todo = [s for s in self.sequences if f"{kind}/{name}/{s}" not in self._sets]
        if todo:
            keys = [f"{kind}/{name}/{s}/zarr.json" for s in todo]
            self._load_sets(kind, name, todo, self.loc.read_many(keys))
        return {(s, int(a)): dict(rec) for s in self.sequences
                for a, rec in self._sets[f"{kind}/{name}/{s}"].items()}

    def _load_sets(self, kind: str, name: str, seqs: list[str], data: dict[str, bytes | None]) -> None:
        for seq in seqs:
            rel = f"{kind}/{name}/{seq}"
            raw = data.get(f"{rel}/zarr.json")
            try:
                attrs = json.loads(raw).get("attributes", {}) if raw else {}
            except ValueError as exc:
                raise DataError(self.loc.where(f"{rel}/zarr.json"), f"unreadable metadata: {exc}") from None
            if "scans" in attrs:
                scans = dict(attrs["scans"])
            else:  # absent, or a set written before these records: the done marks of its scans
                scans = self._legacy_set_records(kind, name, seq) if raw else {}
                self._sets_unwritten.add(rel)
            if self.mode == "r":
                self._sets[rel] = scans
            else:
                from .records import EncodedRecords

                self._sets[rel] = EncodedRecords(scans)

    def _legacy_set_records(self, kind: str, name: str, seq: str) -> dict[str, dict]:
        """The records of a sequence of a set written with a done mark in each scan's own ``zarr.json``."""
        out: dict[str, dict] = {}
        for part, folder in SET_PARTS[kind].items():
            rel = f"{folder}/{name}/{seq}"
            names = [a for a in self.loc.listdir(rel) if a.isdigit()]
            metas = self.loc.read_many([f"{rel}/{a}/zarr.json" for a in names])
            for a in names:
                raw = metas.get(f"{rel}/{a}/zarr.json")
                attrs = json.loads(raw).get("attributes", {}) if raw else {}
                if attrs.get("done"):
                    out.setdefault(a, {})[part] = {k: v for k, v in attrs.items() if k != "done"}
        return out

    def _begin_part(self, kind: str, name: str, seq: str, i: int, part: str) -> None:
        """Before scan ``i``'s ``part`` is written: its record loses that part (a run's ``run`` part: the whole
        record, the others are made from it), and that is written out at once, as is a sequence's records object
        that is absent or still in the per-scan form: a kill while the part is written leaves it unlisted."""
        rel = f"{kind}/{name}/{seq}"
        recs = self._set_records(kind, name, seq)
        key = scan_name(i)
        rec = recs.get(key)
        if rec is not None and part in rec:
            rest = {} if part == next(iter(SET_PARTS[kind])) else {k: v for k, v in rec.items() if k != part}
            if rest:
                recs[key] = rest
            else:
                del recs[key]
            self._sets_dirty.add(rel)
        if rel in self._sets_unwritten:
            self._sets_dirty.add(rel)
        if self._sets_dirty:
            self.flush_records()

    def _end_part(self, kind: str, name: str, seq: str, i: int, part: str, attrs: dict, flush: bool) -> None:
        """Scan ``i``'s ``part`` is whole: add it to the scan's record (written out now, or with ``flush=False``
        by the next :meth:`flush_records`, at the latest a couple of seconds later with the next part)."""
        rel = f"{kind}/{name}/{seq}"
        recs = self._set_records(kind, name, seq)
        key = scan_name(i)
        recs[key] = {**recs.get(key, {}), part: attrs}
        self._sets_dirty.add(rel)
        if flush or time.monotonic() - self._flushed_at >= flush_seconds():
            self.flush_records()

    def forget_scans(self, kind: str, name: str, keys: list[tuple[str, int]]) -> None:
        """Drop the records of ``keys`` in set ``KIND/NAME`` and write that out (before they are written again:
        ``complete --force``, a scan a killed run left half done)."""
        self._require_writable()
        for seq, i in keys:
            recs = self._set_records(kind, name, seq)
            if scan_name(i) in recs:
                del recs[scan_name(i)]
                self._sets_dirty.add(f"{kind}/{name}/{seq}")
        self.flush_records()

    def _keys_with(self, kind: str, name: str, part: str) -> list[tuple[str, int]]:
        return sorted(k for k, rec in self.set_scans(kind, name).items() if part in rec)

    def _drop_sets(self, kind: str, name: str) -> None:
        """Forget the cached records of a removed set."""
        for rel in [r for r in self._sets if r.startswith(f"{kind}/{name}/")]:
            self._sets.pop(rel)
            self._sets_dirty.discard(rel)
            self._sets_unwritten.discard(rel)

    def _flush_set_records(self) -> None:
        """Write the changed records objects of sets, one per sequence (part of :meth:`flush_records`)."""
        for rel in sorted(self._sets_dirty):
            self.loc.write_bytes(f"{rel}/zarr.json", self._sets[rel].object_bytes())
            self._sets_unwritten.discard(rel)
        self._sets_dirty.clear()
