"""The build store: format checks on open, the documented layout, the read API, completion runs, staleness."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _buildtools import SMALL, tiny_world
from typer.testing import CliRunner

from lidpm_data.build_config import BuildConfig
from lidpm_data.errors import DataError
from lidpm_data.store import FORMAT_VERSION, open_store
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
    assert (store / "sequences/00/poses/zarr.json").is_file()
    for rel in ("map/points", "map/labels", "map/cell_keys", "map/cell_offsets", "calib_tr",
                "scans/000000/raw/points", "scans/000000/raw/labels", "scans/000000/crop/input_index",
                "scans/000000/crop/gt_index", "scans/000004/sample/scan", "scans/000004/sample/gt",
                "scans/000004/sample/disc"):
        assert (store / "sequences/00" / rel / "zarr.json").is_file(), rel
    st = open_store(store)
    assert st.attrs["format_name"] == "lidpm-store" and st.attrs["format_version"] == FORMAT_VERSION
    assert st.config == BuildConfig(**SMALL).model_dump()
    rec = st.scan_record("00", 2, "crop")
    assert rec["done"] and set(rec["inputs"]) == {"raw", "map"} and rec["counts"]["gt"] > 0


def test_read_api(built):
    root, store = built
    st = open_store(store)
    assert st.sequences == ["00"] and st.n_scans("00") == 5
    assert st.scan_keys() == [("00", i) for i in range(5)]
    assert st.scan_keys("raw", ["0"]) == [("00", i) for i in range(5)]
    from lidpm_data import kitti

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
    st.create_run("r1", {"sampler": "dpm-solver", "steps": 20})
    pts = np.random.default_rng(0).normal(size=(1000, 3)).astype(np.float32)
    st.write_run("r1", "00", 2, pts, {"seconds": 1.5})
    st.write_run("r1", "00", 0, pts[:10])
    ro = open_store(store)
    assert ro.run_names() == ["r1"]
    assert ro.run_keys("r1") == [("00", 0), ("00", 2)]
    assert ro.run_config("r1") == {"sampler": "dpm-solver", "steps": 20}
    np.testing.assert_array_equal(ro.read_run("r1", "00", 2), pts)
    assert ro.run_attrs("r1", "00", 2) == {"seconds": 1.5}
    # a cloud whose done mark is missing (a killed writer) is not listed and cannot be read
    meta = store / "runs/r1/00/000000/zarr.json"
    d = json.loads(meta.read_text())
    d["attributes"].pop("done")
    meta.write_text(json.dumps(d))
    assert ro.run_keys("r1") == [("00", 2)]
    with pytest.raises(DataError, match="no completed scan"):
        ro.read_run("r1", "00", 0)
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
    meta = store / "sequences/00/scans/000001/crop/zarr.json"
    d = json.loads(meta.read_text())
    d["attributes"]["inputs"]["map"] = "something-else"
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
    assert "lidpm-store v1" in res.output and "5/5" in res.output and "n_gt: 6000" in res.output
    res = CliRunner().invoke(app, ["info", str(built[0])])
    assert res.exit_code == 2
    assert "not a zarr v3 store" in res.output


def test_write_stage_writes_what_zarr_writes(tmp_path, built):
    """The build's direct stage writer produces zarr's own files: metadata equal, chunks equal byte for byte,
    readable by zarr; a rewrite replaces a leftover, record first."""
    import shutil

    import zarr

    from lidpm_data.store import Store, _codec

    store = tmp_path / "copy.zarr"
    shutil.copytree(built[1], store)
    st = Store(store, "a")
    rng = np.random.default_rng(3)
    arrays = {"f": (np.round(rng.normal(size=(5000, 3)) * 10, 3).astype(np.float32), "float"),
              "u": (rng.integers(0, 1 << 20, 4000).astype(np.uint32), "int"),
              "empty": (np.zeros((0, 3), np.float32), "float")}
    st.write_stage("00", 2, "sample", arrays, {"params": "p", "counts": {"f": 5000}})
    mine = store / "sequences/00/scans/000002/sample"
    ref = zarr.open_group(zarr.storage.LocalStore(tmp_path / "ref"), mode="a")
    for name, (data, kind) in arrays.items():
        a = ref.create_array(name, shape=data.shape, dtype=data.dtype, chunks=(max(1, len(data)),) + data.shape[1:],
                             compressors=[_codec(kind)])
        if data.size:
            a[...] = data
        assert json.loads((mine / name / "zarr.json").read_text()) == json.loads(
            (tmp_path / "ref" / name / "zarr.json").read_text())
        ref_chunks = sorted(p.relative_to(tmp_path / "ref" / name) for p in (tmp_path / "ref" / name).rglob("c/**/*")
                            if p.is_file())
        my_chunks = sorted(p.relative_to(mine / name) for p in (mine / name).rglob("c/**/*") if p.is_file())
        assert my_chunks == ref_chunks
        for c in ref_chunks:
            assert (mine / name / c).read_bytes() == (tmp_path / "ref" / name / c).read_bytes()
        back = zarr.open_array(zarr.storage.LocalStore(store), path=f"sequences/00/scans/000002/sample/{name}",
                               mode="r")
        np.testing.assert_array_equal(back[:], data)
        fast = st._stage_array("sequences/00/scans/000002/sample", name)  # the direct reader
        assert fast.dtype == data.dtype and fast.flags.writeable
        np.testing.assert_array_equal(fast, data)
    assert zarr.open_group(zarr.storage.LocalStore(store), path="sequences/00/scans/000002/sample",
                           mode="r").attrs["done"] is True
    # arrays of another layout (two chunks) are read through zarr
    two = zarr.open_group(zarr.storage.LocalStore(store), path="sequences/00/scans/000002/sample", mode="a")
    two.create_array("two", data=arrays["f"][0], chunks=(2500, 3))
    np.testing.assert_array_equal(st._stage_array("sequences/00/scans/000002/sample", "two"), arrays["f"][0])
    assert st._stage_array("sequences/00/scans/000002/sample", "absent") is None
    # a killed attempt left arrays without a record: the stage is missing, and the next write replaces it
    (mine / "zarr.json").unlink()
    assert Store(store, "r").status("00", "sample")[2] == "missing"
    st.write_stage("00", 2, "sample", {"g": arrays["f"]}, {"params": "q"})
    assert sorted(p.name for p in mine.iterdir()) == ["g", "zarr.json"]
    assert Store(store, "r").scan_record("00", 2, "sample")["params"] == "q"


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
        for i in range(open_store(store).n_scans(s)):
            m = store / f"sequences/{s}/scans/{i:06d}/sample/zarr.json"
            rec = json.loads(m.read_text())
            legacy = {k: v for k, v in built_with.stage_params("sample").items() if k != "fps_method"}
            rec["attributes"]["params"] = hashlib.blake2b(json.dumps(legacy, sort_keys=True).encode(),
                                                          digest_size=8).hexdigest()
            m.write_text(json.dumps(rec))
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
    import lidpm_data.store as S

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
