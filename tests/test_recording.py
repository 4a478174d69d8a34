"""Rerun recordings: what the compact default keeps (decimated diffusion snapshots, positions on a grid, each
cloud once) against the full recording (``--rerun-steps all``), read back with rerun's own reader and checked
with ``rerun rrd verify``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _buildtools import SMALL, tiny_world

from lidpm_data.errors import DataError
from lidpm_data.store import open_store
from lidpm_data.store.build_config import BuildConfig
from pipelines import recording as R
from pipelines.build import build
from pipelines.complete import Completion, ScanInput

BASE = "/world/ego/lidar/completion"


def test_detail_parse_and_snapshots():
    assert R.Detail.parse(None) == R.Detail.parse("decimated") == R.COMPACT
    assert R.Detail.parse("all") == R.FULL and R.FULL.full
    assert R.Detail.parse("3") == R.Detail(every=3)
    for bad in ("none", "0", "-2", "2.5"):
        with pytest.raises(DataError, match="--rerun-steps"):
            R.Detail.parse(bad)
    assert R.COMPACT.snapshots(20) == {0, 4, 8, 12, 16, 19}  # DPM-Solver's 20 steps: every 4th and the last
    assert R.FULL.snapshots(20) == set(range(20))
    assert R.COMPACT.snapshots(5) == {0, 4} and R.COMPACT.snapshots(1) == {0} and R.COMPACT.snapshots(0) == set()
    ddpm = R.FULL.snapshots(300)  # DDPM's 300 steps: 20 evenly spaced, the compact recording every 4th of them
    assert len(ddpm) == 20 and min(ddpm) == 0 and max(ddpm) == 299
    assert R.COMPACT.snapshots(300) == set(sorted(ddpm)[::4]) | {299}


def test_positions_on_the_grid_within_half_a_step():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-80, 80, (10000, 4)).astype(np.float32)
    q = R.COMPACT.positions(pts)
    assert q.shape == (10000, 3) and q.dtype == np.float32
    assert np.abs(q - pts[:, :3]).max() <= R.POSITION_STEP / 2 + 1e-5
    np.testing.assert_array_equal(np.round(q / R.POSITION_STEP) * R.POSITION_STEP, q)  # on the grid
    np.testing.assert_array_equal(R.FULL.positions(pts), pts[:, :3])  # the full recording is exact


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    base = tmp_path_factory.mktemp("rec")
    root = tiny_world(base / "data", n_scans=3, n_points=3000)
    out = base / "s.zarr"
    build(root, out, config=BuildConfig(**SMALL))
    return open_store(out)


def _completion(st, i: int, rng, n_steps: int = 20) -> tuple[ScanInput, Completion]:
    """A completion of scan ``i`` with a snapshot of every step (clouds near the raw scan: the recording only
    draws them)."""
    raw = st.read_raw("00", i)[0][:, :3]
    cond = raw[rng.choice(len(raw), 200, replace=False)]
    start = np.tile(cond, (10, 1))
    steps = [start + rng.normal(0, 0.1 * (n_steps - k) / n_steps, start.shape).astype(np.float32)
             for k in range(n_steps)]
    pts = start + rng.normal(0, 0.05, start.shape).astype(np.float32)
    c = Completion(("00", i), f"00/{i:06d}", pts, len(pts), 1.0, 1.0, steps, [300 - 15 * k for k in range(n_steps)])
    return ScanInput(("00", i), c.name, cond, start, 0), c


def _kept(c: Completion, d: R.Detail) -> Completion:
    """``c`` with the snapshots complete_batch keeps for a recording of detail ``d``."""
    keep = sorted(d.snapshots(len(c.steps)))
    return Completion(c.key, c.name, c.points, c.raw_points, 1.0, 1.0, [c.steps[k] for k in keep],
                      [c.step_ts[k] for k in keep])


def _fused(st, c: Completion, added: int) -> tuple[np.ndarray, np.ndarray]:
    """A fused scene of ``c``: the whole raw scan (observed) and ``added`` completed points."""
    raw = st.read_raw(*c.key)[0][:, :3]
    return np.concatenate([raw, c.points[:added]]), np.r_[np.ones(len(raw), bool), np.zeros(added, bool)]


def _read(path: Path) -> tuple[dict[str, int], dict[str, list[np.ndarray]]]:
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    clouds: dict[str, list[np.ndarray]] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        p = str(chunk.entity_path)
        rows[p] = rows.get(p, 0) + chunk.num_rows
        batch = chunk.to_record_batch()
        if "Points3D:positions" in batch.schema.names:
            col = batch.column("Points3D:positions")
            clouds.setdefault(p, []).extend(
                col[r].values.flatten().to_numpy().reshape(-1, 3) for r in range(chunk.num_rows))
    return rows, clouds


def _verify(path: Path) -> None:
    """``rerun rrd verify`` accepts the file (the CLI shipped with rerun-sdk)."""
    exe = Path(sys.executable).with_name("rerun")
    if not exe.is_file():
        pytest.skip("no rerun CLI beside this interpreter")
    res = subprocess.run([str(exe), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120,
                         env={"RERUN_ANALYTICS": "0", "PATH": str(exe.parent)})
    assert res.returncode == 0, res.stdout + res.stderr
    assert "verified without error" in res.stdout + res.stderr


@pytest.mark.parametrize("detail", ["compact", "full"])
def test_build_and_completion_in_one_recording(store, tmp_path, detail):
    """The demo's layout: the build of the completed scans, then their completions, in one recording. The
    compact one keeps every 4th diffusion snapshot and the last, the raw scan once (the fused scene's observed
    part is not logged again), no ground-truth crop (it is part of the static map), positions on the grid."""
    rng = np.random.default_rng(1)
    made = [_completion(store, i, rng) for i in (0, 2)]
    d = R.COMPACT if detail == "compact" else R.FULL
    path = tmp_path / f"{detail}.rrd"
    comps = [_kept(c, d) for _, c in made]
    fused = {c.key: _fused(store, c, 50) for c in comps}
    scenes = {}  # the scan, 40 map points and the completion, as pipelines.scenes builds them
    for c in comps:
        raw = store.read_raw(*c.key)[0][:, :3]
        xyz = np.concatenate([raw, store.read_map(c.key[0])[0][:40], c.points]).astype(np.float32)
        scenes[c.key] = (xyz, np.repeat(np.array([0, 1, 2], np.uint8), [len(raw), 40, len(c.points)]))
    with R.Recording(path, d) as rec:
        build_counts = R.record_build(store, rec, [c.key for c in comps])
        counts = R.record_completion(rec, [s for s, _ in made], comps, store, fused=fused, scenes=scenes)
    _verify(path)
    rows, clouds = _read(path)
    assert rows[f"{BASE}/completed"] == 2 and rows[f"{BASE}/condition"] == 2 and rows[f"{BASE}/start"] == 2
    assert rows[f"{BASE}/fused/added"] == 2 and rows["/world/ego/lidar/raw"] == 2
    assert rows[f"{BASE}/scene/completed"] == 2
    for got, c in zip(clouds[f"{BASE}/scene/completed"], comps, strict=True):
        np.testing.assert_array_equal(got, d.positions(scenes[c.key][0][scenes[c.key][1] == 2]))
    # compact: the scan's part is the raw scan on the same tick, the map part a piece of the static map
    assert (f"{BASE}/scene/observed" in rows) == (detail == "full")
    assert (f"{BASE}/scene/map" in rows) == (detail == "full")
    if detail == "full":
        for got, c in zip(clouds[f"{BASE}/scene/map"], comps, strict=True):
            np.testing.assert_array_equal(got, scenes[c.key][0][scenes[c.key][1] == 1])
    if detail == "compact":
        assert rows[f"{BASE}/diffusion"] == 2 * 6  # steps 0, 4, 8, 12, 16 and 19 of 20
        assert f"{BASE}/fused/observed" not in rows  # the raw scan is on the same tick already
        assert "/world/ego/lidar/gt" not in rows and "/world/ego/lidar/input" not in rows
        assert "/world/ego/lidar/sample/gt" not in rows
        assert build_counts["gt"] == 0 and counts["fused_observed"] == 0
    else:
        assert rows[f"{BASE}/diffusion"] == 2 * 20
        assert rows[f"{BASE}/fused/observed"] == 2 and rows["/world/ego/lidar/gt"] == 2
        assert rows["/world/ego/lidar/input"] == 2 and rows["/world/ego/lidar/sample/gt"] == 2
    for got, c in zip(clouds[f"{BASE}/completed"], comps, strict=True):  # the clouds, as the detail logs them
        np.testing.assert_array_equal(got, d.positions(c.points))
        assert np.abs(got - c.points).max() <= (R.POSITION_STEP / 2 + 1e-5 if detail == "compact" else 0)
    np.testing.assert_array_equal(clouds["/world/map/00"][0], d.positions(store.read_map("00")[0]))


def test_compact_is_smaller_and_a_file_input_keeps_its_observed_part(store, tmp_path):
    """Without the raw scan in the recording (``complete FILES --rerun``) the fused scene's observed part is
    logged; the compact recording of the same completions is much smaller than the full one."""
    rng = np.random.default_rng(2)
    made = [_completion(store, i, rng) for i in range(3)]
    sizes = {}
    for name, d in (("compact", R.COMPACT), ("full", R.FULL)):
        comps = [_kept(c, d) for _, c in made]
        fused = {c.key: _fused(store, c, len(c.points)) for c in comps}
        path = tmp_path / f"{name}.rrd"
        if name == "compact":  # a plain path: the compact default
            R.record_completion(path, [s for s, _ in made], comps, fused=fused)
        else:
            with R.Recording(path, d) as rec:
                R.record_completion(rec, [s for s, _ in made], comps, fused=fused)
        rows, _ = _read(path)
        assert rows[f"{BASE}/fused/observed"] == 3 and rows[f"{BASE}/fused/added"] == 3
        assert rows[f"{BASE}/diffusion"] == 3 * len(d.snapshots(20))
        sizes[name] = path.stat().st_size
    assert sizes["compact"] < 0.5 * sizes["full"], sizes
