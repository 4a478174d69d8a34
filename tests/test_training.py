"""Training: Adam scaling rule, augmentation, diffusion loss, overfitting, checkpoints, exact resume, DDP."""

from __future__ import annotations

import math
import os
import socket

import numpy as np
import pytest
import torch

from lidpm_model.checkpoint import load_checkpoint, load_net, save_checkpoint
from lidpm_model.diffusion import Schedule, diffusion_loss, predicted_x0, q_sample, regularizer
from lidpm_model.errors import CheckpointError, LidpmModelError, TrainingDataError
from lidpm_model.network import count_parameters
from lidpm_model.toy import toy_scene
from lidpm_model.training import TrainConfig, adam_hyperparameters, augment, resize, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def small_data(n_samples=3, n=800):
    return [toy_scene(n, seed=i) for i in range(n_samples)]


def quick(**kw) -> TrainConfig:
    base = dict(preset="tiny", n_points=800, n_cond=80, checkpoint_every=1000)
    return TrainConfig(**{**base, **kw})


def test_adam_batch_scaling_rule():
    hp = adam_hyperparameters(1e-4, 0.9, 0.999, 1e-8, effective_batch=8)  # 4 GPUs x 2 (LiDPM)
    assert math.isclose(hp["lr"], 2e-4) and math.isclose(hp["eps"], 5e-9)
    assert np.allclose(hp["betas"], (0.6, 0.996))
    hp1 = adam_hyperparameters(1e-4, 0.9, 0.999, 1e-8, effective_batch=2)
    assert math.isclose(hp1["lr"], 1e-4) and np.allclose(hp1["betas"], (0.9, 0.999))
    assert adam_hyperparameters(1e-4, 0.9, 0.999, 1e-8, 8, scaling=False)["lr"] == 1e-4
    with pytest.raises(ValueError, match="betas"):
        adam_hyperparameters(1e-4, 0.9, 0.999, 1e-8, effective_batch=40)


def test_schedule_values():
    abar = Schedule().alphas_cumprod()
    assert abs(float(abar[299]) - 0.72367) < 5e-5 and abs(float(abar[999]) - 0.02943) < 5e-5
    x0 = torch.randn(2, 10, 3)
    eps = torch.randn_like(x0)
    t = torch.tensor([0, 999])
    for form in ("lidpm", "lidiff"):
        xt = q_sample(x0, t, eps, formulation=form)
        torch.testing.assert_close(predicted_x0(xt, eps, t, formulation=form), x0, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(q_sample(x0, t, eps, formulation="lidiff") - x0,
                               (1 - abar[t]).sqrt().float()[:, None, None] * eps)


def test_augment_is_joint_similarity():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    cfg = TrainConfig()
    out = augment(pts, rng, cfg)
    d_in = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    d_out = np.linalg.norm(out[:, None] - out[None], axis=-1)
    ratio = d_out[d_in > 0] / d_in[d_in > 0]
    assert np.allclose(ratio, ratio[0], rtol=1e-4) and 0.95 <= ratio[0] <= 1.05
    # the rotation keeps z nearly vertical (|perturbation| <= 0.18 rad per axis); yaw is free
    zs = [augment(np.array([[0, 0, 1.0]], np.float32), rng, cfg)[0] for _ in range(200)]
    tilt = np.degrees(np.arccos(np.clip([abs(z[2]) / np.linalg.norm(z) for z in zs], -1, 1)))
    assert tilt.max() < np.degrees(0.18 * math.sqrt(2)) + 0.5
    flips = [augment(np.array([[0, 1.0, 0]], np.float32), np.random.default_rng(s),
                     cfg.model_copy(update={"perturb_sigma": 0.0}))[0] for s in range(40)]
    assert all(abs(np.linalg.norm(f[:2]) - 1) < 0.06 for f in flips)


def test_resize_subset_and_tiling():
    rng = np.random.default_rng(1)
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    sub = resize(pts, 4, rng)
    assert len(np.unique(sub[:, 0])) == 4
    tiled = resize(pts, 25, rng)
    assert tiled.shape == (25, 3) and set(tiled[:, 0]) == set(pts[:, 0])


def test_diffusion_loss_condition_handling():
    torch.manual_seed(0)
    seen = {}

    def fake_net(x_t, t, cond):
        seen["cond"] = cond
        return torch.zeros_like(x_t)

    gt, scan = torch.randn(2, 20, 3), torch.randn(2, 5, 3)
    g = torch.Generator().manual_seed(1)
    terms = diffusion_loss(fake_net, gt, scan, "lidpm", uncond_prob=0.0, generator=g)
    a = Schedule().coefficients(terms.t)[0]
    torch.testing.assert_close(seen["cond"], a * scan)  # LiDPM: condition scaled by sqrt(abar_t)
    terms = diffusion_loss(fake_net, gt, scan, "lidiff", uncond_prob=0.0, generator=g)
    assert torch.equal(seen["cond"], scan) and terms.reg is not None
    assert math.isclose(float(terms.loss), float(terms.mse) + 5.0 * float(regularizer(torch.zeros(2, 20, 3))),
                        rel_tol=1e-6)
    terms = diffusion_loss(fake_net, gt, scan, "lidpm", uncond_prob=1.0, generator=g)
    assert not terms.conditioned and not seen["cond"].any()



def test_diffusion_loss_t_max():
    gt, scan = torch.randn(64, 4, 3), torch.randn(64, 2, 3)
    g = torch.Generator().manual_seed(2)
    ts = torch.cat([diffusion_loss(lambda x, t, c: torch.zeros_like(x), gt, scan, t_max=300, generator=g).t
                    for _ in range(20)])
    assert int(ts.max()) < 300 and int(ts.max()) > 250 and int(ts.min()) < 20
    with pytest.raises(ValueError, match="t_max"):
        TrainConfig(t_max=0)

@pytest.mark.slow
def test_tiny_overfits_one_scene():
    """A few hundred steps on one small scene bring the loss well below the trivial predictor's 1.0."""
    scan, gt = toy_scene(1000, seed=0)
    cfg = TrainConfig(preset="tiny", max_steps=160, n_points=1000, n_cond=len(scan), lr=1e-3, batch_scaling=False,
                      augment=False, uncond_prob=0.0, seed=0)
    res = train(cfg, [(scan, gt)])
    losses = np.array(res.losses)
    assert len(losses) == 160 and np.isfinite(losses).all()
    assert losses[-60:].mean() < 0.5, losses[-60:].mean()
    assert losses[-60:].mean() < 0.6 * losses[:10].mean()


def test_checkpoint_round_trip_and_exact_resume(tmp_path):
    data = small_data()
    full = train(quick(max_steps=4), data, tmp_path / "a")
    ck = tmp_path / "a" / "checkpoints" / "last.pt"
    raw = torch.load(ck, weights_only=True)
    assert raw["step"] == 4 and raw["config"]["preset"] == "tiny" and raw["config"]["n_points"] == 800

    def plain_types(o):
        if isinstance(o, dict):
            return all(isinstance(k, (str, int)) and plain_types(v) for k, v in o.items())
        if isinstance(o, list):
            return all(plain_types(v) for v in o)
        return o is None or isinstance(o, (torch.Tensor, str, int, float, bool))

    assert plain_types(raw)
    net = load_net(ck)
    assert count_parameters(net) == sum(v.numel() for v in raw["model"].values())
    assert (tmp_path / "a" / "config.yaml").is_file()

    part = train(quick(max_steps=2), data, tmp_path / "b")
    resumed = train(quick(max_steps=4), data, tmp_path / "b", resume=True)
    assert part.losses == full.losses[:2]
    assert resumed.steps == 4 and resumed.losses == full.losses[2:]  # bit-identical continuation


def test_init_from_checkpoint_starts_from_its_weights(tmp_path):
    data = small_data(2)
    train(quick(max_steps=3, lr=1e-3), data, tmp_path / "a")
    src = load_checkpoint(tmp_path / "a" / "checkpoints" / "last.pt")["model"]
    lr = 1e-5
    tuned = train(quick(max_steps=1, lr=lr, batch_scaling=False, seed=7,
                        init_from=str(tmp_path / "a" / "checkpoints" / "last.pt")), data, tmp_path / "b")
    assert tuned.steps == 1  # a fresh optimizer at step 0, not a resume (that would be at step 3)
    got = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")
    assert got["config"]["init_from"].endswith("last.pt")
    fresh = train(quick(max_steps=1, lr=lr, batch_scaling=False, seed=7), data, tmp_path / "c")
    fresh_w = load_checkpoint(fresh.checkpoint)["model"]
    for name, w in src.items():
        if not w.is_floating_point() or w.numel() < 16:
            continue
        # one Adam step moves each weight by at most ~lr; a fresh initialization is far away
        assert (got["model"][name] - w).abs().max() <= 1.5 * lr, name
    far = max(float((fresh_w[k] - w).abs().max()) for k, w in src.items() if w.is_floating_point())
    assert far > 100 * lr
    with pytest.raises(CheckpointError, match="preset 'tiny', not 'paper'"):
        train(quick(max_steps=1, preset="paper", init_from=str(tmp_path / "a" / "checkpoints" / "last.pt")),
              data, tmp_path / "d")


def test_bad_checkpoints_raise_clear_errors(tmp_path):
    data = small_data(1)
    train(quick(max_steps=1), data, tmp_path / "run")
    ck = tmp_path / "run" / "checkpoints" / "last.pt"
    with pytest.raises(CheckpointError, match="preset 'tiny', not 'paper'"):
        train(quick(max_steps=2, preset="paper"), data, tmp_path / "run", resume=True)
    with pytest.raises(CheckpointError, match="formulation"):
        train(quick(max_steps=2, formulation="lidiff"), data, tmp_path / "run", resume=True)
    blob = ck.read_bytes()
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "missing.pt")
    other = tmp_path / "other.pt"
    save_checkpoint(other, {"hello": 1})
    with pytest.raises(CheckpointError, match="not a lidpm"):
        load_checkpoint(other)
    ckpt = torch.load(ck, weights_only=True)
    ckpt["net_config"]["preset"] = "paper"
    ckpt["net_config"]["cr"] = 1.0
    forged = tmp_path / "forged.pt"
    save_checkpoint(forged, ckpt)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_net(forged)
    assert issubclass(CheckpointError, LidpmModelError)


def test_bad_training_data():
    with pytest.raises(TrainingDataError, match="fewer than one batch"):
        train(quick(max_steps=1, batch_size=2), small_data(1))
    with pytest.raises(TrainingDataError, match=r"\(N, 3\)"):
        train(quick(max_steps=1), [(np.zeros((10, 2), np.float32), np.zeros((10, 3), np.float32))])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, out: str, q, task: str = "diffusion") -> None:
    os.environ.update(WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    if task == "refine":  # the one training loop: the refinement task trains data-parallel too
        from lidpm_model.refine_training import RefineTrainConfig, train_refine

        res = train_refine(RefineTrainConfig(n_points=300, max_steps=2),
                           [toy_scene(1500, seed=s, n_scan=150) for s in range(4)], out)
    else:
        res = train(quick(max_steps=2, n_points=400, n_cond=40), small_data(4, 400), out)
    q.put((rank, res.losses))


@pytest.mark.slow
@pytest.mark.parametrize("task", ["diffusion", "refine"])
def test_ddp_two_processes_gloo(tmp_path, task):
    ctx = torch.multiprocessing.get_context("spawn")
    q = ctx.Queue()
    port = _free_port()
    procs = [ctx.Process(target=_ddp_worker, args=(r, 2, port, str(tmp_path / "ddp"), q, task)) for r in range(2)]
    for p in procs:
        p.start()
    results = dict(q.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert results[0] == results[1] and len(results[0]) == 2  # the all-reduced loss
    ck = torch.load(tmp_path / "ddp" / "checkpoints" / "last.pt", weights_only=True)
    assert ck["world_size"] == 2 and len(ck["rng"]) == 2
    assert ck.get("task", "diffusion") == task
