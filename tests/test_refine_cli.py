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


def test_train_refine_on_a_runs_stored_completions(store, tmp_path):
    """--input-run RUN: the refiner's input is the run's completion of each training scan; a missing run, a run
    without every training scan, or the option on another task is refused in one line (exit 2)."""
    import numpy as np
    import yaml
    from _buildtools import copy_store

    from lidpm_data.store import open_store

    st_path = copy_store(store, tmp_path / "copy")
    st = open_store(st_path, mode="a")
    keys = st.scan_keys(stage="sample")
    for k in keys:
        gt = st.read_samples(*k)["gt"]
        st.write_run("diff", *k, gt[:300] + np.float32(0.05))
        st.write_run("diff2", *k, gt[:300])
    st.write_run("part", *keys[0], st.read_samples(*keys[0])["gt"][:300])
    out = tmp_path / "rd"
    res = run("train", st_path, "--out", out, "--task", "refine", "--input-run", "diff", "--max-steps", 2,
              "--n-points", 500)
    assert res.exit_code == 0, res.output
    assert yaml.safe_load((out / "config.yaml").read_text())["input_run"] == "diff"
    assert torch.load(out / "checkpoints" / "last.pt", weights_only=True)["step"] == 2
    # a resumed run trains on its own run's completions; another run given explicitly is refused
    res = run("train", st_path, "--out", out, "--task", "refine", "--max-steps", 3, "--resume")
    assert res.exit_code == 0, res.output
    assert torch.load(out / "checkpoints" / "last.pt", weights_only=True)["step"] == 3
    res = run("train", st_path, "--out", out, "--task", "refine", "--max-steps", 4, "--resume", "--input-run", "diff2")
    assert res.exit_code == 2 and "trained on the completions of run 'diff', not 'diff2'" in res.output
    res = run("train", st_path, "--out", tmp_path / "x", "--task", "refine", "--input-run", "nope")
    assert res.exit_code == 2 and "no run named 'nope'" in res.output
    res = run("train", st_path, "--out", tmp_path / "x", "--task", "refine", "--input-run", "part")
    assert res.exit_code == 2
    assert f"has no completion of {len(keys) - 1} of the {len(keys)} training scans" in res.output
    res = run("train", st_path, "--out", tmp_path / "x", "--input-run", "diff")
    assert res.exit_code == 2 and "--input-run: not an option of --task diffusion" in res.output
    assert not (tmp_path / "x").exists()


def test_a_refine_sample_from_a_stored_completion():
    """With input_run the input is drawn from the completion alone (not the ground truth), the target from the
    ground truth as before; a pair is refused."""
    import numpy as np

    from lidpm_model.configs import RefineTrainConfig
    from lidpm_model.errors import TrainingDataError
    from lidpm_model.refine_training import prepare_refine_sample

    rng = np.random.default_rng(0)
    scan = rng.uniform(-10, 10, (200, 3)).astype(np.float32)
    gt = rng.uniform(-10, 10, (800, 3)).astype(np.float32)
    comp = rng.uniform(20, 30, (300, 3)).astype(np.float32)  # far from both
    cfg = RefineTrainConfig(n_points=400, augment=False, input_run="diff")
    x, target = prepare_refine_sample((scan, gt, comp), 0, np.random.default_rng(1), cfg)
    assert x.shape == (400, 3) and target.shape == (800, 3)
    assert {tuple(p) for p in x} <= {tuple(p) for p in comp}
    assert (np.abs(target) <= 10).all()
    with pytest.raises(TrainingDataError, match="needs \\(scan, gt, completion\\) samples"):
        prepare_refine_sample((scan, gt), 0, np.random.default_rng(1), cfg)
    plain = RefineTrainConfig(n_points=400, augment=False)
    x, _ = prepare_refine_sample((scan, gt), 0, np.random.default_rng(1), plain)
    assert (np.abs(x) <= 10.3 + 1e-4).all()  # LiDiff's jittered gt u scan
