"""The store's format: its name and version, the stage arrays of a scan and how their rows are packed, the
per-scan sets (runs, resampled sets), and the paths of the objects that hold them (layout in
:mod:`lidpm_data.store`)."""

from __future__ import annotations

from pathlib import Path

from ..errors import DataError

FORMAT_NAME = "lidpm-store"
FORMAT_VERSION = 2
SCAN_STAGES = ("raw", "crop", "sample")
#: Rows per chunk of a map's arrays (read here as ``layout.MAP_CHUNK`` when it is used: a test makes it smaller).
MAP_CHUNK = 1 << 18
#: Where a scan's rings came from (:class:`lidpm_data.drive.rings.Beams` ``source``), numbered in raw records' counts
#: (new sources go at the end: older stores keep their numbers).
RING_SOURCES = ("ring ids", "point order", "elevation peaks", "sensor", "firing order", "angular grid")
#: The most rings a scan's stored beam model holds (scans with more keep no rings: they are recovered on use).
MAX_RINGS = 256
#: Inner chunk (rows) of the sharded crop index: a read fetches only the inner chunks it needs.
CROP_INNER = 1 << 16
#: The stage arrays of a scan stage: {stage: {array: (parts packed into the row, dtype, kind, columns)}}.
#: The raw stage's ``ring`` (each point's ring row, -1 none) and ``beams`` (each ring's cone: tan of its slope and
#: its laser's height) are the scan's recovered rings (:func:`lidpm_data.drive.rings.recover_rings`), kept so that
#: range images of the scan need no second recovery (the record's counts: ``beams``, ``ring_columns``,
#: ``ring_source``, ``ring_recorded``, and the recovery's confidence: ``ring_assigned`` per mille of points with a
#: ring, ``ring_residual_mdeg`` median miss from the cones in millidegrees, ``ring_agreement`` per mille, firing
#: order only); :meth:`Store.read_stage` leaves them out, :meth:`Store.read_rings`
#: reads them. ``time``: each point's time (s since the scan's pose time), for drives whose reader gives per-point
#: times (the record's counts: ``time``: 1); absent otherwise.
STAGE_LAYOUT: dict[str, dict[str, tuple[tuple[str, ...], str, str, int]]] = {
    "raw": {"points": (("points",), "float32", "float", 4), "labels": (("labels",), "uint32", "int", 0),
            "ring": (("ring",), "int16", "int", 0), "beams": (("beams",), "float64", "float", 2),
            "time": (("time",), "float32", "float", 0)},
    "crop": {"index": (("input_index", "gt_index"), "uint32", "int", 0)},
    "sample": {"points": (("scan", "gt", "disc"), "float32", "float", 3)},
}


#: Clouds of a completion run: what it delivers, the diffusion output, the refined cloud.
RUN_STAGES = ("final", "diffusion", "refined")
#: The per-scan sets of a store (a run, a resampled set): {kind: {record part: folder of its per-scan nodes}};
#: a run's first part, ``run`` (the completion), is what the others are made from.
SET_PARTS = {"runs": {"run": "runs", "fused": "fused", "scene": "scenes"}, "resampled": {"scan": "resampled"}}

#: An empty zarr v3 group's ``zarr.json``.
EMPTY_GROUP = {"attributes": {}, "zarr_format": 3, "node_type": "group"}


def chunk_key(i: int, ndim: int) -> str:
    return "c/" + "/".join([str(int(i))] + ["0"] * (ndim - 1))


def records_key(seq: str, stage: str) -> str:
    """The object holding the records of one stage of one sequence: the ``zarr.json`` of the (empty) group
    ``sequences/SS/records/STAGE``, records in its attributes under ``scans`` (so zarr sees a plain group)."""
    return f"sequences/{seq}/records/{stage}/zarr.json"


def check_run_name(name: str, path: str | Path | None = None) -> str:
    """A run name is letters, digits, '-', '_' or '.' (not leading); a :class:`DataError` otherwise."""
    if not name or not all(c.isalnum() or c in "-_." for c in name) or name.startswith("."):
        raise DataError(path, f"run name {name!r}: use letters, digits, '-', '_' or '.'")
    return name
