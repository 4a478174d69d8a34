"""LiDPM network: parameter count, state-dict names, time embedding, gating, batching, sampling API, gradcheck."""

from __future__ import annotations

import math

import pytest
import torch

from lidpm_model.nearest import _brute_force, _kdtree, nearest_rows
from lidpm_model.network import (
    PAPER_PARAMETERS,
    LiDPMNet,
    NetConfig,
    count_parameters,
    module_table,
    timestep_embedding,
)
from lidpm_model.sparse import voxelize
from lidpm_model.toy import toy_scene

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def paper_net() -> LiDPMNet:
    return LiDPMNet("paper")


def test_paper_parameter_count(paper_net):
    assert count_parameters(paper_net) == PAPER_PARAMETERS == 32_672_467
    assert count_parameters(paper_net.partial_enc) == 8_497_952
    assert count_parameters(paper_net.model) == 24_174_515
    table = dict((name, n) for name, _, n in module_table(paper_net, 2))
    assert table["model.up1"] == 8_588_288 and table["model.stage4"] == 6_359_808 and table["model.last"] == 2_003


def test_state_dict_names_match_upstream(paper_net):
    sd = paper_net.state_dict()
    shapes = {
        "partial_enc.stem.0.kernel": (27, 3, 32),
        "partial_enc.stem.1.instance_norm.weight": (32,),
        "partial_enc.stage4.0.net.0.kernel": (8, 128, 128),
        "model.stage1.1.net.0.kernel": (27, 32, 32),
        "model.stage1.1.net.4.instance_norm.bias": (32,),
        "model.stage2.1.downsample.0.kernel": (32, 64),
        "model.stage2.1.downsample.1.instance_norm.weight": (64,),
        "model.up1.0.net.0.kernel": (8, 256, 256),
        "model.up1.1.0.net.0.kernel": (27, 384, 256),
        "model.up4.1.0.downsample.0.kernel": (128, 96),
        "model.latent_stage1.0.weight": (256, 256),
        "model.latemp_stage1.2.weight": (32, 256),
        "model.latemp_up1.0.weight": (256, 512),
        "model.latemp_up3.0.weight": (128, 512),
        "model.stage1_temp.0.weight": (96, 96),
        "model.up4_temp.2.weight": (256, 96),
        "model.last.0.weight": (20, 96),
        "model.last.2.weight": (3, 20),
    }
    for key, shape in shapes.items():
        assert tuple(sd[key].shape) == shape, key
    assert not any(k.startswith("model.stage1.1.downsample") for k in sd)  # identity where in == out
    assert not any("running" in k or "num_batches" in k for k in sd)  # instance norm: no buffers
    assert all(k.startswith(("partial_enc.", "model.")) for k in sd)


def test_timestep_embedding_formula():
    t = torch.tensor([0, 1, 999])
    emb = timestep_embedding(t, 96)
    assert emb.shape == (3, 96)
    torch.testing.assert_close(emb[0], torch.cat([torch.zeros(48), torch.ones(48)]))
    k = torch.arange(48, dtype=torch.float64)
    freq = torch.exp(-k * math.log(10000) / 47)
    torch.testing.assert_close(emb[2, :48], torch.sin(999 * freq).float(), atol=1e-4, rtol=0)
    torch.testing.assert_close(emb[2, 48:], torch.cos(999 * freq).float(), atol=1e-4, rtol=0)


def test_nearest_kdtree_and_brute_force_agree():
    g = torch.Generator().manual_seed(3)
    q = torch.cat([torch.zeros(300, 1, dtype=torch.long), torch.randint(-200, 200, (300, 3), generator=g)], 1)
    q = torch.cat([q, q + torch.tensor([1, 0, 0, 0])])
    t = torch.cat([torch.zeros(40, 1, dtype=torch.long), torch.randint(-12, 12, (40, 3), generator=g) * 16], 1)
    t = torch.cat([t, torch.tensor([[1, 1000, 1000, 1000]])])  # sample 1 has one far target
    a, b = _kdtree(q, t, 2), _brute_force(q, t, 2)
    assert torch.equal(a, b)  # the same rows, ties included: CPU and GPU complete alike
    da = ((q[:, 1:] - t[a, 1:]) ** 2).sum(1)
    assert bool((t[a, 0] == q[:, 0]).all())  # matches stay inside their sample
    full = ((q[:300, None, 1:] - t[None, :40, 1:]) ** 2).sum(-1).min(1).values
    assert torch.equal(da[:300], full)
    with pytest.raises(ValueError, match="no condition voxel"):
        nearest_rows(q, t[:40], 2)


def test_nearest_ties_go_to_the_lowest_priority_on_both_paths():
    g = torch.Generator().manual_seed(5)
    # targets on a 16-voxel lattice, queries on the midpoints between them: 2, 4 or 8 equally near targets
    grid = torch.stack(torch.meshgrid(*[torch.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3) * 16
    t = torch.cat([torch.zeros(len(grid), 1, dtype=torch.long), grid], 1)
    mid = torch.randint(0, 3, (500, 3), generator=g) * 16 + torch.randint(0, 2, (500, 3), generator=g) * 8
    q = torch.cat([torch.zeros(500, 1, dtype=torch.long), mid], 1)
    order = torch.randperm(len(t), generator=g)
    d = ((q[:, None, 1:] - t[None, :, 1:]) ** 2).sum(-1)
    tied = d == d.min(1, keepdim=True).values
    assert int(tied.sum(1).max()) == 8
    for prio in (None, order):
        p = torch.arange(len(t)) if prio is None else prio
        expected = torch.where(tied, p[None, :], len(t)).argmin(1)
        assert torch.equal(_kdtree(q, t, 1, prio), expected)
        assert torch.equal(_brute_force(q, t, 1, prio), expected)
        assert torch.equal(nearest_rows(q, t, 1, prio), expected)


def test_condition_row_order_sets_the_tie_priority():
    torch.manual_seed(4)
    net = LiDPMNet("tiny")
    scan, _ = _small_batch(b=1)
    cond = net.partial_enc(scan)
    perm = torch.randperm(cond.coords.shape[0])
    ordered = cond.with_row_order(cond.coords[perm])
    assert torch.equal(perm[ordered.order], torch.arange(len(perm)))  # row i sits at place order[i] there
    with pytest.raises(ValueError, match="same condition voxels"):
        cond.with_row_order(cond.coords[perm] + torch.tensor([0, 1, 0, 0]))


def _small_batch(n=1500, seed=0, b=2):
    clouds = [toy_scene(n, seed=seed + i) for i in range(b)]
    scan = torch.stack([torch.from_numpy(s) for s, _ in clouds])
    gt = torch.stack([torch.from_numpy(g) for _, g in clouds])
    return scan, gt


def test_forward_shapes_and_per_sample_independence():
    torch.manual_seed(0)
    net = LiDPMNet("tiny")
    scan, gt = _small_batch()
    t = torch.tensor([10, 700])
    with torch.no_grad():
        both = net(gt, t, scan)
        first = net(gt[:1], t[:1], scan[:1])
        second = net([gt[1]], t[1:], [scan[1]])
    assert both.shape == gt.shape and bool(torch.isfinite(both).all())
    torch.testing.assert_close(both[:1], first, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(both[1], second[0], atol=1e-5, rtol=1e-4)


def test_sampling_api_encodes_once_and_batches_guidance():
    torch.manual_seed(1)
    net = LiDPMNet("tiny").eval()
    scan, gt = _small_batch(b=1)
    x = gt + 0.1 * torch.randn_like(gt)
    with torch.no_grad():
        cond = net.encode_condition(scan)
        assert cond.null is not None and cond.null.feats.shape[0] == 1  # zero condition: one voxel
        eps_c = net.predict_eps(x, 123, cond)
        torch.testing.assert_close(eps_c, net(x, torch.tensor([123]), scan))
        eps_u = net.predict_eps(x, 123, cond.null)
        torch.testing.assert_close(eps_u, net(x, torch.tensor([123]), torch.zeros_like(scan)))
        guided = net.predict_eps(x, 123, cond, guidance=6.0)
        torch.testing.assert_close(guided, eps_u + 6.0 * (eps_c - eps_u), atol=1e-4, rtol=1e-4)
        pc, pu = net.predict_eps_pair(x, 123, cond)
        torch.testing.assert_close(pc, eps_c, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(pu, eps_u, atol=1e-5, rtol=1e-4)


def test_gate_concat_order_quirk_of_up1():
    torch.manual_seed(2)
    net = LiDPMNet("tiny")
    m = net.model
    scan, gt = _small_batch(b=1)
    cond = net.partial_enc(scan)
    x, _ = voxelize(gt)
    temb = timestep_embedding(torch.tensor([5]), m.embed_dim)
    h = x.replace(torch.randn(x.feats.shape[0], m.latemp_up1[2].out_features))
    idx = nearest_rows(h.coords, cond.coords, 1)
    p = m.latent_up1(cond.feats)[idx]
    tau = m.up1_temp(temb).expand(len(idx), -1)
    torch.testing.assert_close(m._gate("up1", h, cond, temb).feats, h.feats * m.latemp_up1(torch.cat([tau, p], 1)))
    h2 = x.replace(torch.randn(x.feats.shape[0], m.latemp_up2[2].out_features))
    p2 = m.latent_up2(cond.feats)[idx]
    tau2 = m.up2_temp(temb).expand(len(idx), -1)
    torch.testing.assert_close(m._gate("up2", h2, cond, temb).feats, h2.feats * m.latemp_up2(torch.cat([p2, tau2], 1)))


def test_gradcheck_tiny_net_float64():
    torch.manual_seed(3)
    net = LiDPMNet(NetConfig(preset="gradcheck", cr=0.125)).double()
    g = torch.Generator().manual_seed(4)
    x = (torch.rand(1, 14, 3, generator=g, dtype=torch.float64) * 0.6).requires_grad_(True)
    c = (torch.rand(1, 6, 3, generator=g, dtype=torch.float64) * 0.6).requires_grad_(True)
    t = torch.tensor([400])

    def f(xp, cp, k):  # points (through the voxel features) and one kernel of the U-Net
        return torch.func.functional_call(net, {"model.stem.3.kernel": k}, (xp, t, cp))

    k0 = net.model.stem[3].kernel.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (x, c, k0), eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)
