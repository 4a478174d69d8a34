"""``lidpm-data evaluate``: file mode (--json keys and values, bad input), the report writer and the store wiring."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from lidpm_data import metrics as M
from lidpm_data.formats.pointio import write_cloud
from pipelines import report as R
from pipelines.cli import app

runner = CliRunner()


def scene(rng: np.random.Generator, n: int) -> np.ndarray:
    """A street-like cloud: a ground plane and two walls, within 45 m."""
    g = np.c_[rng.uniform(-45, 45, (n, 2)), rng.normal(-1.7, 0.02, n)]
    w1 = np.c_[rng.uniform(-45, 45, n // 3), np.full(n // 3, 8.0), rng.uniform(-1.7, 3, n // 3)]
    w2 = np.c_[rng.uniform(-45, 45, n // 3), np.full(n // 3, -9.0), rng.uniform(-1.7, 3, n // 3)]
    return np.concatenate([g, w1, w2]).astype(np.float32)


@pytest.fixture
def clouds(tmp_path):
    rng = np.random.default_rng(7)
    gt = scene(rng, 6000)
    pred = gt[::2] + rng.normal(0, 0.04, (len(gt[::2]), 3)).astype(np.float32)
    write_cloud(tmp_path / "gt.ply", gt)
    np.save(tmp_path / "pred.npy", pred)
    return tmp_path / "pred.npy", tmp_path / "gt.ply", pred, gt


def test_help_lists_evaluate():
    res = runner.invoke(app, ["evaluate", "--help"])
    assert res.exit_code == 0
    assert "Examples" in res.output and "--baseline" in res.output


def test_json_keys_and_values(clouds):
    pred_path, gt_path, pred, gt = clouds
    res = runner.invoke(app, ["evaluate", str(pred_path), str(gt_path), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert list(out) == list(M.METRIC_KEYS)
    ref = M.evaluate_pair(pred, gt)  # the .ply stores float32 like the array
    for k in M.METRIC_KEYS:
        assert out[k] == pytest.approx(ref[k], rel=1e-12), k
    assert 0 < out["cd"] < 0.5 and 0 < out["iou_0.5"] < 1 and 0 < out["fscore"] < 100


def test_identical_files_json(clouds):
    _, gt_path, _, _ = clouds
    out = json.loads(runner.invoke(app, ["evaluate", str(gt_path), str(gt_path), "--json"]).stdout)
    assert out["cd"] == 0.0 and out["jsd_3d"] == pytest.approx(0, abs=1e-7)
    assert out["iou_0.1"] == pytest.approx(1.0) and out["fscore"] == pytest.approx(100.0)


def test_table_output(clouds):
    pred_path, gt_path, _, _ = clouds
    res = runner.invoke(app, ["evaluate", str(pred_path), str(gt_path)])
    assert res.exit_code == 0, res.output
    for k in M.METRIC_KEYS:
        assert k in res.output


def test_max_range_crop(clouds, tmp_path):
    pred_path, gt_path, pred, gt = clouds
    res = runner.invoke(app, ["evaluate", str(pred_path), str(gt_path), "--json", "--max-range", "20"])
    out = json.loads(res.stdout)
    ref = M.evaluate_pair(M.crop_prediction(pred, 20), M.crop_prediction(gt, 20))
    assert out["cd"] == pytest.approx(ref["cd"], rel=1e-12)


@pytest.mark.parametrize("bad", ["missing.ply", "broken.npy", "empty.npy", "wrong.txt"])
def test_bad_input_exits_2_naming_the_file(clouds, tmp_path, bad):
    _, gt_path, _, _ = clouds
    if bad == "broken.npy":
        (tmp_path / bad).write_bytes(b"not a numpy file")
    if bad == "empty.npy":
        np.save(tmp_path / bad, np.zeros((0, 3), np.float32))
    if bad == "wrong.txt":
        (tmp_path / bad).write_text("1 2 3\n")
    res = runner.invoke(app, ["evaluate", str(tmp_path / bad), str(gt_path)])
    assert res.exit_code == 2
    assert bad in res.output and "Traceback" not in res.output


def test_needs_gt_or_run(clouds):
    pred_path, gt_path, _, _ = clouds
    assert runner.invoke(app, ["evaluate", str(pred_path)]).exit_code == 2
    res = runner.invoke(app, ["evaluate", str(pred_path), str(gt_path), "--baseline", "input"])
    assert res.exit_code == 2


# -------------------------------------------------------------------------------------------- report writer


def fake_cases(rng: np.random.Generator, n: int) -> list[R.ScanCase]:
    cases = []
    for i in range(n):
        gt = scene(rng, 3000).astype(np.float64)
        model = gt[::2] + rng.normal(0, 0.05, (len(gt[::2]), 3))
        scan = gt[rng.choice(len(gt), 300, replace=False)]
        cases.append(R.ScanCase("08", i * 10, gt, {R.MODEL: model, "input": np.tile(scan, (10, 1))}))
    return cases


def is_png(path) -> bool:
    data = path.read_bytes()
    return len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_writer_files(tmp_path):
    rng = np.random.default_rng(3)
    cases = fake_cases(rng, 3)
    out = tmp_path / "report"
    config = R.EvaluateConfig(version="test", store="fake", run="tiny", baselines=["input"], max_images=2)
    with R.atomic_dir(out) as tmp:
        ev = R.run_evaluation(cases, [R.MODEL, "input"], tmp / "images", R.pick_image_scans(3, 2))
        paths = R.write_report(ev, tmp, config)
        assert not out.exists()  # nothing visible before the end
    assert out.is_dir() and not any(p.name.startswith(".") for p in tmp_path.iterdir())
    for name in ("report.md", "scans.csv", "dataset.csv", "metrics.json", "summary.png", "config.json"):
        assert (out / name).is_file(), name
    assert {p.name for p in paths.values()} >= {"report.md", "summary.png"}
    images = sorted((out / "images").glob("*.png"))
    assert [p.name for p in images] == ["08_000000.png", "08_000020.png"]
    assert all(is_png(p) for p in [*images, out / "summary.png"])
    md = (out / "report.md").read_text()
    assert "| CD |" in md and "input" in md and "images/08_000000.png" in md and "summary.png" in md
    doc = json.loads((out / "metrics.json").read_text())
    assert set(doc["dataset"]) == {"model", "input"} and len(doc["scans"]) == 3
    # dataset numbers equal an accumulator fed the same pairs; per-scan rows equal evaluate_pair
    acc = M.MetricsAccumulator()
    for c in cases:
        acc.update(c.predictions["model"], c.gt)
    ref = acc.summary()
    for k in M.METRIC_KEYS:
        assert doc["dataset"]["model"][k] == pytest.approx(ref[k], rel=1e-12)
    with open(out / "scans.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 and {r["method"] for r in rows} == {"model", "input"}
    row = next(r for r in rows if r["method"] == "input" and r["index"] == "10")
    m = M.evaluate_pair(cases[1].predictions["input"], cases[1].gt)
    assert float(row["cd"]) == pytest.approx(m["cd"], rel=1e-12)
    assert float(row["iou_0.2"]) == pytest.approx(m["iou_0.2"], rel=1e-12)
    assert json.loads((out / "config.json").read_text())["n_scans"] == 3
    # the model (dense, accurate) beats the sparse input on CD and IoU here, and the table says so
    assert doc["dataset"]["model"]["cd"] < doc["dataset"]["input"]["cd"]
    assert "| IoU 0.5 |" in md


def test_atomic_dir_leaves_nothing_on_error(tmp_path):
    out = tmp_path / "r"
    with pytest.raises(RuntimeError), R.atomic_dir(out) as tmp:
        (tmp / "x").write_text("1")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_pick_image_scans():
    assert R.pick_image_scans(10, 0) == set()
    assert R.pick_image_scans(10, -1) == set(range(10))
    assert R.pick_image_scans(3, 50) == {0, 1, 2}
    assert R.pick_image_scans(101, 5) == {0, 25, 50, 75, 100}


# ----------------------------------------------------------------------------------------------- store wiring


class FakeStore:
    """The store API the evaluate command uses, built from arrays (one sequence, world = scan frame + offset)."""

    def __init__(self, rng: np.random.Generator, n: int = 2):
        self.offset = np.array([100.0, 20.0, 0.0])
        self.gts = [scene(rng, 4000) for _ in range(n)]
        far = scene(rng, 3000) + np.float32([300.0, 0.0, 0.0])  # another street 300 m away: never in a GT
        self.n_far = len(far)
        self.map = np.concatenate([*self.gts, far]) + self.offset.astype(np.float32)
        self.runs = {"tiny": [g[::3] + rng.normal(0, 0.05, (len(g[::3]), 3)).astype(np.float32) for g in self.gts]}

    def run_names(self):
        return list(self.runs)

    def run_config(self, name):
        return {}

    def run_keys(self, name):
        return [("00", i) for i in range(len(self.runs.get(name, [])))]

    def read_run(self, name, seq, i):
        return self.runs[name][i]

    def read_map(self, seq):
        return self.map, np.zeros(len(self.map), np.uint32)

    def pose(self, seq, i):
        p = np.eye(4)
        p[:3, 3] = self.offset
        return p

    def read_raw(self, seq, i):
        xyz = self.gts[i][::5]
        return np.c_[xyz, np.ones(len(xyz), np.float32)], np.zeros(len(xyz), np.uint32)

    def read_samples(self, seq, i):
        return {"scan": self.gts[i][::20]}


def test_store_cases_follow_the_protocol():
    st = FakeStore(np.random.default_rng(5))
    cases = list(R.store_cases(st, "tiny", st.run_keys("tiny"), ["input"]))
    assert [(c.seq, c.index) for c in cases] == [("00", 0), ("00", 1)]
    for i, c in enumerate(cases):
        raw = st.read_raw("00", i)[0][:, :3]
        gt = M.ground_truth_for_scan(st.map, st.pose("00", i), raw)
        np.testing.assert_array_equal(c.gt, gt)
        np.testing.assert_array_equal(c.predictions["model"], M.crop_prediction(st.runs["tiny"][i]))
        assert len(c.predictions["input"]) == 10 * len(M.crop_prediction(st.read_samples("00", i)["scan"]))
    with pytest.raises(ValueError, match="unknown baseline"):
        next(R.store_cases(st, "tiny", st.run_keys("tiny"), ["nonsense"]))


def test_scan_baseline_is_the_whole_range_filtered_raw_scan():
    st = FakeStore(np.random.default_rng(7))
    st.gts[0] = np.concatenate([st.gts[0], np.float32([[1.0, 0.5, 0.0], [60.0, 0.0, 0.0]])])  # < 3.5 m, > 50 m
    cases = list(R.store_cases(st, "tiny", st.run_keys("tiny"), ["scan"]))
    for i, c in enumerate(cases):
        raw = st.read_raw("00", i)[0][:, :3]
        d = np.linalg.norm(raw, axis=1)
        np.testing.assert_array_equal(c.predictions["scan"], raw[(d > 3.5) & (d < 50)])
        assert len(c.predictions["scan"]) > 10 * len(st.read_samples("00", i)["scan"]) / 10
    assert R.resolve_baselines(["input"]) == ["scan", "input"]
    assert R.resolve_baselines(["input", "fused", "scan"]) == ["scan", "fused", "input"]


class IndexedFakeStore(FakeStore):
    """The same store read through a column index: map rows sorted by 5 m x/y columns, ranges near a pose."""

    def __init__(self, rng):
        super().__init__(rng)
        cols = np.floor(self.map[:, :2] / 5.0).astype(np.int64)
        order = np.lexsort((cols[:, 1], cols[:, 0]))
        self.map, self.cols = self.map[order], cols[order]
        self.reads = 0
        self.rows_read = 0

    def read_map(self, seq):
        raise AssertionError("the indexed path must not read the whole map")

    def map_index(self, seq):
        store = self

        class Index:
            def ranges_near(self, center, radius):
                lo = np.floor((np.asarray(center[:2]) - radius) / 5.0)
                hi = np.floor((np.asarray(center[:2]) + radius) / 5.0)
                ok = ((store.cols >= lo) & (store.cols <= hi)).all(axis=1)
                rows = np.flatnonzero(ok)
                return [(int(r), int(r) + 1) for r in rows]  # unmerged ranges are still valid

        return Index()

    def map_rows(self, seq, ranges):
        self.reads += 1
        rows = np.array([s for s, _ in ranges], np.int64)
        self.rows_read += len(rows)
        return self.map[rows], rows


def test_store_cases_with_map_index_equal_full_map():
    full = FakeStore(np.random.default_rng(5))
    idx = IndexedFakeStore(np.random.default_rng(5))
    a = list(R.store_cases(full, "tiny", full.run_keys("tiny")))
    b = list(R.store_cases(idx, "tiny", idx.run_keys("tiny")))
    assert idx.reads == 2 and idx.rows_read == 2 * (len(idx.map) - idx.n_far)  # the far street is never read
    for ca, cb in zip(a, b, strict=True):
        # same GT points (the map order differs between the two fakes)
        np.testing.assert_array_equal(np.unique(ca.gt, axis=0), np.unique(cb.gt, axis=0))


@pytest.mark.slow
def test_store_mode_cli(tmp_path, monkeypatch):
    """The command end to end on the fake store (open_store patched in, whether or not lidpm_data.store exists)."""
    import sys
    import types

    st = FakeStore(np.random.default_rng(6))
    fake_mod = types.ModuleType("lidpm_data.store")
    fake_mod.open_store = lambda path: st
    monkeypatch.setitem(sys.modules, "lidpm_data.store", fake_mod)
    out = tmp_path / "rep"
    res = runner.invoke(app, ["evaluate", str(tmp_path / "store.zarr"), "--run", "tiny", "--baseline", "input",
                              "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    summ = json.loads(res.stdout)
    assert list(summ) == ["model", "scan", "input"] and summ["model"]["n_scans"] == 2  # input brings scan along
    assert is_png(out / "summary.png") and len(list((out / "images").glob("*.png"))) == 2
    res = runner.invoke(app, ["evaluate", str(tmp_path / "store.zarr"), "--run", "nope"])
    assert res.exit_code == 2 and "nope" in res.output
    res = runner.invoke(app, ["evaluate", str(tmp_path / "store.zarr"), "--run", "tiny", "--baseline", "gt"])
    assert res.exit_code == 2


@pytest.mark.slow
def test_store_mode_on_a_built_store(synth_world, tmp_path):
    """End to end on a real store: build from the synthetic world, store a fake run, evaluate it."""
    from lidpm_data.store import open_store
    from pipelines.build import build

    store = tmp_path / "st.zarr"
    build(synth_world, store)
    st = open_store(store, "a")
    keys = st.scan_keys("sample")[:3]
    rng = np.random.default_rng(0)
    for seq, i in keys:
        gt = st.read_samples(seq, i)["gt"]
        st.write_run("noisy", seq, i, gt + rng.normal(0, 0.05, gt.shape).astype(np.float32))
    out = tmp_path / "rep"
    res = runner.invoke(app, ["evaluate", str(store), "--run", "noisy", "--baseline", "input", "--out", str(out),
                              "--images", "1"])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "metrics.json").read_text())
    assert [(s["seq"], s["index"]) for s in doc["scans"]] == [(s, i) for s, i in keys]
    # the report's GT is LiDiff's protocol applied to the stored map, pose and raw scan
    seq, i = keys[0]
    gt = M.ground_truth_for_scan(st.read_map(seq)[0], st.pose(seq, i), st.read_raw(seq, i)[0][:, :3])
    assert doc["scans"][0]["model"]["n_gt"] == len(gt)
    ref = M.evaluate_pair(M.crop_prediction(st.read_run("noisy", seq, i)), gt)
    assert doc["scans"][0]["model"]["cd"] == pytest.approx(ref["cd"], rel=1e-9)
    assert doc["dataset"]["model"]["cd"] < doc["dataset"]["input"]["cd"]
    assert len(list((out / "images").glob("*.png"))) == 1
    # a run with a smaller condition budget (the tiny model's 2K points) is compared with that same input
    st.create_run("small", {"n_cond": 500})
    for seq, i in keys:
        st.write_run("small", seq, i, st.read_samples(seq, i)["gt"][:5000])
    ev = R.evaluate_store(store, "small", ["input"])
    seq, i = keys[0]
    from lidpm_data.geometry import fps_sample

    ref = M.evaluate_pair(M.crop_prediction(np.tile(fps_sample(st.read_input(seq, i), 500), (10, 1))),
                          M.ground_truth_for_scan(st.read_map(seq)[0], st.pose(seq, i), st.read_raw(seq, i)[0][:, :3]))
    assert ev.records[0].results["input"].row()["cd"] == pytest.approx(ref["cd"], rel=1e-9)


def test_scan_picture_is_a_grid_of_large_panels_with_colour_bar_and_legend(tmp_path):
    """One figure per scan: the GT beside a key (scores table, colour bar, error legend), then one row per
    method with its prediction beside its error map; every panel at least 500 px a side, text at least 10 pt."""
    rng = np.random.default_rng(5)
    case = fake_cases(rng, 1)[0]
    case.predictions["scan"] = case.gt[::3]
    gt = M.PreparedCloud(case.gt, "gt")
    results = {m: M.MetricsAccumulator().update(p, gt) for m, p in case.predictions.items()}
    with R._readable():
        fig = R.scan_figure(case, results)
        fig.canvas.draw()
    panels = [ax for ax in fig.axes if ax.get_title()]
    titles = [ax.get_title() for ax in panels]
    assert len(panels) == 2 * (1 + len(results))  # GT + key, then prediction + error per method
    assert titles[0].startswith("ground truth") and titles[1] == "this scan"
    for m in results:
        assert f"{m}: prediction ({len(case.predictions[m]):,} points)" in titles
        assert any(t.startswith(f"{m}: error") for t in titles)
    for ax in panels:
        box = ax.get_window_extent()
        assert box.width >= 500 and box.height >= 500, (ax.get_title(), box.width, box.height)
    key = panels[1]
    assert [t.get_text() for t in key.get_legend().get_texts()] == list(R.ERROR_COLOURS)
    every = [a for ax in fig.axes for a in (ax, *ax.child_axes)]
    bars = [ax for ax in every if "voxels per column" in ax.get_xlabel()]
    assert len(bars) == 1  # the colour bar of the count images, inside the key
    texts = [t for ax in every for t in [*ax.texts, ax.title, ax.xaxis.label] if t.get_text()]
    assert min(t.get_fontsize() for t in texts) >= 10
    path = R.draw_scan(case, results, tmp_path / "s.png")
    from PIL import Image

    w, h = Image.open(path).size
    assert w >= 1000 and h >= 500 * (1 + len(results))


def test_summary_picture_fonts_readable_at_100_percent(tmp_path):
    cases = fake_cases(np.random.default_rng(6), 3)
    ev = R.run_evaluation(cases, [R.MODEL, "input"])
    with R._readable():
        fig = R.summary_figure(ev)
        fig.canvas.draw()
    assert tuple(fig.get_size_inches() * fig.dpi) == (1600, 1100)
    texts = [t for ax in fig.axes for t in [ax.title, ax.xaxis.label, ax.yaxis.label, *ax.get_xticklabels(),
                                             *ax.texts] if t.get_text()]
    assert min(t.get_fontsize() for t in texts) >= 9  # the values written on the bars; the rest 11 pt and more
    assert min(t.get_fontsize() for t in texts if t not in [x for ax in fig.axes for x in ax.texts]) >= 11
    legend = fig.legends[0]
    assert [t.get_text() for t in legend.get_texts()] == [R.MODEL, "input"]
    labels = [t.get_text() for ax in fig.axes for t in ax.texts]  # every bar carries its value
    assert len(labels) == 2 * (6 + 3)
    R.draw_summary(ev, tmp_path / "summary.png")
    assert is_png(tmp_path / "summary.png")
