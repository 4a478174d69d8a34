"""The demo end to end with the bundled checkpoint (slow: a real completion on CPU)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_demo_end_to_end(tmp_path):
    from typer.testing import CliRunner

    from pipelines.cli import app

    out = tmp_path / "demo"
    res = CliRunner().invoke(app, ["demo", "--out", str(out), "--scans", "4", "--complete", "1"],
                             env={"COLUMNS": "240"})  # the four-method comparison table on one line per row
    assert res.exit_code == 0, res.output
    for rel in ("synth/sequences/00/velodyne/000003.bin", "store.zarr/zarr.json", "report/report.md",
                "report/metrics.json", "report/summary.png", "demo.rrd", "demo.json",
                "resampled_hdl32e/sequences/00/velodyne"):
        assert (out / rel).exists(), rel
    metrics = json.loads((out / "report" / "metrics.json").read_text())
    assert list(metrics["dataset"]) == ["model", "scan", "fused", "input"]
    assert metrics["dataset"]["model"]["n_scans"] == 1
    assert "model - scan" in res.output  # the comparison table against the raw scan
    from rerun.chunk import RrdReader

    paths = {c.entity_path for c in RrdReader(str(out / "demo.rrd")).stream().to_chunks()}
    assert {"/world/ego/lidar/raw", "/world/map/00", "/world/ego/lidar/completion/completed",
            "/world/ego/lidar/completion/diffusion", "/world/ego/lidar/completion/resampled/hdl32e",
            "/world/ego/lidar/completion/fused/added"} <= paths
    # compact: the fused scene's observed part is the raw scan, logged once; the GT crop is part of the map
    assert not {"/world/ego/lidar/completion/fused/observed", "/world/ego/lidar/gt"} & paths
    rerun_cli = Path(sys.executable).with_name("rerun")
    if rerun_cli.is_file():
        res_v = subprocess.run([str(rerun_cli), "rrd", "verify", str(out / "demo.rrd")], capture_output=True,
                               text=True, timeout=120, env={"RERUN_ANALYTICS": "0", "PATH": str(rerun_cli.parent)})
        assert res_v.returncode == 0 and "verified without error" in res_v.stdout + res_v.stderr
    # one completed scan of the 4: its build, map and completion in a few MB (the 12-scan demo: ~15 MB)
    assert (out / "demo.rrd").stat().st_size < 8e6
    # a second run into the same folder starts clean; a foreign non-empty folder is refused
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("x")
    res = CliRunner().invoke(app, ["demo", "--out", str(tmp_path / "other"), "--scans", "2", "--complete", "1"])
    assert res.exit_code == 2 and "not an earlier demo folder" in res.output
