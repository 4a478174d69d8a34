"""The one-pass completer (lidpm_model.onepass): training through the one loop (loss decreases, checkpoint round
trip, exact resume, init from a diffusion checkpoint), one network call per scan, ``complete --model onepass`` on
a store and a file with the run recording which model made it, and ``train --task onepass`` on the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from _buildtools import copy_store
from typer.testing import CliRunner

from lidpm_model.configs import ONEPASS_T, OnePassTrainConfig
from lidpm_model.errors import CheckpointError
from lidpm_model.onepass import ONEPASS, fps, prepare_onepass_sample, train_onepass
from pipelines.cli import app

pytestmark = pytest.mark.usefixtures("one_torch_thread")

N_COND = 150  # conftest's completion_store: 150 scan points, 1500 GT points


def _samples(store: Path, n: int = 2) -> list[tuple[np.ndarray, np.ndarray]]:
    from lidpm_data.store import open_store

    st = open_store(store)
    return [(st.read_samples(*k)["scan"], st.read_samples(*k)["gt"]) for k in st.scan_keys()[:n]]


def _cfg(**kw) -> OnePassTrainConfig:
    base = dict(n_cond=N_COND, n_points=1500, disc_points=100, checkpoint_every=1)
    return OnePassTrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def onepass_ckpt(tmp_path_factory, completion_store) -> str:
    """A 2-step one-pass completer (150 condition points, 1500 start points) on completion_store's samples."""
    res = train_onepass(_cfg(max_steps=2), _samples(completion_store), tmp_path_factory.mktemp("onepass"))
    return str(res.checkpoint)


def test_prepare_builds_what_complete_builds(completion_store):
    scan, gt = _samples(completion_store, 1)[0]
    cfg = _cfg(augment=False).resolved()
    cond, start, target = prepare_onepass_sample((scan, gt), 0, np.random.default_rng(0), cfg)
    assert cond.shape == (N_COND, 3) and start.shape == (N_COND * 10, 3) and target.shape == (1500, 3)
    np.testing.assert_array_equal(start[:N_COND], start[N_COND:2 * N_COND])  # FPS × duplication
    disc = np.isclose(start[:N_COND, 2], -cfg.lidar_height) & (np.linalg.norm(start[:N_COND, :2], axis=1) <= 3.5)
    assert disc.any() and not disc.all()  # the ground disc is in the start cloud, not in the condition
    assert not (np.isclose(cond[:, 2], -cfg.lidar_height) & (np.linalg.norm(cond[:, :2], axis=1) <= 3.5)).all()
    assert set(map(tuple, cond)) <= set(map(tuple, scan))
    assert len(np.unique(fps(scan, 50), axis=0)) == 50
    assert fps(scan[:10], 50).shape == (50, 3)  # fewer points than asked: tiled


def test_training_decreases_the_chamfer_loss_round_trips_and_resumes_exactly(completion_store, tmp_path):
    from lidpm_model.loader import load_model

    samples = _samples(completion_store, 1)
    res = train_onepass(_cfg(max_steps=12, lr=5e-3, augment=False), samples, tmp_path / "a")
    first, last = np.mean(res.losses[:3]), np.mean(res.losses[-3:])
    assert last < 0.9 * first, res.losses
    raw = torch.load(res.checkpoint, weights_only=True)
    assert raw["task"] == "onepass" and raw["step"] == 12
    card = load_model(res.checkpoint).card
    assert card.kind == "onepass" and card.onepass_step == ONEPASS_T and card.default_steps == 1
    assert card.points.condition == N_COND and card.points.start == card.points.output == N_COND * 10
    # exact resume: 2 steps, then 2 more, give the same losses as 4 at once
    whole = train_onepass(_cfg(max_steps=4), _samples(completion_store), tmp_path / "w")
    train_onepass(_cfg(max_steps=2), _samples(completion_store), tmp_path / "r")
    rest = train_onepass(_cfg(max_steps=4), _samples(completion_store), tmp_path / "r", resume=True)
    assert rest.losses == whole.losses[2:]
    # a one-pass checkpoint is no diffusion checkpoint to resume
    from lidpm_model.training import TrainConfig, train

    with pytest.raises(CheckpointError, match="one-pass completer checkpoint"):
        train(TrainConfig(max_steps=5), samples, tmp_path / "r", resume=True)


def test_init_from_the_diffusion_network_of_the_same_preset(completion_store, tiny_diffusion, tmp_path):
    from lidpm_model.checkpoint import load_checkpoint

    res = train_onepass(_cfg(max_steps=1, lr=1e-12, init_from=tiny_diffusion), _samples(completion_store, 1),
                        tmp_path / "i")
    got = torch.load(res.checkpoint, weights_only=True)["model"]
    want = load_checkpoint(tiny_diffusion)["model"]
    assert set(got) == set(want)
    assert max(float((got[k].float() - want[k].float()).abs().max()) for k in want) < 1e-6
    assert ONEPASS.init_tasks == ("onepass", "diffusion")
    from lidpm_model.refine_training import RefineTrainConfig, train_refine

    ref = train_refine(RefineTrainConfig(max_steps=1, n_points=300), _samples(completion_store, 1), tmp_path / "rf")
    with pytest.raises(CheckpointError, match="refinement checkpoint"):
        train_onepass(_cfg(max_steps=1, init_from=str(ref.checkpoint)), _samples(completion_store, 1), tmp_path / "x")


def _count_calls(net) -> list[int]:
    calls = [0, 0]
    net.model.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    net.partial_enc.register_forward_hook(lambda *_: calls.__setitem__(1, calls[1] + 1))
    return calls


def test_one_network_call_per_scan(completion_store, onepass_ckpt, tiny_diffusion):
    """The one-pass completer calls the noise predictor once per batch and encodes the scan once; the diffusion
    model's 3 DPM-Solver steps make 3 (batched cond + uncond) calls."""
    from lidpm_data.drive.confidence import ConfidenceConfig
    from lidpm_data.store import open_store
    from lidpm_model.loader import clear_cache
    from pipelines.complete import CompleteConfig, complete_batch, completion_model, store_inputs

    clear_cache()
    st = open_store(completion_store)
    for ckpt, steps, want in ((onepass_ckpt, None, 1), (tiny_diffusion, 3, 3)):  # one sample a scan (--keep all)
        cfg = CompleteConfig(checkpoint=ckpt, steps=steps, n_cond=N_COND, confidence=ConfidenceConfig(keep="all"))
        calls = _count_calls(completion_model(cfg).net)
        inputs = store_inputs(st, st.scan_keys()[:2], cfg, N_COND)
        out = complete_batch(inputs, cfg.model_copy(update={"batch_size": 2}))
        assert calls[0] == want and len(out) == 2
        assert calls[1] == (1 if want == 1 else 2)  # the condition (and the null condition with guidance)
    # another seed draws other noise: another completion; the same seed the same one
    cfg = CompleteConfig(checkpoint=onepass_ckpt, n_cond=N_COND)
    item = store_inputs(st, st.scan_keys()[:1], cfg, N_COND)
    a, b = complete_batch(item, cfg)[0], complete_batch(item, cfg)[0]
    np.testing.assert_array_equal(a.points, b.points)
    other = store_inputs(st, st.scan_keys()[:1], cfg.model_copy(update={"seed": 1}), N_COND)
    c = complete_batch(other, cfg.model_copy(update={"seed": 1}))[0]
    assert len(a.points) and (len(c.points) != len(a.points) or not np.allclose(c.points, a.points))
    clear_cache()


def _cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_complete_model_onepass_on_a_store_and_a_file(completion_store, onepass_ckpt, tiny_diffusion, tmp_path,
                                                     synth_world):
    from lidpm_data.formats import kitti
    from lidpm_data.store import open_store

    store = copy_store(completion_store, tmp_path)
    res = _cli("complete", store, "--checkpoint", onepass_ckpt, "--model", "onepass", "--scans", "0", "--run", "op",
               "--refine", "none", "--samples", "2")
    assert res.exit_code == 0, res.output
    assert "one-pass completer, 1 network call" in " ".join(res.output.split())
    st = open_store(store)
    rec = st.run_config("op")
    assert rec["model"] == "onepass" and rec["steps"] == 1 and st.run_keys("op") == [("00", 0)]
    assert len(st.read_run("op", "00", 0)) > 0
    # without --model the checkpoint's kind is recorded; the diffusion model's runs say diffusion
    res = _cli("complete", store, "--checkpoint", tiny_diffusion, "--scans", "0", "--run", "dif", "--steps", "2",
               "--refine", "none", "--keep", "all")
    assert res.exit_code == 0, res.output
    assert open_store(store).run_config("dif")["model"] == "diffusion"
    # a checkpoint of the other kind, and the sampler's options, are refused in one line
    res = _cli("complete", store, "--checkpoint", onepass_ckpt, "--model", "diffusion", "--scans", "0", "--run", "x")
    assert res.exit_code == 2 and "this checkpoint is a onepass model" in " ".join(res.output.split())
    res = _cli("complete", store, "--model", "onepass", "--checkpoint", onepass_ckpt, "--steps", "3", "--run", "y")
    assert res.exit_code == 2 and "--model diffusion" in res.output
    for option in (("--guidance", "3"), ("--t0", "200")):  # not silently ignored
        res = _cli("complete", store, "--model", "onepass", "--checkpoint", onepass_ckpt, *option, "--run", "y")
        assert res.exit_code == 2 and option[0] in res.output and "--model diffusion" in res.output, res.output
    res = _cli("complete", store, "--checkpoint", onepass_ckpt, "--sampler", "ddpm", "--run", "y")
    assert res.exit_code == 2 and "one unguided network call: --sampler is an option" in " ".join(res.output.split())
    # without --model the checkpoint says what it is: a guidance, solver or t0 it cannot use is refused, not ignored
    for options in (("--guidance", "3"), ("--t0", "200", "--solver", "unipc")):
        res = _cli("complete", store, "--checkpoint", onepass_ckpt, *options, "--scans", "0", "--run", "y")
        flat = " ".join(res.output.split())
        assert res.exit_code == 2 and "one unguided network call" in flat, res.output
        assert all(o in flat for o in options[::2]) and "y" not in open_store(store).run_names()
    res = _cli("complete", store, "--model", "fast", "--run", "z")
    assert res.exit_code == 2 and "--model 'fast'" in res.output
    # a file
    kitti.write_bin(tmp_path / "scan.bin", kitti.open_sequence(synth_world, "00").read_scan(0))
    out = tmp_path / "out"
    res = _cli("complete", tmp_path / "scan.bin", "--out", out, "--checkpoint", onepass_ckpt, "--cond-points",
               N_COND, "--refine", "none")
    assert res.exit_code == 0, res.output
    assert (out / "ply" / "scan.ply").is_file() and "1 network call" in " ".join(res.output.split())


def test_the_bundled_onepass_completer():
    from lidpm_model.loader import load_model
    from pipelines.complete import RESAMPLE_DEFAULT_MODEL, default_checkpoint, default_model_checkpoint

    path = default_model_checkpoint("onepass")
    assert Path(path).name == "onepass_tiny_synthetic.pt" and Path(path).stat().st_size < 10e6
    card = load_model(path).card
    assert card.kind == "onepass" and card.preset == "tiny" and card.provenance.note
    assert default_model_checkpoint("diffusion") == default_checkpoint()
    assert RESAMPLE_DEFAULT_MODEL == "onepass"  # measured: benchmarks/RESULTS.md, "One-pass completer"


def test_train_task_onepass_on_the_cli(training_store, tmp_path):
    import yaml

    out = tmp_path / "op"
    res = _cli("train", training_store, "--out", out, "--task", "onepass", "--max-steps", 2, "--n-points", 500,
               "--n-cond", 50, "--init", "bundled", "--lr", 5e-4, "--threads", 1, "--checkpoint-every", 100)
    assert res.exit_code == 0, res.output
    assert "trained to step 2" in res.output and "Chamfer" in res.output
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["kind"] == "lidpm-train-onepass" and cfg["init_from"].endswith("/tiny_synthetic.pt")
    assert cfg["lr"] == 5e-4 and cfg["checkpoint_every"] == 100
    res = _cli("train", training_store, "--out", out, "--task", "onepass", "--max-steps", 3, "--resume")
    assert res.exit_code == 0, res.output
    raw = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert raw["step"] == 3 and raw["task"] == "onepass" and json.loads(json.dumps(raw["config"]))["n_cond"] == 50
    res = _cli("train", training_store, "--out", tmp_path / "x", "--task", "onepass", "--t-max", 300)
    assert res.exit_code == 2 and "--t-max" in res.output


def test_generate_refuses_a_onepass_completer(onepass_ckpt, tmp_path):
    res = _cli("generate", "--layout", "straight", "--scenes", 1, "--out", tmp_path / "g", "--checkpoint", onepass_ckpt,
               "--refine", "none")
    assert res.exit_code == 2 and "one-pass completer" in " ".join(res.output.split())


@pytest.mark.slow
def test_resample_on_a_store_defaults_to_the_onepass_completer(completion_store, tmp_path):
    """``complete STORE --resample`` without --model/--checkpoint completes with the bundled one-pass completer
    (RESAMPLE_DEFAULT_MODEL) and records it; diffusion options keep the diffusion model."""
    from lidpm_data.store import open_store

    store = copy_store(completion_store, tmp_path)
    res = _cli("complete", store, "--scans", "0", "--run", "rs", "--resample", "32beam", "--out", tmp_path / "o",
               "--refine", "none", "--keep", "all")
    assert res.exit_code == 0, res.output
    cfg = open_store(store).run_config("rs")
    assert cfg["model"] == "onepass" and cfg["checkpoint"].endswith("onepass_tiny_synthetic.pt")
    res = _cli("complete", store, "--scans", "0", "--run", "rd", "--resample", "32beam", "--out", tmp_path / "d",
               "--refine", "none", "--keep", "all", "--steps", "1")
    assert res.exit_code == 0, res.output
    assert open_store(store).run_config("rd")["model"] == "diffusion"
