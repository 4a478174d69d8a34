"""The one training loop: what each task now shares (the non-finite-loss stop, the saved torch generator,
``init_from``; DDP: tests/test_training.py) and the checkpoints written before the loops became one."""

from __future__ import annotations

import pytest
import torch

from lidpm_model.checkpoint import load_checkpoint, save_checkpoint
from lidpm_model.errors import CheckpointError, TrainingDataError
from lidpm_model.refine_training import RefineTrainConfig, train_refine
from lidpm_model.toy import toy_scene
from lidpm_model.training import TrainConfig, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _diffusion_data():
    return [toy_scene(800, seed=i) for i in range(3)]


def _refine_data(n: int = 2, points: int = 4000):
    return [toy_scene(points, seed=s, n_scan=points // 10) for s in range(n)]


def test_a_non_finite_loss_stops_the_diffusion_run_before_its_checkpoint(tmp_path):
    cfg = TrainConfig(preset="tiny", n_points=800, n_cond=80, max_steps=4, lr=1e30, batch_scaling=False,
                      checkpoint_every=1)
    with pytest.raises(TrainingDataError, match=r"step 2: the loss is nan \(diverged\)"):
        train(cfg, _diffusion_data(), tmp_path / "run")
    assert torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)["step"] == 1


def test_refinement_checkpoints_save_both_generators_and_old_ones_resume_exactly(tmp_path):
    data = _refine_data()
    cfg = RefineTrainConfig(n_points=800, max_steps=3)
    full = train_refine(cfg, data, tmp_path / "full")
    train_refine(cfg.model_copy(update={"max_steps": 2}), data, tmp_path / "part")
    path = tmp_path / "part" / "checkpoints" / "last.pt"
    raw = torch.load(path, weights_only=True)
    assert set(raw["rng"][0]) == {"torch", "numpy"} and raw["scaler"] == {} and raw["task"] == "refine"
    # a refinement checkpoint of before the one loop: numpy state only, no amp / init_from in its config
    raw["rng"] = [{"numpy": raw["rng"][0]["numpy"]}]
    for key in ("amp", "amp_dtype", "init_from"):
        del raw["config"][key]
    save_checkpoint(path, raw)
    resumed = train_refine(RefineTrainConfig(max_steps=3), data, tmp_path / "part", resume=True)
    assert resumed.losses == full.losses[2:]


def test_refinement_fine_tunes_from_a_checkpoint(tmp_path):
    data = _refine_data()
    src = train_refine(RefineTrainConfig(n_points=800, max_steps=2, lr=1e-3), data, tmp_path / "a").checkpoint
    lr = 1e-6
    tuned = train_refine(RefineTrainConfig(n_points=800, max_steps=1, lr=lr, seed=5, init_from=str(src)), data,
                         tmp_path / "b")
    assert tuned.steps == 1
    before = load_checkpoint(src, task="refine")["model"]
    after = load_checkpoint(tuned.checkpoint, task="refine")["model"]
    moved = max(float((after[k] - w).abs().max()) for k, w in before.items() if w.is_floating_point() and w.numel() > 16
                and "running" not in k)
    assert 0 < moved <= 1.5 * lr  # one Adam step from the source weights, not a fresh initialization
    diff = train(TrainConfig(preset="tiny", n_points=800, n_cond=80, max_steps=1), _diffusion_data(),
                 tmp_path / "d").checkpoint
    with pytest.raises(CheckpointError, match="diffusion checkpoint, not a refinement one"):
        train_refine(RefineTrainConfig(n_points=800, max_steps=1, init_from=str(diff)), data, tmp_path / "c")


def test_each_task_takes_its_own_config():
    with pytest.raises(TypeError, match="refine task trains with a RefineTrainConfig"):
        train_refine(TrainConfig(max_steps=1), _refine_data(1))
