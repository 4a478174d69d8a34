"""Stage records and staleness: the records of a sequence's scan stages (read and written as one object per
stage), their digests, and the state of every scan ("done", "stale", "missing", "bad") derived from them.

:class:`StageRecords` is the part of :class:`~lidpm_data.store.Store` that keeps them."""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import MutableMapping
from typing import Any

from ..errors import DataError
from ..lazy import LazyModule
from ..names import scan_name
from .layout import EMPTY_GROUP, SCAN_STAGES, records_key

np = LazyModule("numpy")  # imported on first use: info reads JSON only


def flush_seconds() -> float:
    """How old a writer's last records write may get before the next change writes them out
    (``LIDPM_RECORD_FLUSH_SECONDS``, default 2)."""
    try:
        return float(os.environ.get("LIDPM_RECORD_FLUSH_SECONDS", "2"))
    except ValueError:
        return 2.0


def digest_arrays(*arrays: np.ndarray | None) -> str:
    """Content digest of arrays (dtype, shape and bytes)."""
    h = hashlib.blake2b(digest_size=10)
    for a in arrays:
        if a is None:
            h.update(b"none")
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.data)
    return h.hexdigest()


#: A sequence's summary row (``records_key(seq, SUMMARY)``) and the records objects it is computed from.
SUMMARY = "summary"
SUMMARY_INPUTS = (*SCAN_STAGES, "map", "bad")


def _bytes_digest(data: bytes | None) -> str:
    return "absent" if data is None else hashlib.blake2b(data, digest_size=16).hexdigest()


def digest_json(obj: Any) -> str:
    """Digest of a JSON-able value (keys sorted)."""
    return hashlib.blake2b(json.dumps(obj, sort_keys=True).encode(), digest_size=10).hexdigest()


class StageRecords:
    """Part of :class:`~lidpm_data.store.Store`: the stage records of every sequence (read once per Store
    object; a writer keeps them encoded for the whole build and flushes the changed ones), the stage digests of
    the store's config, and the states they give."""

    def _init_stage_records(self) -> None:
        self._records: dict[tuple[str, str], MutableMapping[str, dict]] = {}
        self._records_raw: dict[tuple[str, str], bytes | None] = {}  # read, not decoded yet
        self._records_digest: dict[tuple[str, str], str] = {}  # of the bytes stored (see _records_fingerprint)
        self._dirty: set[tuple[str, str]] = set()
        self._records_groups: set[str] = set()
        self._flushed_at = time.monotonic()
        self._digests: dict[str, str] | None = None
        self._map_states: dict[str, str] = {}  # per sequence (see _map_status)
        self._scan_names: dict[str, list[str]] = {}

    def _config_changed(self) -> None:
        """Forget what was derived from the store's config (the root attributes were rewritten)."""
        self._digests = None
        self._map_states.clear()

    def _stage_records(self, seq: str, stage: str) -> MutableMapping[str, dict]:
        """{scan name: record} of one stage of one sequence (read once per Store object): plain dicts for a
        reader, :class:`~lidpm_data.store.records.EncodedRecords` (about 0.2 KB a record) for a writer, which keeps
        them for the whole build."""
        key = (seq, stage)
        if key not in self._records:
            if key not in self._records_raw:
                self._prefetch_records([key])
            self._decode_records(key)
        return self._records[key]

    def _prefetch_records(self, keys: list[tuple[str, str]]) -> None:
        """Read the records objects of ``keys`` ((sequence, stage) pairs) not read yet, in one go (on object
        storage the requests go out together); decoded when first used."""
        keys = [k for k in keys if k not in self._records and k not in self._records_raw]
        if keys:
            data = self.loc.read_many([records_key(*k) for k in keys])
            for k in keys:
                raw = data.get(records_key(*k))
                self._records_raw[k] = raw
                self._records_digest[k] = _bytes_digest(raw)

    def _decode_records(self, key: tuple[str, str]) -> None:
        seq, stage = key
        rel = records_key(seq, stage)
        raw = self._records_raw.pop(key)
        try:
            meta = json.loads(raw) if raw else {}
        except ValueError as exc:
            raise DataError(self.loc.where(rel), f"unreadable metadata: {exc}") from None
        scans = dict(meta.get("attributes", {}).get("scans", {}))
        if self.mode == "r":
            self._records[key] = scans
        else:
            from .records import EncodedRecords

            self._records[key] = EncodedRecords(scans)

    def put_record(self, seq: str, stage: str, i: int, record: dict | None) -> None:
        """Set (``None``: drop) one scan's record of ``stage`` (``map``: ``i`` = 0; ``bad``: the bad mark).
        Written out by :meth:`flush_records` (here: when the last write is a couple of seconds old)."""
        self._require_writable()
        recs = self._stage_records(seq, stage)
        name = scan_name(i)
        if record is None:
            if recs.pop(name, None) is None:
                return
        else:
            recs[name] = {**record, "done": True} if stage != "bad" else dict(record)
        self._dirty.add((seq, stage))
        if stage in ("raw", "map", "bad"):
            self._map_states.pop(seq, None)
        if time.monotonic() - self._flushed_at >= flush_seconds():
            self.flush_records()

    def flush_records(self) -> None:
        """Write every changed records file, of stages and of sets (one atomic write each)."""
        for seq, stage in sorted(self._dirty):
            if seq not in self._records_groups:  # the records group itself: checked once per Store object
                if not self.loc.isfile(f"sequences/{seq}/records/zarr.json"):
                    self.loc.write_json(f"sequences/{seq}/records/zarr.json", EMPTY_GROUP)
                self._records_groups.add(seq)
            # the object's bytes as json.dumps writes them (records in scan order), kept as they are written
            data = self._records[(seq, stage)].object_bytes()
            self.loc.write_bytes(records_key(seq, stage), data)
            self._records_digest[(seq, stage)] = _bytes_digest(data)
        self._dirty.clear()
        self._flush_set_records()  # the scan records of runs and resampled sets (:mod:`.sets`)
        self._flushed_at = time.monotonic()

    def stage_digests(self) -> dict[str, str]:
        """{stage: digest of its parameters} of the store's config (without pydantic for a config this version
        wrote; cached per Store object)."""
        if self._digests is None:
            from .stage_digests import stored_digests

            self._digests = stored_digests(self.config)
            if self._digests is None:
                cfg = self.build_config
                self._digests = {st: cfg.stage_digest(st) for st in ("map", *SCAN_STAGES)}
        return self._digests

    def scan_record(self, seq: str, i: int, stage: str) -> dict:
        """The stage record of one scan ({} when absent)."""
        return dict(self._stage_records(seq, stage).get(scan_name(i), {}))

    def map_record(self, seq: str) -> dict:
        return dict(self._stage_records(seq, "map").get(scan_name(0), {}))

    def bad(self, seq: str, i: int) -> dict | None:
        """``{stage, path, problem}`` when the scan was recorded as bad, else None."""
        b = self._stage_records(seq, "bad").get(scan_name(i))
        return dict(b) if b else None

    def bad_scans(self, seq: str) -> list[tuple[int, dict]]:
        """(scan, ``{stage, path, problem}``) of every scan of ``seq`` recorded as bad, in scan order."""
        return sorted((int(name), dict(b)) for name, b in self._stage_records(seq, "bad").items()
                      if b and name.isdigit())

    def raw_bad(self, seq: str, i: int) -> bool:
        """Bad at ingestion (unreadable scan): such scans are left out of the map."""
        b = self.bad(seq, i)
        return bool(b) and b.get("stage") == "raw"

    def map_scans(self, seq: str) -> list[int]:
        """The scans a map of ``seq`` aggregates: all but those bad at ingestion."""
        return [i for i in range(self.n_scans(seq)) if not self.raw_bad(seq, i)]

    def status(self, seq: str, stage: str) -> dict[int, str]:
        """Per scan of ``seq``: "done", "stale" (outputs from other params/inputs), "missing" or "bad"."""
        digests = self.stage_digests()
        seq = self._seq(seq)
        n = self.n_scans(seq)
        if stage == "map":
            return {0: self._map_status(seq)}
        if stage not in SCAN_STAGES:
            raise DataError(None, f"unknown stage {stage!r}; stages: map, {', '.join(SCAN_STAGES)}")
        del digests, n
        return dict(enumerate(self._scan_states(seq, SCAN_STAGES[: SCAN_STAGES.index(stage) + 1])[stage]))

    def _scan_states(self, seq: str, stages: tuple[str, ...] = SCAN_STAGES) -> dict[str, list[str]]:
        """{stage: the state of every scan of ``seq``} for ``stages`` (a prefix of the chain raw, crop,
        sample) in one pass over the records: what :meth:`_state` says scan by scan."""
        digests = self.stage_digests()
        map_done = self._map_status(seq) == "done" if len(stages) > 1 else True
        map_digest = self.map_record(seq).get("digest")
        recs = [self._stage_records(seq, st) for st in stages]
        bad = self._stage_records(seq, "bad")
        out: dict[str, list[str]] = {st: [] for st in stages}
        lists = [out[st] for st in stages]
        empty: dict = {}
        params = [digests[st] for st in stages]

        def inputs_ok(st: str, inputs, upstream) -> bool:  # ``inputs == want`` of _state, without a dict
            if not isinstance(inputs, dict):
                return False
            if st == "raw":
                return not inputs
            if st == "crop":
                return len(inputs) == 2 and inputs.get("raw", empty) == upstream and \
                    inputs.get("map", empty) == map_digest
            return len(inputs) == 1 and inputs.get("crop", empty) == upstream

        for name in self._names(seq):
            if name in bad and bad[name]:
                for lst in lists:
                    lst.append("bad")
                continue
            current, upstream = True, None  # upstream: the digest the next stage's inputs must name
            for k, st in enumerate(stages):
                rec = recs[k].get(name) or empty
                done = bool(rec.get("done"))
                current = current and done and rec.get("params") == params[k] and \
                    inputs_ok(st, rec.get("inputs", empty), upstream)
                upstream = rec.get("digest")
                lists[k].append("missing" if not done else
                                "done" if current and (st == "raw" or map_done) else "stale")
        return out

    def _names(self, seq: str) -> list[str]:
        """The scan names of ``seq`` (``000000``, ...), made once per Store object."""
        if seq not in self._scan_names:
            self._scan_names[seq] = [scan_name(i) for i in range(self.n_scans(seq))]
        return self._scan_names[seq]

    def _map_status(self, seq: str) -> str:
        """The map's state; remembered until a raw, map or bad record of ``seq`` (or the config) changes."""
        if seq not in self._map_states:
            self._map_states[seq] = self._compute_map_status(seq)
        return self._map_states[seq]

    def _compute_map_status(self, seq: str) -> str:
        rec = self.map_record(seq)
        if not rec.get("done"):
            return "missing"
        if rec.get("params") != self.stage_digests()["map"]:
            return "stale"
        raw, bad = self._stage_records(seq, "raw"), self._stage_records(seq, "bad")
        raw_digests = []
        for i, name in enumerate(self._names(seq)):
            if (bad.get(name) or {}).get("stage") == "raw":
                continue
            r = raw.get(name, {})
            if not r.get("done"):
                return "stale"
            raw_digests.append([i, r.get("digest")])
        return "done" if rec.get("inputs", {}).get("raw") == digest_json(raw_digests) else "stale"

    _UPSTREAM = {"raw": (), "crop": ("raw", "map"), "sample": ("crop",)}

    def scan_status(self, seq: str, i: int, stage: str, map_current: bool = False) -> str:
        """:meth:`status` of one scan. ``map_current``: the caller knows the map is built and current, which
        saves checking every raw record of the sequence."""
        seq, i = self._check_scan(seq, i)
        map_state = "done" if map_current or stage == "raw" else self._map_status(seq)
        params = {st: self.stage_digests()[st] for st in SCAN_STAGES}
        chain = SCAN_STAGES[: SCAN_STAGES.index(stage) + 1]
        recs = {st: self._stage_records(seq, st) for st in chain}
        return self._state(scan_name(i), chain, recs, self._stage_records(seq, "bad"), params, map_state,
                           self.map_record(seq).get("digest"))

    def _state(self, name: str, chain: tuple, recs: dict, bad: dict, params: dict, map_state: str,
               map_digest) -> str:
        """The state of scan ``name`` for the last stage of ``chain`` (``recs``: {stage: records})."""
        if bad.get(name):
            return "bad"
        mine = {st: recs[st].get(name) or {} for st in chain}
        if not mine[chain[-1]].get("done"):
            return "missing"
        for st in chain:
            rec = mine[st]
            if not rec.get("done") or rec.get("params") != params[st]:
                return "stale"
            want = {up: map_digest if up == "map" else mine[up].get("digest") for up in self._UPSTREAM[st]}
            if rec.get("inputs", {}) != want:
                return "stale"
        if chain[-1] != "raw" and map_state != "done":
            return "stale"
        return "done"

    def scan_keys(self, stage: str = "sample", sequences: list[str] | None = None) -> list[tuple[str, int]]:
        """(sequence, scan index) of every scan whose ``stage`` is done and current (bad scans excluded)."""
        seqs = self.sequences if sequences is None else [self._seq(s) for s in sequences]
        out = []
        for s in seqs:
            out.extend((s, i) for i, st in self.status(s, stage).items() if st == "done")
        return out

    def _require_done(self, seq: str, i: int, stage: str) -> dict:
        rec = self.scan_record(seq, i, stage)
        if not rec.get("done"):
            bad = self.bad(seq, i)
            why = f"recorded as bad ({bad['problem']})" if bad else f"stage '{stage}' not built"
            raise DataError(self.path, f"scan {seq}/{scan_name(i)}: {why}")
        return rec

    def summary(self) -> list[dict]:
        """Per sequence: scan counts per stage state, point counts, map size. Taken from the sequence's summary
        object where the build wrote one for exactly the records and config the store holds now
        (:meth:`write_summaries`; nothing decoded but it), else computed from the records."""
        rows = []
        self._prefetch_records([(s, st) for s in self.sequences for st in (*SUMMARY_INPUTS, SUMMARY)])
        for s in self.sequences:
            row = self._stored_summary_row(s) or self._summary_row(s)
            how = self.sequence_attrs(s).get("pose_source", "")
            row["poses"] = f"{how.get('method')} {how.get('version', '')}".strip() if isinstance(how, dict) else \
                str(how).split(" (")[0]
            rows.append(row)
        return rows

    def write_summaries(self) -> None:
        """Write each sequence's summary row with the fingerprint of what it was computed from (the records
        objects' bytes, the scan count and the config's stage digests), so that :meth:`summary` (``info``) reads
        one small object instead of decoding every record. A build writes them at its end; a summary that no
        longer matches the records is ignored."""
        self._require_writable()
        self.flush_records()
        for s in self.sequences:
            row = self._summary_row(s)
            fp = self._records_fingerprint(s)
            self.loc.write_bytes(records_key(s, SUMMARY), json.dumps(
                {**EMPTY_GROUP, "attributes": {"fingerprint": fp, "row": row}}).encode())

    def _records_fingerprint(self, seq: str) -> str:
        """Digest of everything a summary row is computed from."""
        for st in SUMMARY_INPUTS:
            if (seq, st) not in self._records_digest:
                self._stage_records(seq, st)  # read (a writer reads lazily)
        return digest_json({"n": self.n_scans(seq), "digests": self.stage_digests(),
                            "records": [self._records_digest[(seq, st)] for st in SUMMARY_INPUTS]})

    def _stored_summary_row(self, seq: str) -> dict | None:
        raw = self._records_raw.get((seq, SUMMARY))
        if not raw:
            return None
        try:
            attrs = json.loads(raw).get("attributes", {})
        except ValueError:
            return None  # unreadable: computed from the records instead
        if attrs.get("fingerprint") != self._records_fingerprint(seq) or not isinstance(attrs.get("row"), dict):
            return None
        return dict(attrs["row"])

    def _summary_row(self, s: str) -> dict[str, Any]:
        """One sequence's row of :meth:`summary` (without ``poses``), computed from its records."""
        n = self.n_scans(s)
        row: dict[str, Any] = {"sequence": s, "n_scans": n}
        for st, states in self._scan_states(s).items():
            row[st] = states.count("done")
            row[f"{st}_stale"] = states.count("stale")
        row["bad"] = len(self._stage_records(s, "bad"))
        raw, crop = self._stage_records(s, "raw").values(), self._stage_records(s, "crop").values()
        row["raw_points"] = sum(int(r.get("counts", {}).get("points", 0)) for r in raw)
        row["crop_input_points"] = sum(int(r.get("counts", {}).get("input", 0)) for r in crop)
        row["crop_gt_points"] = sum(int(r.get("counts", {}).get("gt", 0)) for r in crop)
        mrec = self.map_record(s)
        row["map"] = self._map_status(s)
        row["map_points"] = int(mrec.get("counts", {}).get("points", 0)) if mrec.get("done") else 0
        row["map_dynamic"] = mrec.get("dynamic", "labels") if mrec.get("done") else "-"
        row["map_deskewed"] = bool(mrec.get("deskewed", False)) if mrec.get("done") else None
        row.update(ring_summary([r.get("counts", {}) for r in raw]))
        return row


def ring_summary(counts: list[dict]) -> dict:
    """What the raw records say of the scans' rings (``info``): the median number of rows, their most common source,
    and the confidence (:data:`~lidpm_data.store.scans.RING_CONFIDENCE`): the smallest share of points assigned a
    ring and the median residual (degrees) over the scans that kept rings."""
    from collections import Counter

    from .layout import RING_SOURCES

    kept = [c for c in counts if c.get("beams")]
    if not kept:
        return {"ring_rows": 0, "ring_source": "-", "ring_assigned_min": None, "ring_residual_deg": None}
    rows = sorted(int(c["beams"]) for c in kept)
    source = Counter(RING_SOURCES[int(c.get("ring_source", 0))] for c in kept).most_common(1)[0][0]
    assigned = [c["ring_assigned"] / 1000 for c in kept if "ring_assigned" in c]
    residual = sorted(c["ring_residual_mdeg"] / 1000 for c in kept if "ring_residual_mdeg" in c)
    return {"ring_rows": rows[len(rows) // 2], "ring_source": source,
            "ring_assigned_min": min(assigned) if assigned else None,
            "ring_residual_deg": residual[len(residual) // 2] if residual else None}
