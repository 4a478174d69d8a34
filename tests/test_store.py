"""The build store: format checks on open, the documented layout, the read API, completion runs, staleness."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _buildtools import SMALL, tiny_world
from typer.testing import CliRunner

from lidpm_data.errors import DataError
from lidpm_data.store import FORMAT_VERSION, open_store
from lidpm_data.store.build_config import BuildConfig
from pipelines.build import build
from pipelines.cli import app


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tiny_world(tmp_path_factory.mktemp("kitti"), n_scans=5)
    store = tmp_path_factory.mktemp("st") / "s.zarr"
    build(root, store, config=BuildConfig(**SMALL))
    return root, store


def test_open_refuses_missing_foreign_and_other_versions(tmp_path, built):
    with pytest.raises(DataError, match="does not exist"):
        open_store(tmp_path / "nope.zarr")
    (tmp_path / "plain").mkdir()
    with pytest.raises(DataError, match="not a zarr v3 store"):
        open_store(tmp_path / "plain")
    import zarr

    zarr.open_group(str(tmp_path / "other.zarr"), mode="w", attributes={"hello": 1})
    with pytest.raises(DataError, match="not a lidpm-store"):
        open_store(tmp_path / "other.zarr")
    import shutil

    old = tmp_path / "old.zarr"
    shutil.copytree(built[1], old)
    meta = json.loads((old / "zarr.json").read_text())
    meta["attributes"]["format_version"] = FORMAT_VERSION + 1
    (old / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match="format version"):
        open_store(old)


def test_layout_matches_the_documented_tree(built):
    _, store = built
    for rel in ("poses", "calib_tr", "map/points", "map/labels", "map/cell_keys", "map/cell_offsets", "raw/points",
                "raw/labels", "crop/index", "sample/points"):
        assert (store / "sequences/00" / rel / "zarr.json").is_file(), rel
    for stage in ("raw", "crop", "sample", "map", "summary"):
        assert (store / f"sequences/00/records/{stage}/zarr.json").is_file(), stage
    assert not (store / "sequences/00/scans").exists()
    st = open_store(store)
    assert st.attrs["format_name"] == "lidpm-store" and st.attrs["format_version"] == FORMAT_VERSION == 2
    assert st.config == BuildConfig(**SMALL).model_dump()
    rec = st.scan_record("00", 2, "crop")
    assert rec["done"] and set(rec["inputs"]) == {"raw", "map"} and rec["counts"]["gt"] > 0
    # plain zarr reads it (consolidated metadata: the whole tree from the root object) and so does dask
    import dask.array as da
    import zarr

    root = zarr.open_group(str(store), mode="r", use_consolidated=True)
    assert root.metadata.consolidated_metadata is not None
    nodes = json.loads((store / "zarr.json").read_text())["consolidated_metadata"]["metadata"]
    assert "sequences/00/records" in nodes  # the records group; its stage groups (per-scan records) and the
    assert not [k for k in nodes if "/records/" in k or k.startswith(".lidpm-writer.lock")]  # lock are left out
    import warnings

    with warnings.catch_warnings():  # every object is a zarr node: listing the tree warns about nothing
        warnings.simplefilter("error")
        listed = zarr.open_group(str(store), mode="r", use_consolidated=False)
        stages = sorted(n for n, _ in listed["sequences/00/records"].groups())
    assert stages == sorted(p.name for p in (store / "sequences/00/records").iterdir() if p.is_dir())
    assert {"raw", "map", "crop", "sample"} <= set(stages)
    raw = root["sequences/00/raw/points"]
    n = rec_n = st.scan_record("00", 3, "raw")["counts"]["points"]
    np.testing.assert_array_equal(raw[3, :n], st.read_raw("00", 3)[0])
    assert not raw[3, rec_n:].any()  # rows past the count are zero
    samples = da.from_zarr(str(store), component="sequences/00/sample/points")
    assert samples.shape == (5, SMALL["n_scan"] + SMALL["n_gt"] + SMALL["n_disc"], 3)
    np.testing.assert_array_equal(samples[1, :SMALL["n_scan"]].compute(), st.read_samples("00", 1)["scan"])
    crop = root["sequences/00/crop/index"]
    c = st.scan_record("00", 2, "crop")["counts"]
    inp, gt = st.read_crop_index("00", 2)
    np.testing.assert_array_equal(crop[2, :c["input"] + c["gt"]], np.r_[inp, gt])


def test_few_objects_per_scan(tmp_path):
    """raw + crop + sample hold 4 objects per scan (6 with kept rings), whatever the number of scans; records
    are one object per sequence and stage."""
    counts, ringed = {}, {}
    for n in (3, 6):
        root = tiny_world(tmp_path / f"w{n}", n_scans=n, n_points=1500)
        store = tmp_path / f"s{n}.zarr"
        build(root, store, config=BuildConfig(**SMALL))
        counts[n] = sum(1 for p in store.rglob("*") if p.is_file())
        st = open_store(store)
        ringed[n] = sum(st.read_rings("00", i) is not None for i in range(n))
        chunks = [p for p in store.rglob("*") if p.is_file() and "/c/" in str(p.relative_to(store))
                  and p.relative_to(store).parts[2] in ("raw", "crop", "sample")]
        assert len(chunks) == 4 * n + 2 * ringed[n]
    assert counts[6] - counts[3] == 4 * 3 + 2 * (ringed[6] - ringed[3])  # per added scan, nothing else grows


def test_read_api(built):
    root, store = built
    st = open_store(store)
    assert st.sequences == ["00"] and st.n_scans("00") == 5
    assert st.scan_keys() == [("00", i) for i in range(5)]
    assert st.scan_keys("raw", ["0"]) == [("00", i) for i in range(5)]
    from lidpm_data.formats import kitti

    seq = kitti.open_sequence(root, "00")
    np.testing.assert_allclose(st.pose("00", 3), seq.poses[3])
    raw, lab = st.read_raw("00", 3)
    src_pts, src_lab = seq.read(3)
    np.testing.assert_array_equal(raw, src_pts)
    np.testing.assert_array_equal(lab, src_lab)
    assert raw.dtype == np.float32 and lab.dtype == np.uint32
    inp, gt = st.read_input("00", 3), st.read_gt("00", 3)
    assert inp.dtype == gt.dtype == np.float32 and inp.shape[1] == gt.shape[1] == 3
    s = st.read_samples("00", 3)
    assert s["scan"].shape == (SMALL["n_scan"], 3) and s["gt"].shape == (SMALL["n_gt"], 3)
    assert s["disc"].shape == (SMALL["n_disc"], 3)
    pts, labels = st.read_map("00")
    assert pts.dtype == np.float32 and labels.dtype == np.uint16 and len(pts) == len(labels)
    with pytest.raises(DataError, match="scans 0..4"):
        st.read_raw("00", 5)
    with pytest.raises(DataError, match="no sequence 07"):
        st.read_map("07")


def test_runs_round_trip_and_read_only(tmp_path, built):
    import shutil

    store = tmp_path / "copy.zarr"
    shutil.copytree(built[1], store)
    ro = open_store(store)
    with pytest.raises(DataError, match="read-only"):
        ro.write_run("r1", "00", 0, np.zeros((4, 3), np.float32))
    st = open_store(store, mode="a")
    assert json.loads((store / "zarr.json").read_text()).get("consolidated_metadata")
    st.create_run("r1", {"sampler": "dpm-solver", "steps": 20})
    # a new node outside a build: no stale consolidated copy stays behind (plain zarr lists the tree)
    assert not json.loads((store / "zarr.json").read_text()).get("consolidated_metadata")
    import zarr

    assert "r1" in zarr.open_group(str(store), mode="r")["runs"]
    pts = np.random.default_rng(0).normal(size=(1000, 3)).astype(np.float32)
    st.write_run("r1", "00", 2, pts, {"seconds": 1.5})
    st.write_run("r1", "00", 0, pts[:10])
    ro = open_store(store)
    assert ro.run_names() == ["r1"]
    assert ro.run_keys("r1") == [("00", 0), ("00", 2)]
    assert ro.run_config("r1") == {"sampler": "dpm-solver", "steps": 20}
    np.testing.assert_array_equal(ro.read_run("r1", "00", 2), pts)
    assert ro.run_attrs("r1", "00", 2) == {"seconds": 1.5}
    # the run's scan records are one object per sequence: a scan whose record was not written (a killed
    # writer) is not listed
    records = store / "runs/r1/00/zarr.json"
    d = json.loads(records.read_text())
    assert sorted(d["attributes"]["scans"]) == ["000000", "000002"]
    d["attributes"]["scans"].pop("000000")
    records.write_text(json.dumps(d))
    assert open_store(store).run_keys("r1") == [("00", 2)]
    # a run written before these records (a done mark in each scan's own zarr.json) is still read ...
    records.write_text(json.dumps({"attributes": {}, "zarr_format": 3, "node_type": "group"}))
    legacy = open_store(store)
    assert legacy.run_keys("r1") == [("00", 0), ("00", 2)] and legacy.run_attrs("r1", "00", 2) == {"seconds": 1.5}
    # ... where a cloud whose done mark is missing (a killed writer) is not listed and cannot be read
    meta = store / "runs/r1/00/000000/zarr.json"
    d = json.loads(meta.read_text())
    d["attributes"].pop("done")
    meta.write_text(json.dumps(d))
    ro = open_store(store)
    assert ro.run_keys("r1") == [("00", 2)]
    with pytest.raises(DataError, match="no completed scan"):
        ro.read_run("r1", "00", 0)
    # a writer converts the sequence's records the first time it writes there
    open_store(store, mode="a").write_run("r1", "00", 1, pts[:20], {"seconds": 2.0})
    assert sorted(json.loads(records.read_text())["attributes"]["scans"]) == ["000001", "000002"]
    assert open_store(store).run_keys("r1") == [("00", 1), ("00", 2)]
    with pytest.raises(DataError, match="no run named"):
        ro.run_config("r2")
    with pytest.raises(DataError, match="run name"):
        st.write_run("../evil", "00", 1, pts)


def test_changed_config_needs_force_and_makes_dependents_stale(tmp_path, built):
    import shutil

    root = built[0]
    store = tmp_path / "copy.zarr"
    shutil.copytree(built[1], store)
    changed = BuildConfig(**{**SMALL, "n_gt": 5000})
    with pytest.raises(DataError, match="--force sample"):
        build(root, store, config=changed)
    res = build(root, store, config=changed, force=["sample"])
    computed = {r.stage: r.computed for r in res.reports}
    assert computed == {"raw": 0, "map": 0, "crop": 0, "sample": 5}
    assert open_store(store).read_samples("00", 1)["gt"].shape == (5000, 3)
    # a map change invalidates crops and samples built from the old map
    changed2 = BuildConfig(**{**SMALL, "n_gt": 5000, "map_voxel": 0.2})
    with pytest.raises(DataError, match="--force map"):
        build(root, store, config=changed2, force=["sample"])
    res = build(root, store, config=changed2, force=["map"])
    assert {r.stage: r.computed for r in res.reports} == {"raw": 0, "map": 1, "crop": 5, "sample": 5}


def test_stale_records_are_not_done(tmp_path, built):
    import shutil

    store = tmp_path / "copy.zarr"
    shutil.copytree(built[1], store)
    meta = store / "sequences/00/records/crop/zarr.json"
    d = json.loads(meta.read_text())
    d["attributes"]["scans"]["000001"]["inputs"]["map"] = "something-else"
    meta.write_text(json.dumps(d))
    st = open_store(store)
    assert st.status("00", "crop")[1] == "stale"
    assert st.status("00", "sample")[1] == "stale"
    assert ("00", 1) not in st.scan_keys("sample")
    res = build(built[0], store)
    # the crop is recomputed; it comes out identical (same digest), so its sample is current again
    assert {r.stage: r.computed for r in res.reports} == {"raw": 0, "map": 0, "crop": 1, "sample": 0}
    assert open_store(store).status("00", "sample")[1] == "done"


def test_info_command(built):
    res = CliRunner().invoke(app, ["info", str(built[1])], env={"COLUMNS": "160"})
    assert res.exit_code == 0, res.output
    assert "lidpm-store v2" in res.output and "5/5" in res.output and "n_gt: 6000" in res.output
    res = CliRunner().invoke(app, ["info", str(built[0])])
    assert res.exit_code == 2
    assert "not a zarr v3 store" in res.output


def test_stage_rows_rewrite_and_records(tmp_path, built):
    """A task writes only its scan's rows; the record (put by the driver) makes them visible; a shorter
    rewrite of a crop leaves nothing of the longer one; the direct row reader equals zarr."""
    import shutil

    import zarr

    from lidpm_data.store import Store

    store = tmp_path / "copy.zarr"
    shutil.copytree(built[1], store)
    st = Store(store, "a")
    rec = st.scan_record("00", 2, "crop")
    inp, gt = st.read_crop_index("00", 2)
    st.remove_stage("00", "crop", [2])
    assert Store(store, "r").status("00", "crop")[2] == "missing"
    assert Store(store, "r").status("00", "sample")[2] == "missing" or \
        Store(store, "r").status("00", "sample")[2] == "stale"
    st.write_stage_rows("00", 2, "crop", {"input_index": inp[:10].astype(np.uint32),
                                          "gt_index": gt[:5].astype(np.uint32)})
    assert Store(store, "r").status("00", "crop")[2] == "missing"  # rows alone are not a done stage
    st.put_record("00", "crop", 2, {**rec, "counts": {"input": 10, "gt": 5}})
    st.flush_records()
    ro = Store(store, "r")
    a, b = ro.read_crop_index("00", 2)
    np.testing.assert_array_equal(a, inp[:10])
    np.testing.assert_array_equal(b, gt[:5])
    row = zarr.open_group(str(store), mode="r")["sequences/00/crop/index"][2]
    np.testing.assert_array_equal(row[:15], np.r_[inp[:10], gt[:5]])
    assert not row[15:].any()  # nothing left of the longer crop
    # raw and sample rows: the direct decoder equals zarr's reading
    for rel, i in (("sequences/00/raw/points", 1), ("sequences/00/sample/points", 4)):
        arr = zarr.open_array(str(store), path=rel, mode="r")
        np.testing.assert_array_equal(ro._read_row(rel, i, arr.shape[1]), arr[i])
    # too long for the row: a clear error
    with pytest.raises(DataError, match="do not fit"):
        st.write_stage_rows("00", 1, "raw", {"points": np.zeros((10 ** 6, 4), np.float32)})


def test_version_1_store_is_refused_with_the_migrate_command_and_migrates(tmp_path, built):
    from _buildtools import assert_same_store, write_v1_copy

    old = tmp_path / "old.zarr"
    write_v1_copy(built[1], old)
    with pytest.raises(DataError, match=f"lidpm-data migrate {old}"):
        open_store(old)
    res = CliRunner().invoke(app, ["info", str(old)], env={"COLUMNS": "200"})
    assert res.exit_code == 2 and "lidpm-data migrate" in res.output
    res = CliRunner().invoke(app, ["migrate", str(old)], env={"COLUMNS": "160"})
    assert res.exit_code == 0, res.output
    assert "5 scans" in res.output
    assert not (old / "sequences/00/scans").exists()
    assert_same_store(built[1], old)
    res = CliRunner().invoke(app, ["migrate", str(old)])
    assert res.exit_code == 0 and "already" in res.output


def test_store_from_before_fps_method_stays_done(tmp_path, built):
    """A store written before the ``fps_method`` setting existed was sampled with the exact FPS: it stays
    complete, and a rebuild does nothing but record the setting."""
    import hashlib
    import shutil

    store = tmp_path / "old.zarr"
    shutil.copytree(built[1], store)
    meta = store / "zarr.json"
    d = json.loads(meta.read_text())
    built_with = BuildConfig(**d["attributes"]["config"])
    for s in open_store(store).sequences:  # the records an exact-FPS build wrote before the field existed
        m = store / f"sequences/{s}/records/sample/zarr.json"
        recs = json.loads(m.read_text())
        legacy = {k: v for k, v in built_with.stage_params("sample").items() if k != "fps_method"}
        for rec in recs["attributes"]["scans"].values():
            rec["params"] = hashlib.blake2b(json.dumps(legacy, sort_keys=True).encode(), digest_size=8).hexdigest()
        m.write_text(json.dumps(recs))
    del d["attributes"]["config"]["fps_method"]
    meta.write_text(json.dumps(d))
    st = open_store(store)
    assert st.build_config.fps_method == "exact"
    assert set(st.status("00", "sample").values()) == {"done"}
    res = build(built[0], store)
    assert res.nothing_to_do
    assert open_store(store).config["fps_method"] == "exact"


def test_map_chunks_and_cached_reads_equal_zarr(tmp_path, monkeypatch):
    """The direct chunk reader (what crops use, with a per-process cache) gives exactly zarr's rows, on a
    map of many chunks, for ranges that cross chunk edges."""
    from lidpm_data.store import layout as S

    monkeypatch.setattr(S, "MAP_CHUNK", 1000)
    root = tiny_world(tmp_path / "w", n_scans=3)
    build(root, tmp_path / "s.zarr", config=BuildConfig(**SMALL), until="map")
    st = open_store(tmp_path / "s.zarr")
    pts, _ = st.read_map("00")
    assert len(pts) > 3000  # several chunks, the last one partial
    chunks = [st.map_chunk("00", k) for k in range((len(pts) + 999) // 1000)]
    np.testing.assert_array_equal(np.concatenate(chunks), pts)
    rng = np.random.default_rng(0)
    for _ in range(5):
        cuts = np.sort(rng.choice(len(pts), 6, replace=False))
        ranges = [(int(cuts[0]), int(cuts[1])), (int(cuts[2]), int(cuts[3])), (int(cuts[4]), int(cuts[5]))]
        a, ra = st.map_rows("00", ranges)
        b, rb = st.map_rows("00", ranges, chunk=lambda k: st.map_chunk("00", k))
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(a, pts[ra])


def test_encoded_records_behave_as_the_dict_and_write_the_same_bytes():
    """The writer's records (:class:`EncodedRecords`): the same mapping as a dict through sets, deletes and
    merges, the same JSON as ``json.dumps(dict(sorted(...)))``, in a fraction of the dict's memory."""
    import json
    import sys

    from lidpm_data.store.records import EncodedRecords

    rng = np.random.default_rng(4)
    def rec(i):
        return {"params": "ab" * 10, "inputs": {"raw": f"{i:020x}", "map": "cd" * 10}, "digest": f"{i * 7:020x}",
                "counts": {"input": int(i), "gt": int(3 * i)}, "done": True}

    ref = {f"{i:06d}": rec(i) for i in rng.permutation(300)}
    enc = EncodedRecords(ref)
    for step in range(400):
        i = int(rng.integers(0, 400))
        name = f"{i:06d}"
        if rng.random() < 0.2 and name in ref:
            del ref[name]
            del enc[name]
        else:
            ref[name] = rec(i + step)
            enc[name] = rec(i + step)
        if step % 37 == 0:  # a flush in the middle: the buffer is the object json.dumps writes
            assert bytes(enc.object_bytes()) == json.dumps({"attributes": {"scans": dict(sorted(ref.items()))},
                                                            "zarr_format": 3, "node_type": "group"},
                                                           separators=(",", ":")).encode()
            assert dict(enc) == ref  # every record decoded from its span in the buffer
        assert (name in enc) == (name in ref) and enc.get(name) == ref.get(name)
    assert dict(enc) == ref and len(enc) == len(ref) and list(enc) == sorted(ref)
    assert json.loads(enc.object_bytes())["attributes"]["scans"] == ref
    as_dicts = sys.getsizeof(ref) + sum(sys.getsizeof(k) + _deep_size(v) for k, v in ref.items())
    assert enc.nbytes < 0.3 * as_dicts, (enc.nbytes, as_dicts)
    for name in list(ref):  # remove them all, one by one
        del enc[name]
        enc.object_bytes()
    assert json.loads(enc.object_bytes()) == {"attributes": {"scans": {}}, "zarr_format": 3, "node_type": "group"}
    enc["000007"] = rec(7)
    enc.clear()
    assert len(enc) == 0 and json.loads(enc.object_bytes())["attributes"]["scans"] == {}


def _deep_size(obj) -> int:
    import sys

    if isinstance(obj, dict):
        return sys.getsizeof(obj) + sum(sys.getsizeof(k) + _deep_size(v) for k, v in obj.items())
    return sys.getsizeof(obj)


def test_stage_digests_without_pydantic_equal_the_models():
    """``lidpm-data info`` computes the stage digests of a stored config without building the pydantic model:
    the same digests, for the defaults and for a changed config; an older config (fields missing) defers to
    the model."""
    from lidpm_data.store.build_config import BuildConfig
    from lidpm_data.store.stage_digests import FIELD_STAGES, stored_digests

    assert FIELD_STAGES == {k: BuildConfig.stage_of(k) for k in BuildConfig.model_fields}
    for cfg in (BuildConfig(), BuildConfig(**SMALL), BuildConfig(map_voxel=0.2, fps_method="exact", seed=3)):
        light = stored_digests(cfg.model_dump())
        assert light == {st: cfg.stage_digest(st) for st in ("raw", "map", "crop", "sample")}
    old = {k: v for k, v in BuildConfig().model_dump().items() if k != "fps_method"}
    assert stored_digests(old) is None


def test_info_imports_nothing_heavy(tmp_path):
    """``lidpm-data info`` reads JSON objects only: no numpy, zarr, dask, torch, open3d, rerun, matplotlib (pydantic:
    typer imports it itself; the time on a 10,000-scan store on S3 is ``benchmarks/bench_scale.py``'s
    business)."""
    import subprocess
    import sys

    root = tiny_world(tmp_path / "data", n_scans=2, n_points=1500)
    build(root, tmp_path / "s.zarr", config=BuildConfig(**SMALL))
    heavy = ("numpy", "zarr", "dask", "torch", "open3d", "rerun", "matplotlib", "scipy", "numcodecs")
    code = ("import sys\nsys.argv = ['lidpm-data', 'info', sys.argv[1], '--no-config']\n"
            "from pipelines.cli import main\ntry:\n    main()\n"
            "except SystemExit as exc:\n    assert not exc.code, exc.code\n"
            f"print(sorted(m for m in {heavy!r} if m in sys.modules), file=sys.stderr)\n")
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "s.zarr")], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert "writer lock: flock" in res.stdout and "2/2" in res.stdout
    assert res.stderr.strip().splitlines()[-1] == "[]", res.stderr


def test_one_pass_states_equal_the_per_scan_states(tmp_path):
    """``status`` (one pass over a sequence's records, what ``info`` uses) says what ``scan_status`` says scan
    by scan, with every kind of state present: done, missing, stale by params, by inputs and by the map, bad."""
    root = tiny_world(tmp_path / "data", n_scans=8, n_points=1500)
    out = tmp_path / "s.zarr"
    build(root, out, config=BuildConfig(**SMALL))
    st = open_store(out, "a")
    st.put_record("00", "crop", 1, None)  # crop missing: sample stale
    st.put_record("00", "sample", 2, None)  # sample missing
    st.put_record("00", "raw", 3, {**st.scan_record("00", 3, "raw"), "params": "other"})  # raw stale
    st.put_record("00", "crop", 4, {**st.scan_record("00", 4, "crop"), "inputs": {"raw": "x", "map": "y"}})
    st.mark_bad("00", 5, "crop", None, "test")
    st.flush_records()
    for store in (st, open_store(out)):  # the writer's encoded records and a reader's dicts
        for stage in ("raw", "crop", "sample"):
            states = store.status("00", stage)
            assert states == {i: store.scan_status("00", i, stage) for i in range(8)}, stage
        assert {v for stage in ("raw", "crop", "sample") for v in store.status("00", stage).values()} == {
            "done", "missing", "stale", "bad"}
    st.put_record("00", "map", 0, {**st.map_record("00"), "params": "other"})  # a stale map: all crops stale
    assert set(st.status("00", "crop").values()) <= {"stale", "missing", "bad"}
    assert st.status("00", "crop") == {i: st.scan_status("00", i, "crop") for i in range(8)}


def test_info_reads_the_build_summary_and_only_while_it_matches(tmp_path, built):
    """A build leaves one summary object per sequence; ``summary`` (``info``) takes the rows from it without
    decoding a single record, and they equal the rows computed from the records. Once a record changes (a
    stale crop written by hand), the stored row no longer matches and the rows come from the records again;
    ``write_summaries`` after a change (a removed sample record) stores the new rows."""
    import shutil

    store = tmp_path / "copy.zarr"
    shutil.copytree(built[1], store)
    assert (store / "sequences/00/records/summary/zarr.json").is_file()
    st = open_store(store)
    rows = st.summary()
    assert not st._records  # no records object decoded: the rows are the stored ones
    computed = open_store(store)
    assert [{**computed._summary_row(s), "poses": r["poses"]} for s, r in zip(computed.sequences, rows,
                                                                             strict=True)] == rows
    assert rows[0]["sample"] == 5 and rows[0]["crop_stale"] == 0
    meta = store / "sequences/00/records/crop/zarr.json"
    d = json.loads(meta.read_text())
    d["attributes"]["scans"]["000001"]["inputs"]["map"] = "something-else"
    meta.write_text(json.dumps(d))
    st = open_store(store)
    rows = st.summary()
    assert st._records  # decoded: the stored row was for other records
    assert (rows[0]["crop"], rows[0]["crop_stale"], rows[0]["sample"], rows[0]["sample_stale"]) == (4, 1, 4, 1)
    w = open_store(store, "a")
    w.put_record("00", "sample", 3, None)
    w.write_summaries()  # written for the records as they are now
    st = open_store(store)
    assert st.summary()[0]["sample"] == 3 and not st._records
    res = CliRunner().invoke(app, ["info", str(store), "--no-config"], env={"COLUMNS": "160"})
    assert res.exit_code == 0 and "3/5" in res.output, res.output
