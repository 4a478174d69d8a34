"""Refinement network (LiDiff's 6x upsampling MinkUNet): sizes, layout, identity, names, loss, training, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lidpm_model.chamfer import chamfer_distance, chamfer_pair
from lidpm_model.checkpoint import load_checkpoint
from lidpm_model.errors import CheckpointError
from lidpm_model.network import count_parameters
from lidpm_model.refine import PAPER_REFINE_PARAMETERS, RefineNet
from lidpm_model.refine_training import (
    RefineTrainConfig,
    dedupe,
    load_refine_checkpoint,
    load_refine_net,
    prepare_refine_sample,
    train_refine,
)
from lidpm_model.toy import toy_scene

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cloud(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g) * torch.tensor([8.0, 8.0, 2.0]) - torch.tensor([4.0, 4.0, 1.0]))


def test_paper_parameter_count_and_names():
    net = RefineNet("refine-paper")
    assert count_parameters(net) == PAPER_REFINE_PARAMETERS == 21_722_926
    sd = net.state_dict()
    shapes = {
        "model_refine.stem.0.kernel": (27, 3, 32),
        "model_refine.stem.1.bn.weight": (32,),
        "model_refine.stem.1.bn.running_var": (32,),
        "model_refine.stage2.1.downsample.0.kernel": (32, 64),
        "model_refine.up1.0.net.0.kernel": (8, 256, 256),
        "model_refine.up1.1.0.net.0.kernel": (27, 384, 256),
        "model_refine.up4.1.0.net.1.bn.running_mean": (96,),
        "model_refine.last.0.weight": (20, 96),
        "model_refine.last.2.weight": (18, 20),
        "model_refine.last.2.bias": (18,),
    }
    for key, shape in shapes.items():
        assert tuple(sd[key].shape) == shape, key
    assert all(k.startswith("model_refine.") for k in sd)
    assert not any("instance_norm" in k or "latent" in k or "_temp" in k for k in sd)  # no conditioning
    assert count_parameters(RefineNet("refine-tiny")) == 1_361_206  # cr = 0.25 (the upstream fixture's size)


def test_output_is_k_times_input_and_rows_follow_points():
    torch.manual_seed(0)
    net = RefineNet("refine-tiny").eval()
    pts = torch.stack([_cloud(400, 1), _cloud(400, 2)])
    with torch.no_grad():
        out = net(pts)
        assert out.shape == (2, 6 * 400, 3)
        off = net.offsets(pts)
        assert off.shape == (2, 400, 6, 3) and float(off.abs().max()) <= 1.0  # Tanh-bounded
        torch.testing.assert_close(out, (pts[:, :, None, :] + off).reshape(2, -1, 3))
        lst = net([_cloud(300, 3), _cloud(150, 4)])
        assert [tuple(o.shape) for o in lst] == [(1800, 3), (900, 3)]
        assert [tuple(o.shape) for o in net([_cloud(300, 3)])] == [(1800, 3)]  # a list gives a list


def test_zero_offsets_is_the_identity_upsampling():
    net = RefineNet("refine-tiny").eval()
    net.zero_offsets()
    pts = _cloud(500, 5)[None]
    with torch.no_grad():
        out = net(pts)
    torch.testing.assert_close(out[0], pts[0].repeat_interleave(6, dim=0), rtol=0, atol=0)
    # a constant bias moves the k copies of every point by tanh(bias), rows 6i..6i+5 belong to point i
    bias = torch.linspace(-0.5, 0.5, 18)
    with torch.no_grad():
        net.model_refine.last[2].bias.copy_(bias)
        out = net(pts)
    torch.testing.assert_close(out[0].reshape(500, 6, 3) - pts[0][:, None, :],
                               torch.tanh(bias).reshape(1, 6, 3).expand(500, 6, 3), rtol=0, atol=1e-6)


def test_chamfer_equals_brute_force_with_gradient():
    g = torch.Generator().manual_seed(7)
    a = torch.randn(2, 37, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(2, 23, 3, generator=g, dtype=torch.float64, requires_grad=True)
    loss = chamfer_distance(a, b)
    d = torch.cdist(a, b) ** 2  # brute force
    brute = (d.min(2).values.mean(1) + d.min(1).values.mean(1)).mean()
    torch.testing.assert_close(loss, brute)
    ga, gb = torch.autograd.grad(loss, (a, b))
    ba, bb = torch.autograd.grad(brute, (a, b))
    torch.testing.assert_close(ga, ba)
    torch.testing.assert_close(gb, bb)
    same = torch.randn(50, 3, generator=g)
    assert float(chamfer_pair(same, same.flip(0))) == 0.0


def test_prepare_sample_sizes_dedupe_and_jitter_bound():
    scan, gt = toy_scene(3000, seed=0, n_scan=300)
    cfg = RefineTrainConfig(n_points=1000, augment=False).resolved()
    x, target = prepare_refine_sample((scan, gt), 0, np.random.default_rng(1), cfg)
    assert x.shape == (1000, 3) and target.shape == (2000, 3) and x.dtype == target.dtype == np.float32
    # the target is sampled from the 0.1 m-deduplicated ground truth
    uniq = dedupe(gt, 0.1)
    cells = {tuple(c) for c in np.floor(uniq / 0.1).astype(int)}
    assert len(cells) == len(uniq) and {tuple(c) for c in np.floor(target / 0.1).astype(int)} <= cells
    # every input point is a source point moved by at most the clip per coordinate
    from scipy.spatial import cKDTree

    src = np.concatenate([gt, scan])
    _, idx = cKDTree(src).query(x, k=1)
    assert np.abs(x - src[idx]).max() <= 0.3 + 1e-5
    assert np.abs(x - src[idx]).std() > 0.05  # and it is jittered


def _samples(n: int = 2):
    return [toy_scene(4000, seed=s, n_scan=400) for s in range(n)]


def test_one_step_decreases_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    net = RefineNet("refine-tiny").train()
    cfg = RefineTrainConfig(n_points=1500).resolved()
    x, target = (torch.from_numpy(a)[None] for a in prepare_refine_sample(_samples(1)[0], 0,
                                                                         np.random.default_rng(2), cfg))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    before = chamfer_distance(net(x), target)
    opt.zero_grad()
    before.backward()
    opt.step()
    with torch.no_grad():
        after = chamfer_distance(net(x), target)
    assert float(after) < float(before.detach())


def test_checkpoint_loads_weights_only_and_resumes_exactly(tmp_path):
    data = _samples(2)
    cfg = RefineTrainConfig(n_points=800, max_steps=3, checkpoint_every=2)
    full = train_refine(cfg, data, tmp_path / "a")
    part = train_refine(cfg.model_copy(update={"max_steps": 2}), data, tmp_path / "b")
    resumed = train_refine(RefineTrainConfig(max_steps=3), data, tmp_path / "b", resume=True)
    assert part.losses == full.losses[:2] and resumed.losses == full.losses[2:]
    path = tmp_path / "a" / "checkpoints" / "last.pt"
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert raw["task"] == "refine" and raw["step"] == 3 and "model_refine.last.2.weight" in raw["model"]
    net = load_refine_net(path)
    assert not net.training and net.config.preset == "refine-tiny"
    key = "model_refine.last.2.weight"
    torch.testing.assert_close(net.state_dict()[key], raw["model"][key])
    with pytest.raises(CheckpointError, match="refinement checkpoint, not a diffusion"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="preset"):
        load_refine_checkpoint(path, preset="refine-paper")
    assert (tmp_path / "a" / "config.yaml").read_text().startswith("kind: lidpm-train-refine")
