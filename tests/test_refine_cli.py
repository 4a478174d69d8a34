"""``train --task refine`` and ``model-summary --preset refine-*`` through the CLI on a small built store."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from pipelines.cli import app

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def store(training_store) -> Path:
    """The session's training store (synth_world, 100 scan / 1000 GT / 100 disc points; training only reads it)."""
    return training_store


def run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_model_summary_of_the_refinement_network():
    res = run("model-summary", "--preset", "refine-paper", "--depth", "1")
    assert res.exit_code == 0, res.output
    assert res.output.strip().splitlines()[-1] == "parameters: 21722926"
    assert "model_refine" in res.output
    res = run("model-summary", "--preset", "refine-tiny", "--depth", "1")
    assert res.exit_code == 0 and res.output.strip().splitlines()[-1] == "parameters: 1361206"


def test_train_refine_resume_rerun_and_errors(store, tmp_path):
    out = tmp_path / "ref"
    res = run("train", store, "--out", out, "--task", "refine", "--max-steps", 2, "--n-points", 500,
              "--rerun", tmp_path / "r.rrd", "--preview-every", 1)
    assert res.exit_code == 0, res.output
    assert "trained to step 2" in res.output and "refine-tiny" in res.output
    ck = out / "checkpoints" / "last.pt"
    raw = torch.load(ck, weights_only=True)
    assert raw["step"] == 2 and raw["task"] == "refine" and raw["config"]["n_points"] == 500
    assert (tmp_path / "r.rrd").stat().st_size > 0
    res = run("train", store, "--out", out, "--task", "refine", "--max-steps", 3, "--resume")
    assert res.exit_code == 0, res.output
    assert torch.load(ck, weights_only=True)["step"] == 3
    # a refinement checkpoint is not a diffusion one, and diffusion-only options are refused
    res = run("train", store, "--out", out, "--max-steps", 4, "--resume")
    assert res.exit_code == 2 and "refinement checkpoint" in res.output
    res = run("train", store, "--out", tmp_path / "x", "--task", "refine", "--t-max", 300)
    assert res.exit_code == 2 and "--t-max" in res.output
    res = run("train", store, "--out", tmp_path / "x", "--task", "denoise")
    assert res.exit_code == 2 and "denoise" in res.output


def test_train_refine_fine_tunes_the_bundled_refinement_model(store, tmp_path):
    import yaml

    out = tmp_path / "ft"
    res = run("train", store, "--out", out, "--task", "refine", "--max-steps", 1, "--n-points", 500,
              "--init", "bundled")
    assert res.exit_code == 0, res.output
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["kind"] == "lidpm-train-refine" and cfg["init_from"].endswith("refine_tiny_synthetic.pt")
    assert torch.load(out / "checkpoints" / "last.pt", weights_only=True)["step"] == 1
