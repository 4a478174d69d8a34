"""Version-1 stores (one group per scan and stage, ~18 files per scan) converted in place to version 2."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ..errors import DataError
from ..lazy import LazyModule
from ..names import scan_name
from ..storage import Location
from .core import Store
from .layout import FORMAT_NAME, FORMAT_VERSION, SCAN_STAGES
from .scans import kept_rings

np = LazyModule("numpy")  # imported on first use


def migrate_v1(path: str | Path | Location, storage_options: dict | None = None,
               progress: Callable[[str, int, int], None] | None = None) -> int:
    """Convert a version-1 store (one group per scan and stage) to version 2 in place; returns the number of
    scans moved. The version-2 rows and records are written beside the old groups, then the root switches to
    version 2 (one write), then the old groups go: a kill before the switch leaves a version-1 store to
    migrate again, one after it a version-2 store (and ``migrate`` again removes the leftovers)."""
    loc = Location(path, storage_options)
    where = loc.local if loc.is_local else str(loc)
    attrs = loc.read_json("zarr.json").get("attributes", {})
    if attrs.get("format_name") != FORMAT_NAME:
        raise DataError(where, f"not a {FORMAT_NAME} (format_name={attrs.get('format_name')!r})")
    version = attrs.get("format_version")
    if version == FORMAT_VERSION:
        if any(loc.exists(f"sequences/{seq}/scans") for seq in attrs.get("sequences", [])):
            st = Store(loc, "a")
            for seq in st.sequences:
                loc.remove(f"sequences/{seq}/scans")
            st.consolidate()
        return 0
    if version != 1:
        raise DataError(where, f"store format version {version}: only version 1 can be migrated")
    st = Store(loc, "a", _migrating=True)
    moved = 0
    for seq in st.sequences:
        rel = f"sequences/{seq}"
        sa = st.sequence_attrs(seq)
        n = int(sa.get("n_scans", 0))
        old = {stage: [loc.read_json(f"{rel}/scans/{scan_name(i)}/{stage}/zarr.json").get("attributes", {})
                       for i in range(n)] for stage in SCAN_STAGES}
        cap = max([int(r.get("counts", {}).get("points", 0)) for r in old["raw"]] + [1])
        st.init_sequence(seq, sa.get("scan_ids", []), st.poses(seq), np.asarray(st._array(f"{rel}/calib_tr")[:]),
                         sa.get("source", ""), cap)
        map_meta = loc.read_json(f"{rel}/map/zarr.json")
        map_rec = map_meta.get("attributes", {})
        if map_rec.get("done"):
            st.put_record(seq, "map", 0, map_rec)
            st.flush_records()
            loc.write_json(f"{rel}/map/zarr.json", {**map_meta, "attributes": {}})  # the record lives in records/
        for stage in ("crop", "sample"):
            st.prepare_stage(seq, stage)
        for i in range(n):
            bad = loc.read_json(f"{rel}/scans/{scan_name(i)}/zarr.json").get("attributes", {}).get("bad")
            if bad:
                st.put_record(seq, "bad", i, bad)
            for stage in SCAN_STAGES:
                rec = old[stage][i]
                if not rec.get("done"):
                    continue
                g = f"{rel}/scans/{scan_name(i)}/{stage}"
                names = {"raw": ("points", "labels"), "crop": ("input_index", "gt_index"),
                         "sample": ("scan", "gt", "disc")}[stage]
                arrays = {k: st._group_array(g, k) for k in names}
                rows = {k: v for k, v in arrays.items() if v is not None}
                if stage == "raw":  # the rings a build keeps now, recovered as the build recovers them
                    ring_rows, ring_counts = kept_rings(arrays["points"])
                    rows.update(ring_rows)
                    rec = {**rec, "counts": {**rec.get("counts", {}), **ring_counts,
                                             **({"labels": 0} if arrays["labels"] is None else {})}}
                st.write_stage_rows(seq, i, stage, rows)
                st.put_record(seq, stage, i, rec)
            moved += 1
            if progress is not None:
                progress(seq, i + 1, n)
        st.flush_records()
    st.write_root_attrs(format_version=FORMAT_VERSION)  # the switch (it drops the stale consolidated metadata)
    st.write_summaries()
    for seq in st.sequences:
        loc.remove(f"sequences/{seq}/scans")
    st.consolidate()
    return moved
