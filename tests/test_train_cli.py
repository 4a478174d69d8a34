"""``lidpm-data train`` and ``model-summary`` through the CLI on a small built store."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from pipelines.cli import app

N_COND = 100


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def store(training_store) -> Path:
    """The session's training store (synth_world, 100 scan / 1000 GT / 100 disc points; training only reads it)."""
    return training_store


def run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_model_summary_ends_with_parameter_count():
    res = run("model-summary", "--preset", "paper", "--depth", "1")
    assert res.exit_code == 0, res.output
    assert res.output.strip().splitlines()[-1] == "parameters: 32672467"
    assert "partial_enc" in res.output and "model" in res.output
    bad = run("model-summary", "--preset", "huge")
    assert bad.exit_code == 2 and "huge" in bad.output


def test_train_resume_rerun_and_bad_checkpoints(store, tmp_path):
    out = tmp_path / "run"
    common = ["--n-points", 1000, "--n-cond", N_COND]
    res = run("train", store, "--out", out, "--max-steps", 2, *common, "--rerun", tmp_path / "t.rrd",
              "--preview-every", 1)
    assert res.exit_code == 0, res.output
    assert "trained to step 2" in res.output
    ck = out / "checkpoints" / "last.pt"
    assert torch.load(ck, weights_only=True)["step"] == 2
    assert (out / "config.yaml").is_file() and (tmp_path / "t.rrd").stat().st_size > 0

    res = run("train", store, "--out", out, "--max-steps", 3, "--resume")
    assert res.exit_code == 0, res.output
    assert torch.load(ck, weights_only=True)["step"] == 3

    res = run("train", store, "--out", out, "--max-steps", 4, "--resume", "--preset", "paper")
    assert res.exit_code == 2 and "preset 'tiny', not 'paper'" in res.output

    blob = ck.read_bytes()
    ck.write_bytes(blob[: len(blob) // 3])
    res = run("train", store, "--out", out, "--max-steps", 4, "--resume")
    assert res.exit_code == 2 and "truncated" in res.output and "Traceback" not in res.output


def test_train_bad_input(tmp_path):
    res = run("train", tmp_path / "nope.zarr", "--out", tmp_path / "r", "--max-steps", 1)
    assert res.exit_code == 2
    res = run("train", tmp_path / "nope.zarr", "--out", tmp_path / "r", "--max-steps", 1, "--epochs", 1)
    assert res.exit_code == 2 and "not both" in res.output


def test_train_fine_tunes_the_bundled_model_on_small_t(store, tmp_path):
    import yaml

    out = tmp_path / "ft"
    res = run("train", store, "--out", out, "--max-steps", 1, "--n-points", 1000, "--n-cond", N_COND,
              "--init", "bundled", "--t-max", 300)
    assert res.exit_code == 0, res.output
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["t_max"] == 300 and cfg["init_from"].endswith("tiny_synthetic.pt")
    assert torch.load(out / "checkpoints" / "last.pt", weights_only=True)["step"] == 1
    res = run("train", store, "--out", tmp_path / "x", "--max-steps", 1, "--init", tmp_path / "missing.pt")
    assert res.exit_code == 2 and "missing.pt" in res.output and "no such checkpoint" in res.output
    res = run("train", store, "--out", out, "--max-steps", 2, "--init", "bundled", "--resume")
    assert res.exit_code == 2 and "not both" in res.output


def test_train_on_several_stores_with_a_scan_selection(store, tmp_path):
    """Two stores train together; --scans selects per store, data.yaml records exactly the scans trained on, and
    the samples the loop reads are the selected scans' own."""
    import numpy as np
    import yaml

    from lidpm_data.store import open_store
    from pipelines.train import training_samples

    out = tmp_path / "two"
    res = run("train", store, store, "--scans", "all", "--scans", "0-2,5", "--out", out, "--max-steps", 2,
              "--n-points", 1000, "--n-cond", N_COND, "--init", "bundled", "--t-max", 300, "--lr", 3e-4,
              "--threads", 1, "--keep-checkpoints", "--checkpoint-every", 1)
    assert res.exit_code == 0, res.output
    data = yaml.safe_load((out / "data.yaml").read_text())
    assert data["samples"] == 8 + 4
    assert [s["samples"] for s in data["stores"]] == [8, 4]
    assert data["stores"][0]["scans"] == {"00": "0-7"} and data["stores"][1]["scans"] == {"00": "0-2,5"}
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["last.pt", "step_0000001.pt",
                                                                         "step_0000002.pt"]

    joined = training_samples([store, store], scans=[None, {6, 7, 1}])
    assert len(joined) == 11
    held_out = {k for _, k in joined.parts[1].keys}
    assert held_out == {1, 6, 7}
    st = open_store(store)
    scan, gt = joined[10]  # the last sample: the second store's scan 7
    assert np.array_equal(scan, st.read_samples("00", 7)["scan"]) and np.array_equal(gt, st.read_samples("00", 7)["gt"])
    with pytest.raises(IndexError):
        joined[11]

    res = run("train", store, store, "--scans", "0", "--scans", "1", "--scans", "2", "--out", tmp_path / "x",
              "--max-steps", 1)
    assert res.exit_code == 2 and "once per store" in res.output
    res = run("train", store, "--scans", "40-45", "--out", tmp_path / "x", "--max-steps", 1)
    assert res.exit_code == 2 and "40" in res.output and "Traceback" not in res.output
    res = run("train", store, "--scans", "3-x", "--out", tmp_path / "x", "--max-steps", 1)
    assert res.exit_code == 2 and "--scans" in res.output
