"""``benchmarks/bench_gpu.py --device cpu --quick`` runs every section end to end and writes its JSON."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.slow
def test_bench_gpu_quick_on_cpu_runs_every_section(tmp_path):
    sys.path.insert(0, str(BENCH))
    try:
        import bench_gpu
    finally:
        sys.path.remove(str(BENCH))
    out = tmp_path / "bench.json"
    res = bench_gpu.main(["--device", "cpu", "--quick", "--threads", "1", "--json", str(out)])
    assert json.loads(out.read_text())["seconds"] == pytest.approx(res["seconds"])
    for name in bench_gpu.SECTIONS:
        assert "error" not in res[name], (name, res[name])
    assert res["info"]["device"] == "cpu" and res["info"]["name"]
    tests = res["tests"]  # no CUDA here: every CUDA test is collected and skipped, none fails
    assert tests["exit"] == 0 and tests["counts"].get("skipped", 0) >= 8 and "failed" not in tests["counts"]
    layers = res["layers"]["rows"]
    assert [r["stride"] for r in layers if r["layer"].startswith("subm")] == [1, 1, 2, 2, 4, 4, 8, 8, 16]
    assert sum(r["layer"].startswith("down") for r in layers) == 4 == sum(r["layer"].startswith("up") for r in layers)
    for r in layers:
        assert r["seconds"] > 0 and r["gflops"] > 0 and r["pairs"] >= r["voxels"] > 0
    assert res["step"]["points"] == 3000 and res["step"]["guided_step_s"] > 0
    c = res["complete"]
    assert c["steps"] == 2 and c["diffusion_points"] > 0
    assert c["diffusion_points"] < c["output_points"] <= 6 * c["diffusion_points"]  # refined 6x, post-processed
    assert c["scan_s"] >= c["diffusion_s"] + c["refine_s"]
    assert [r["batch"] for r in res["throughput"]["rows"]] == [1, 2]
    assert all(r["scans_per_s"] > 0 for r in res["throughput"]["rows"])
