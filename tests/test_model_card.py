"""Model cards of every checkpoint kind, the per-process model cache (each file opened once) and sampling on the
card's schedule."""

from __future__ import annotations

import builtins
import io
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

from lidpm_model.card import ModelCard
from lidpm_model.checkpoint import load_checkpoint, load_net, save_checkpoint
from lidpm_model.diffusion import Schedule
from lidpm_model.errors import CheckpointError
from lidpm_model.loader import clear_cache, load_model, load_network
from lidpm_model.refine_training import RefineTrainConfig, train_refine
from lidpm_model.samplers import sample_ddpm, sample_dpm_solver
from lidpm_model.toy import toy_scene
from lidpm_model.training import TrainConfig, train

UPSTREAM = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "upstream_checkpoints"
RESOURCES = Path(__file__).resolve().parents[1] / "lidpm_model" / "resources"
N_COND = 80
OTHER = dict(beta_start=1e-4, beta_end=0.02, t_steps=500)  # DDPM's schedule (T = 500), not LiDPM's

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    """One-step diffusion models on the default and on another schedule, and a one-step refinement model."""
    d = tmp_path_factory.mktemp("cards")
    data = [toy_scene(800, seed=i) for i in range(2)]
    base = dict(preset="tiny", max_steps=1, n_points=10 * N_COND, n_cond=N_COND)
    out = {"default": train(TrainConfig(**base), data, d / "default").checkpoint,
           "other": train(TrainConfig(**base, **OTHER, t_max=400), data, d / "other").checkpoint}
    out["refine"] = train_refine(RefineTrainConfig(max_steps=1, n_points=500),
                                 [toy_scene(2000, seed=s, n_scan=200) for s in range(2)], d / "refine").checkpoint
    return out


def _upstream() -> Path:
    if not (UPSTREAM / "SOURCE.md").is_file():
        pytest.skip("../shared/data/upstream_checkpoints is not present")
    return UPSTREAM


# ----------------------------------------------------------------------------- cards
def test_card_of_training_checkpoints(checkpoints):
    card = load_network(checkpoints["other"]).card
    assert card.kind == "diffusion" and card.formulation == "lidpm" and card.preset == "tiny"
    assert (card.noise.beta_start, card.noise.beta_end, card.noise.t_steps, card.noise.t_max) == (1e-4, 0.02, 500, 400)
    assert card.schedule == Schedule(**OTHER) and card.noise.beta_schedule == "linear"
    assert (card.n_cond, card.points.start, card.points.output) == (N_COND, 10 * N_COND, 10 * N_COND)
    assert card.network.cr == 0.25 and card.provenance.steps == 1
    assert card.provenance.file == str(Path(checkpoints["other"]).absolute()) and card.provenance.sha256 is None
    assert load_network(checkpoints["default"]).card.schedule == Schedule()
    ref = load_network(checkpoints["refine"], task="refine").card
    assert ref.kind == "refine" and ref.formulation is None and ref.noise is None
    assert (ref.points.condition, ref.points.start, ref.points.output) == (None, 500, 3000)  # k = 6
    with pytest.raises(CheckpointError, match="refinement checkpoint, not a diffusion one"):
        load_network(checkpoints["refine"])


def test_bundled_cards_and_the_t_max_refusal():
    card = ModelCard.from_checkpoint(load_checkpoint(RESOURCES / "tiny_synthetic.pt"))
    assert card.noise.t_max == 300 and card.schedule == Schedule() and card.n_cond == 2000
    assert "synthetic" in card.provenance.note and card.default_steps == 20
    card.check_start_step(300)  # LiDPM's t0: the cloud is noised to t = 299, the highest trained step
    with pytest.raises(CheckpointError, match=r"t0 = 1000 .* trained on t < 300 only \(t-max 300\)"):
        card.check_start_step(1000)
    with pytest.raises(CheckpointError, match="outside the model's schedule"):
        card.check_start_step(1001)
    ref = ModelCard.from_checkpoint(load_checkpoint(RESOURCES / "refine_tiny_synthetic.pt", task="refine"))
    assert ref.kind == "refine" and ref.points.output == 6 * 20000 and ref.network.up_factor == 6


def test_cards_of_an_official_file_and_of_its_import_agree(tmp_path):
    from typer.testing import CliRunner

    from lidpm_model.upstream import sha256_file
    from pipelines.cli import app

    src = _upstream() / "lidiff_cr025.ckpt"
    out = tmp_path / "lidiff.pt"
    assert CliRunner().invoke(app, ["import-checkpoint", str(src), str(out)]).exit_code == 0
    direct = load_network(src).card
    imported = load_network(out).card
    assert direct.model_dump(exclude={"provenance": {"file"}}) == imported.model_dump(exclude={"provenance": {"file"}})
    assert direct.formulation == "lidiff" and direct.default_steps == 50 and direct.network.norm == "batch"
    assert direct.provenance.sha256 == sha256_file(src) and direct.provenance.source == src.name
    assert direct.provenance.upstream["diff"]["t_steps"] == direct.noise.t_steps == 1000
    assert direct.provenance.sampler["steps"] == 50


# ----------------------------------------------------------------------------- sampling on the card's schedule
def test_sampling_uses_the_cards_schedule(checkpoints):
    """A model trained on another β schedule samples on it: the same as that schedule given to the samplers
    explicitly, not as the default schedule."""
    model = load_model(checkpoints["other"])
    abar = np.cumprod(1.0 - np.linspace(OTHER["beta_start"], OTHER["beta_end"], OTHER["t_steps"]))  # independent
    np.testing.assert_allclose(model.card.schedule.alphas_cumprod().numpy(), abar, rtol=1e-12)
    assert not np.allclose(Schedule().alphas_cumprod().numpy()[:500], abar)

    scan, _ = toy_scene(800, seed=5)
    cond = torch.from_numpy(scan[None])
    x_init = torch.from_numpy(np.tile(scan, (10, 1))[None])
    net = load_net(checkpoints["other"])
    with torch.no_grad():
        feats = net.encode_condition(cond)

    def eps_fn(x, t):
        return net.predict_eps(x, t, feats, guidance=6.0)

    def gen():
        return torch.Generator().manual_seed(3)

    cases = {"ddpm": (dict(t0=5), lambda s: sample_ddpm(eps_fn, x_init, 5, s, generator=gen())),
             "dpm-solver": (dict(t0=40, steps=3),
                            lambda s: sample_dpm_solver(eps_fn, x_init, 40, 3, s, generator=gen()))}
    for sampler, (kw, explicit) in cases.items():
        got = model.sample(x_init, cond, sampler=sampler, generator=gen(), **kw)
        torch.testing.assert_close(got, explicit(Schedule(**OTHER)), rtol=0, atol=0)
        assert (got - explicit(Schedule())).abs().max() > 1e-3, sampler


def test_complete_batch_samples_on_the_cards_schedule(checkpoints, tmp_path):
    from pipelines.complete import CompleteConfig, complete_batch, file_inputs

    scan, _ = toy_scene(20000, seed=0)
    np.save(tmp_path / "scan.npy", scan * 12.0)  # 10-25 m from the sensor, above complete's 1,000-point minimum
    cfg = CompleteConfig(checkpoint=str(checkpoints["other"]), steps=2, t0=30, n_cond=N_COND, postprocess=False)
    (inp,) = file_inputs([tmp_path / "scan.npy"], cfg, N_COND)
    (done,) = complete_batch([inp], cfg)
    net = load_net(checkpoints["other"])
    with torch.no_grad():
        feats = net.encode_condition(torch.from_numpy(inp.cond[None]))
    x_init = torch.from_numpy(inp.start[None])

    def explicit(schedule: Schedule) -> np.ndarray:
        gen = torch.Generator().manual_seed(inp.seed & 0x7FFF_FFFF_FFFF_FFFF)
        return sample_dpm_solver(lambda x, t: net.predict_eps(x, t, feats, guidance=6.0), x_init, 30, 2, schedule,
                                 generator=[gen])[0].numpy()

    np.testing.assert_array_equal(done.points, explicit(Schedule(**OTHER)))
    assert np.abs(done.points - explicit(Schedule())).max() > 1e-3


def test_unconditional_sampling_needs_no_condition(checkpoints):
    model = load_model(checkpoints["default"])
    scan, _ = toy_scene(800, seed=2)
    x_init = torch.from_numpy(np.tile(scan, (10, 1))[None])
    a = model.sample(x_init, guidance=0.0, t0=20, steps=2, generator=torch.Generator().manual_seed(1))
    b = model.sample(x_init, torch.from_numpy(scan[None]), guidance=0.0, t0=20, steps=2,
                     generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, rtol=0, atol=0)  # γ = 0 never looks at the condition
    with pytest.raises(ValueError, match="needs a condition"):
        model.sample(x_init, guidance=6.0)


# ----------------------------------------------------------------------------- each file read once
def _count_opens(monkeypatch) -> Counter:
    """Count Python-level opens (builtins.open and io.open: torch.load, zipfile, pathlib all go through them)
    per resolved path."""
    counts: Counter = Counter()
    real = builtins.open

    def counting_open(file, *args, **kwargs):
        if isinstance(file, (str, Path)):
            counts[str(Path(file).resolve())] += 1
        return real(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", counting_open)
    monkeypatch.setattr(io, "open", counting_open)
    return counts


@pytest.mark.parametrize("kind", ["lidpm", "official"])
def test_a_completion_opens_each_checkpoint_once(checkpoints, tmp_path, monkeypatch, kind):
    from pipelines.complete import CompleteConfig, run_completion

    if kind == "official":
        up = _upstream()
        diffusion, refine = up / "lidiff_cr025.ckpt", up / "refine_cr025.ckpt"
    else:
        diffusion, refine = checkpoints["default"], checkpoints["refine"]
    scan, _ = toy_scene(20000, seed=0)
    np.save(tmp_path / "scan.npy", scan * 12.0)
    clear_cache()  # other tests of this process may have loaded them
    counts = _count_opens(monkeypatch)
    res = run_completion(tmp_path / "scan.npy", CompleteConfig(checkpoint=str(diffusion), refine=str(refine), steps=1,
                                                               n_cond=300), out=tmp_path / "out")
    assert len(res.completions) == 1 and (tmp_path / "out" / "ply" / "scan.ply").is_file()
    assert counts[str(Path(diffusion).resolve())] == 1 and counts[str(Path(refine).resolve())] == 1
    assert counts[str((tmp_path / "scan.npy").resolve())] >= 1  # the counter sees reads at all


def test_the_cache_keeps_a_model_and_reads_a_replaced_file_again(checkpoints, tmp_path):
    path = tmp_path / "m.pt"
    save_checkpoint(path, load_checkpoint(checkpoints["default"]))
    first = load_network(path)
    assert load_network(path) is first and load_model(path).loaded is first
    ckpt = load_checkpoint(checkpoints["other"])
    ckpt["step"] = 7
    save_checkpoint(path, ckpt)
    again = load_network(path)
    assert again is not first and again.card.provenance.steps == 7 and again.card.noise.t_steps == 500
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_model(tmp_path / "missing.pt")
