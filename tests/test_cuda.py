"""The CUDA paths against the CPU ones (marked ``cuda``; skipped without a CUDA device).

``benchmarks/bench_gpu.py`` runs this file first on a GPU machine (``pytest -m cuda``). What runs differently
on a GPU: the nearest-condition match (brute force instead of a KD-tree), ``index_add_`` with atomics (sums in
another order), cuBLAS products, autocast to bfloat16, per-scan CUDA generators. Everything else is the same
code, so the CPU results are the reference: float64 where the algorithm is exact (kernel maps, convolutions, the
network), float32 tolerances where the GPU's summation order is the only difference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")]

GPU = torch.device("cuda")
# ../shared, or the copy scripts/gpu_carry.sh puts beside the code for a device machine
UPSTREAM = next((p for p in (Path(__file__).resolve().parents[1].parent / "shared" / "data" / "upstream_checkpoints",
                             Path(__file__).resolve().parents[1] / ".gpu" / "upstream_checkpoints")
                 if (p / "SOURCE.md").is_file()), Path("absent"))


def _scene(n: int, seed: int = 0, batch: int = 2, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    from lidpm_model.toy import toy_scene

    scans, gts = zip(*(toy_scene(n, seed=seed + b) for b in range(batch)), strict=True)
    return (torch.from_numpy(np.stack(scans)).to(dtype), torch.from_numpy(np.stack(gts)).to(dtype))


def test_kernel_maps_and_convolutions_match_cpu():
    from lidpm_model.conv import PointwiseConv, StridedConv3d, SubmanifoldConv3d, TransposedConv3d
    from lidpm_model.sparse import voxelize

    _, gt = _scene(6000)
    x_cpu, f_cpu = voxelize(gt)
    x_gpu, f_gpu = voxelize(gt.to(GPU))
    assert torch.equal(x_gpu.coords.cpu(), x_cpu.coords) and torch.equal(f_gpu.inverse.cpu(), f_cpu.inverse)
    torch.manual_seed(0)
    layers = [SubmanifoldConv3d(3, 16), StridedConv3d(16, 24), SubmanifoldConv3d(24, 24), StridedConv3d(24, 32),
              SubmanifoldConv3d(32, 32), TransposedConv3d(32, 24), PointwiseConv(24, 8)]
    for layer in layers:
        layer.double()
    a, b = x_cpu, x_gpu
    for layer in layers:
        a, b = layer(a), layer.to(GPU)(b)
        layer.cpu()
        assert a.stride == b.stride and torch.equal(b.coords.cpu(), a.coords), type(layer).__name__
        torch.testing.assert_close(b.feats.cpu(), a.feats, atol=1e-10, rtol=1e-10)
    for s in (1, 2, 4):
        m_cpu, m_gpu = x_cpu.manager.submanifold_map(s), x_gpu.manager.submanifold_map(s)
        assert torch.equal(m_gpu.rows_in.cpu(), m_cpu.rows_in) and torch.equal(m_gpu.rows_out.cpu(), m_cpu.rows_out)


def test_nearest_condition_match_on_cuda_equals_the_kdtree():
    from lidpm_model.nearest import _kdtree, nearest_rows

    g = torch.Generator().manual_seed(5)
    grid = torch.stack(torch.meshgrid(*[torch.arange(6)] * 3, indexing="ij"), -1).reshape(-1, 3) * 16
    t = torch.cat([torch.cat([torch.full((len(grid), 1), b), grid], 1) for b in range(2)])
    q = torch.cat([torch.cat([torch.full((4000, 1), b), torch.randint(-8, 90, (4000, 3), generator=g)], 1)
                   for b in range(2)])
    order = torch.randperm(len(t), generator=g)
    for prio in (None, order):
        expected = _kdtree(q, t, 2, prio)
        got = nearest_rows(q.to(GPU), t.to(GPU), 2, None if prio is None else prio.to(GPU))
        assert got.device.type == "cuda" and torch.equal(got.cpu(), expected)


def test_network_on_cuda_matches_cpu_in_float64():
    from lidpm_model.network import LiDPMNet

    torch.manual_seed(1)
    net = LiDPMNet("tiny").double().eval()
    scan, gt = _scene(4000, seed=3)
    x = gt + 0.3 * torch.randn_like(gt)
    with torch.no_grad():
        ref = net.predict_eps(x, 250, net.encode_condition(scan[:, :400]), guidance=6.0)
        net.to(GPU)
        got = net.predict_eps(x.to(GPU), 250, net.encode_condition(scan[:, :400].to(GPU)), guidance=6.0)
    torch.testing.assert_close(got.cpu(), ref, atol=1e-9, rtol=1e-9)


def test_bfloat16_autocast_on_cuda_stays_close_to_float32():
    from lidpm_model.network import LiDPMNet

    torch.manual_seed(2)
    net = LiDPMNet("tiny").to(GPU).eval()
    scan, gt = _scene(4000, seed=5, dtype=torch.float32)
    x = (gt + 0.3 * torch.randn_like(gt)).to(GPU)
    with torch.no_grad():
        cond = net.encode_condition(scan[:, :400].to(GPU))
        ref = net.predict_eps(x, 250, cond, guidance=1.0)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            low = net.predict_eps(x, 250, cond, guidance=1.0)
    assert low.dtype == torch.float32 or low.dtype == torch.bfloat16
    rel = float((low.float() - ref).norm() / ref.norm())
    assert rel < 0.05, rel


def test_training_steps_on_cuda_lower_the_loss_of_a_fixed_scene():
    from lidpm_model.toy import toy_scene
    from lidpm_model.training import TrainConfig, train

    scan, gt = toy_scene(4000, seed=7)
    losses: list[float] = []
    cfg = TrainConfig(preset="tiny", max_steps=30, n_points=4000, n_cond=400, device="cuda", uncond_prob=0.0,
                      checkpoint_every=10_000, augment=False, lr=1e-3)
    result = train(cfg, [(scan, gt)], callback=lambda p: losses.append(p.loss))
    assert result.steps == 30 and all(np.isfinite(losses))
    assert np.mean(losses[-10:]) < np.mean(losses[:10]), losses


def test_refinement_on_cuda_matches_cpu():
    from lidpm_model.refine import RefineNet

    torch.manual_seed(3)
    net = RefineNet("refine-tiny").double().eval()
    _, gt = _scene(3000, seed=9, batch=1)
    with torch.no_grad():
        ref = net(gt)
        got = net.to(GPU)(gt.to(GPU))
    torch.testing.assert_close(got.cpu(), ref, atol=1e-9, rtol=1e-9)


@pytest.mark.skipif(not (UPSTREAM / "SOURCE.md").is_file(), reason="../shared/data/upstream_checkpoints is absent")
def test_upstream_lidpm_fixture_on_cuda_reproduces_minkowski_engine():
    """The fixture's MinkowskiEngine outputs (float32 run of upstream), reproduced on the GPU in float32."""
    import json

    from lidpm_model.checkpoint import load_checkpoint, net_from_checkpoint

    src = UPSTREAM / "lidpm_cr025.ckpt"
    meta = json.loads((UPSTREAM / "lidpm_io.json").read_text())
    with np.load(UPSTREAM / "lidpm_io.npz") as z:
        arrays = {k: z[k] for k in z.files}
    net = net_from_checkpoint(load_checkpoint(src), src).to(GPU).eval()
    with torch.no_grad():
        cond = net.partial_enc(torch.from_numpy(arrays["cond"])[None].to(GPU))
        ordered = cond.with_row_order(torch.from_numpy(arrays["cond_enc_coords"]))
        eps_c, eps_u = net.predict_eps_pair(torch.from_numpy(arrays["x_t"])[None].to(GPU),
                                            torch.from_numpy(arrays["t"]).to(GPU), ordered)
    for got, name, key in ((eps_c, "out_cond", "cond"), (eps_u, "out_uncond", "uncond")):
        tol = meta["max_abs_diff_f32_vs_f64"][key]
        err = float(np.abs(got[0].cpu().numpy() - arrays[f"{name}_f64"]).max())
        assert err <= 3 * tol, (name, err, tol)


def test_complete_batch_on_cuda_is_batch_independent():
    """A scan completed in a batch of two lands where it lands alone (per-scan CUDA generators); the GPU's
    atomic sums make the two runs differ by round-off only."""
    from lidpm_model.toy import toy_scene
    from pipelines.complete import CompleteConfig, ScanInput, complete_batch, default_checkpoint, resolve_refine

    scans = []
    for k in range(2):
        _, gt = toy_scene(2000, seed=11 + k)
        cond = gt.astype(np.float32)
        scans.append(ScanInput(("t", k), f"s{k}", cond, np.tile(cond, (10, 1)), seed=100 + k))
    cfg = CompleteConfig(checkpoint=default_checkpoint(), refine=resolve_refine(None, None), device="cuda",
                         steps=4, postprocess=False)
    both = complete_batch(scans, cfg)
    alone = complete_batch(scans[1:], cfg)[0]
    a, b = both[1].diffusion_points, alone.diffusion_points
    assert a.shape == b.shape == (20_000, 3) and np.isfinite(a).all()
    assert np.mean(np.abs(a - b).max(1) < 1e-3) > 0.99
    assert both[1].points.shape == (120_000, 3)
