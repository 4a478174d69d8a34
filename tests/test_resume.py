"""Resume: `complete STORE --run` skips the scans the run finished (same settings; --force recomputes), a
killed run loses only unfinished scans, `resample` into a store keeps a set's finished scans, and a run's
scan records are one object per sequence (`info` reads no per-scan object)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import pipelines.complete as complete_mod
import pipelines.resampling as resampling_mod
from lidpm_data.store import Store, open_store
from pipelines.complete import CompleteConfig, run_completion

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def checkpoint(tiny_diffusion) -> str:
    """The session's 1-step tiny diffusion model."""
    return tiny_diffusion


@pytest.fixture
def store(completion_store, tmp_path) -> Path:
    """A copy of the session's completion store for each test (they write runs)."""
    path = tmp_path / "st.zarr"
    shutil.copytree(completion_store, path)
    return path


@pytest.fixture
def counted(monkeypatch) -> list[tuple[str, int]]:
    """Every scan handed to the network (``complete_batch``), in order."""
    seen: list[tuple[str, int]] = []
    real = complete_mod.complete_batch

    def counting(scans, *args, **kw):
        seen.extend(s.key for s in scans)
        return real(scans, *args, **kw)

    monkeypatch.setattr(complete_mod, "complete_batch", counting)
    return seen


def _cli(*args):
    from pipelines.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


KILL = """
import os, sys
from lidpm_data.store import Store
from pipelines.complete import CompleteConfig, run_completion
real = Store.write_fused
def write_fused(self, name, seq, i, *a, **kw):
    if i == 1:  # scan 0 finished, scan 1's completion written, its fused scene not yet
        os._exit(9)
    return real(self, name, seq, i, *a, **kw)
Store.write_fused = write_fused
run_completion(sys.argv[1], CompleteConfig(checkpoint=sys.argv[2], steps=2), run_name="k", scans={0, 1, 2},
               scheduler="synchronous")
"""


@pytest.mark.slow
def test_killed_run_resumes_without_recomputing_finished_scans(store, checkpoint, counted, tmp_path):  # noqa: F811
    env = {**os.environ, "LIDPM_RECORD_FLUSH_SECONDS": "0", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", KILL, str(store), checkpoint], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 9, proc.stderr
    st = open_store(store)
    assert st.run_keys("k") == [("00", 0), ("00", 1)]  # scan 1's completion is whole ...
    assert st.fused_keys("k") == [("00", 0)]  # ... but its fused scene is missing: not finished
    first = st.read_run("k", "00", 0)
    chunk = store / "runs/k/00/000000/c/0/0"
    stamp = chunk.stat().st_mtime_ns
    res = run_completion(store, CompleteConfig(checkpoint=checkpoint, steps=2), run_name="k", scans={0, 1, 2, 3},
                         scheduler="synchronous", resample=["32beam"], out=tmp_path / "o")
    assert counted == [("00", 1), ("00", 2), ("00", 3)]  # scan 0 never reaches the network again
    assert res.skipped == [("00", 0)] and len(res.completions) == 3
    st = open_store(store)
    assert st.run_keys("k") == st.fused_keys("k") == st.scene_keys("k") == [("00", i) for i in range(4)]
    np.testing.assert_array_equal(st.read_run("k", "00", 0), first)
    assert chunk.stat().st_mtime_ns == stamp
    # --resample after a resumed run resimulates every scan of the run, the skipped one too
    velodyne = tmp_path / "o" / "resampled_hdl32e" / "sequences" / "00" / "velodyne"
    assert sorted(p.name for p in velodyne.iterdir()) == [f"{i:06d}.bin" for i in range(4)]
    # a rerun of the same selection has nothing to compute
    again = run_completion(store, CompleteConfig(checkpoint=checkpoint, steps=2, batch_size=2), run_name="k",
                           scans={0, 1, 2, 3})
    assert len(counted) == 3 and len(again.skipped) == 4 and again.completions == []


def test_changed_settings_refused_in_one_line_and_force_recomputes(store, checkpoint, counted):  # noqa: F811
    run_completion(store, CompleteConfig(checkpoint=checkpoint, steps=2), run_name="c", scans={0, 1},
                   scheduler="synchronous")
    before = open_store(store).read_run("c", "00", 0)
    assert len(counted) == 2
    same = _cli("complete", store, "--checkpoint", checkpoint, "--run", "c", "--scans", "0-2", "--steps", "2")
    assert same.exit_code == 0, same.output
    assert "completed 1 scan(s), skipped 2 the run had finished" in same.output
    assert counted[2:] == [("00", 2)]
    other = _cli("complete", store, "--checkpoint", checkpoint, "--run", "c", "--scans", "0", "--steps", "3",
                 "--guidance", "2")
    assert other.exit_code == 2 and len(other.output.strip().splitlines()) == 1, other.output
    line = " ".join(other.output.split())
    assert "run 'c' was made with other settings (guidance, steps)" in line and "--force" in line
    assert "another --run" in line and len(counted) == 3  # refused before any network call
    forced = _cli("complete", store, "--checkpoint", checkpoint, "--run", "c", "--scans", "0", "--steps", "3",
                  "--force")
    assert forced.exit_code == 0 and "completed 1 scan(s)," in forced.output, forced.output
    assert counted[3:] == [("00", 0)]
    st = open_store(store)
    assert st.run_config("c")["steps"] == 3 and st.run_keys("c") == [("00", 0), ("00", 1), ("00", 2)]
    assert not np.array_equal(st.read_run("c", "00", 0), before)  # recomputed with 3 steps
    # the checkpoint is compared by content, not by where its file lies
    moved = Path(store).parent / "moved.pt"
    shutil.copy(checkpoint, moved)
    res = _cli("complete", store, "--checkpoint", moved, "--run", "c", "--scans", "0", "--steps", "3")
    assert res.exit_code == 0 and "skipped 1" in res.output and len(counted) == 4, res.output


def test_resample_into_the_store_resumes_an_interrupted_set(store, monkeypatch):
    calls: list[int] = []
    real_task = resampling_mod._resample_task

    def task(args):
        calls.append(args[1])
        return real_task(args)

    monkeypatch.setattr(resampling_mod, "_resample_task", task)
    real_write = Store.write_resampled

    def interrupted(self, name, seq, i, *a, **kw):
        if i == 2:
            raise KeyboardInterrupt
        return real_write(self, name, seq, i, *a, **kw)

    monkeypatch.setattr(Store, "write_resampled", interrupted)
    from lidpm_data.sensors import get_sensor
    from lidpm_data.sensors.resample import ResampleConfig

    with pytest.raises(KeyboardInterrupt):  # the command's own settings, as the CLI passes them
        resampling_mod.resample_to_store(store, resampling_mod.plan_inputs(store, stage="raw"), "h32",
                                         get_sensor("32beam"), ResampleConfig(), "raw")
    monkeypatch.setattr(Store, "write_resampled", real_write)
    assert open_store(store).resampled_keys("h32") == [("00", 0), ("00", 1)]  # what finished is kept
    files = {p: p.stat().st_mtime_ns for p in (store / "resampled/h32/00").glob("00000[01]/**/*") if p.is_file()}
    n_scans = len(open_store(store).scan_keys("raw"))
    del calls[:]
    res = _cli("resample", store, "--stage", "raw", "--sensor", "32beam", "--name", "h32")
    assert res.exit_code == 0 and "2 kept from an earlier run" in res.output, res.output
    assert calls == list(range(2, n_scans))  # only the unfinished scans are resimulated
    assert {p: p.stat().st_mtime_ns for p in files} == files
    st = open_store(store)
    assert st.resampled_keys("h32") == [("00", i) for i in range(n_scans)]
    assert re.search(rf"\b00\b.*\b{n_scans}\b", res.output)  # the table counts the kept scans too


def test_run_records_are_one_object_per_sequence_and_info_reads_no_scan(store, checkpoint, monkeypatch):  # noqa: F811
    run_completion(store, CompleteConfig(checkpoint=checkpoint, steps=2), run_name="probe", scans={0, 1, 2},
                   scheduler="synchronous")
    records = json.loads((store / "runs/probe/00/zarr.json").read_text())["attributes"]["scans"]
    assert sorted(records) == ["000000", "000001", "000002"]
    assert set(records["000001"]) == {"run", "fused", "scene"}
    from lidpm_data.storage import Location

    read: list[str] = []
    for meth in ("read_bytes", "read_many", "listdir", "isfile", "exists"):
        real = getattr(Location, meth)

        def spy(self, rel="", *a, _real=real, **kw):
            read.extend(rel if isinstance(rel, list) else [rel])
            return _real(self, rel, *a, **kw)

        monkeypatch.setattr(Location, meth, spy)
    res = _cli("info", store)
    assert res.exit_code == 0 and re.search(r"probe.*\b3\b", res.output), res.output
    per_scan = [r for r in read if re.match(r"(runs|fused|scenes)/probe/00/\d{6}", r)]
    assert per_scan == [] and sum(r.startswith(("runs", "fused", "scenes")) for r in read) <= 8, read


def test_config_differences_leave_out_what_cannot_change_a_result():
    from pipelines.complete import config_differences

    old = {"checkpoint": "/a.pt", "steps": 20, "fusion": {"near": 0.1}, "device": "cpu", "batch_size": 1,
           "lidpm_version": "0.1", "input": "/old/place.zarr", "mount_offset": None, "source": "scene"}
    now = {**old, "device": "cuda", "batch_size": 8, "lidpm_version": "0.2", "input": "/new/place.zarr",
           "mount_offset": (1.0, 0.0, 0.0), "source": "completion", "models": {"checkpoint": "d1", "refine": None}}
    assert config_differences(old, now) == []  # a run stored before the digests: compared by the paths
    assert config_differences(old, {**now, "checkpoint": "/b.pt"}) == ["checkpoint"]
    digested = {**old, "models": {"checkpoint": "d1", "refine": None}}
    assert config_differences(digested, {**now, "checkpoint": "/b.pt"}) == []  # same file, elsewhere
    assert config_differences(digested, {**now, "models": {"checkpoint": "d2", "refine": None}}) == [
        "models.checkpoint"]
    assert config_differences(digested, {**now, "steps": 5, "fusion": {"near": 0.2}}) == ["fusion.near", "steps"]
