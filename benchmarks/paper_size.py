"""The paper network at the size of a real guided step: the scan, the step's input, untrained checkpoints of
the released sizes, and the sparse layers' rates against a dense matmul of the same shape.

Shared by ``bench_gpu.py``, ``bench_profile.py`` and ``bench_upstream.py``. The input is what a guided
DPM-Solver step at t = 299 sees: the start cloud of a real scan (FPS(scan ∪ disc) × 10) noised to t = 299,
voxelized at 5 cm, so every coordinate set and kernel map has the paper step's size. Speed does not depend on
the weights, so untrained networks of the released sizes cost what the imported official files cost.

For every stride the paper network works at, and every width it uses there, one 3x3x3 submanifold layer
C -> C is timed, and so is a dense ``[pairs, C] @ [C, C]`` product (the FLOPs of the layer without its gathers and
scatters: the rate a gather-GEMM-scatter layer can at best reach on this device). The stride-2 down and up
layers between the strides are timed too. FLOPs = 2 · pairs · C_in · C_out (pairs include the centre; a stride-2
layer has one pair per fine voxel: the FLOPs it needs, whatever form computes it).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import torch

SCAN = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "LiDiff" / "lidiff" / "Datasets" / "test" / \
    "000123.ply"
#: widths of the paper network (cs = 32, 32, 64, 128, 256, 256, 128, 96, 96) at each stride: encoder, decoder
PAPER_WIDTHS = {1: (32, 96), 2: (32, 96), 4: (64, 128), 8: (128, 256), 16: (256,)}
#: (stride, C_in, C_out) of the paper's stride-2 convolutions (ConvBlock cs[k] -> cs[k]) and transposed ones
PAPER_DOWN = ((1, 32, 32), (2, 32, 32), (4, 64, 64), (8, 128, 128))
PAPER_UP = ((16, 256, 256), (8, 256, 128), (4, 128, 96), (2, 96, 96))


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def clock(device: torch.device):
    """The clock of a timing on ``device``: process CPU time on the CPU (the work itself, whatever else runs on
    a shared machine; run torch on one thread), wall-clock time after a synchronization on a GPU."""
    return time.perf_counter if device.type == "cuda" else time.process_time


def timed(fn, device: torch.device, repeats: int, warmup: int = 1) -> float:
    """Median seconds of ``repeats`` calls after ``warmup`` calls (:func:`clock`)."""
    now = clock(device)
    for _ in range(warmup):
        fn()
    sync(device)
    ts = []
    for _ in range(repeats):
        t0 = now()
        fn()
        sync(device)
        ts.append(now() - t0)
    return statistics.median(ts)


def load_scan(path: Path | None = None) -> tuple[np.ndarray, str]:
    """A real scan (LiDiff's test scan ``000123.ply``, 125,773 points; or ``path``: .npy or any cloud file) or,
    when absent, a synthetic street of about 120K points."""
    path = SCAN if path is None else Path(path)
    if path.suffix == ".npy" and path.is_file():
        return np.load(path).astype(np.float32)[:, :3], path.name
    if path.is_file():
        from lidpm_data.formats.pointio import read_cloud

        return np.asarray(read_cloud(path).xyz, np.float32), path.name
    return synthetic_scan(), "synthetic HDL-64E scan"


def synthetic_scan(seed: int = 3) -> np.ndarray:
    """One ~120K-point HDL-64E scan of a small synthetic world (lidpm_data.synth), lidar frame."""
    import tempfile

    from lidpm_data.formats import kitti
    from lidpm_data.synth import SynthConfig, generate_world

    with tempfile.TemporaryDirectory() as tmp:
        root = generate_world(Path(tmp), SynthConfig(sequences=["00"], n_scans=1, seed=seed))
        return np.asarray(kitti.open_sequence(root, "00").read(0)[0][:, :3], np.float32)


def paper_checkpoint(folder: Path, norm: str = "instance", formulation: str = "lidpm", preset: str = "paper") -> str:
    """An untrained diffusion checkpoint of the paper preset (32.7 M parameters; or ``preset``) in ``folder``."""
    from lidpm_model.checkpoint import save_checkpoint
    from lidpm_model.network import PRESETS, LiDPMNet
    from lidpm_model.training import TrainConfig

    torch.manual_seed(0)
    net = LiDPMNet(PRESETS[preset].model_copy(update={"norm": norm})).eval()
    tc = TrainConfig(preset=preset, formulation=formulation).resolved()
    path = Path(folder) / f"{preset}_{norm}.pt"
    save_checkpoint(path, {"format": "lidpm-train-checkpoint", "version": 1, "config": tc.model_dump(),
                           "net_config": net.config.model_dump(), "model": net.state_dict(), "step": 0})
    return str(path)


def paper_refine_checkpoint(folder: Path, preset: str = "paper") -> str:
    """An untrained refinement checkpoint of LiDiff's size (refine-paper, 21.7 M parameters; or
    ``refine-<preset>``) in ``folder``."""
    from lidpm_model.checkpoint import FORMAT, VERSION, save_checkpoint
    from lidpm_model.refine import RefineNet
    from lidpm_model.refine_training import TASK, RefineTrainConfig

    torch.manual_seed(0)
    net = RefineNet(f"refine-{preset}")
    path = Path(folder) / f"refine_{preset}.pt"
    save_checkpoint(path, {"format": FORMAT, "version": VERSION, "task": TASK,
                           "config": RefineTrainConfig(preset=f"refine-{preset}").model_dump(mode="json"),
                           "net_config": net.config.model_dump(mode="json"), "model": net.state_dict(), "step": 0})
    return str(path)


def step_input(scan: np.ndarray, n_cond: int, device: torch.device, seed: int = 0):
    """(condition [1, n_cond, 3], x_t at t = 299 [1, 10 n_cond, 3]) of a scan, as ``complete`` prepares them."""
    from lidpm_model.diffusion import q_sample
    from pipelines.complete import CompleteConfig, prepare_points

    cfg = CompleteConfig(checkpoint="-", n_cond=n_cond)
    cond, start = prepare_points(scan, cfg, n_cond, np.random.default_rng(seed))
    x0 = torch.from_numpy(start)[None].to(device)
    g = torch.Generator(device=device).manual_seed(seed)
    x_t = q_sample(x0, torch.tensor([299], device=device), torch.randn(x0.shape, generator=g, device=device))
    return torch.from_numpy(cond)[None].to(device), x_t


def layer_rows(x_t: torch.Tensor, device: torch.device, repeats: int = 3, cr: float = 1.0, pkg=None,
               kinds: tuple[str, ...] = ("subm", "down", "up")) -> list[dict]:
    """Timings of the paper's layers (widths times ``cr``; of ``kinds``) on the coordinate sets of ``x_t`` (see
    the module docstring); ``pkg``: another copy of the ``lidpm_model`` package (an older revision, say)."""
    import importlib

    name = "lidpm_model" if pkg is None else pkg.__name__
    conv_mod, sparse_mod = (importlib.import_module(f"{name}.{m}") for m in ("conv", "sparse"))
    StridedConv3d, SubmanifoldConv3d, TransposedConv3d = (  # noqa: N806
        conv_mod.StridedConv3d, conv_mod.SubmanifoldConv3d, conv_mod.TransposedConv3d)
    SparseTensor, voxelize = sparse_mod.SparseTensor, sparse_mod.voxelize  # noqa: N806

    def scaled(*cs: int) -> tuple[int, ...]:
        return tuple(int(cr * c) for c in cs)

    widths = {s: scaled(*cs) for s, cs in PAPER_WIDTHS.items()} if "subm" in kinds else {}
    down = [(s, *scaled(ci, co)) for s, ci, co in PAPER_DOWN] if "down" in kinds else []
    up = [(s, *scaled(ci, co)) for s, ci, co in PAPER_UP] if "up" in kinds else []

    x, _ = voxelize(x_t)
    m = x.manager
    rows = []
    torch.manual_seed(0)
    with torch.no_grad():
        for s, cs in widths.items():
            n = m.count(s)

            def build(s=s):
                fresh, _ = voxelize(x_t)
                fresh.manager.coords(s)
                sync(device)
                t0 = clock(device)()
                fresh.manager.submanifold_map(s)
                sync(device)
                return clock(device)() - t0

            t_map = statistics.median(build() for _ in range(max(1, repeats)))
            pairs = m.submanifold_map(s).n_pairs()
            for c in cs:
                conv = SubmanifoldConv3d(c, c).to(device)
                h = SparseTensor(torch.randn(n, c, device=device), s, m)
                a, w = torch.randn(pairs, c, device=device), torch.randn(c, c, device=device)
                t_conv = timed(lambda conv=conv, h=h: conv(h), device, repeats)
                t_dense = timed(lambda a=a, w=w: a @ w, device, repeats)
                flops = 2.0 * pairs * c * c
                rows.append({"layer": f"subm 3x3x3 {c}->{c}", "stride": s, "voxels": n, "pairs": pairs,
                             "map_s": t_map, "seconds": t_conv, "gflops": flops / t_conv / 1e9,
                             "dense_seconds": t_dense, "dense_gflops": flops / t_dense / 1e9})
        for s, ci, co in down:
            conv = StridedConv3d(ci, co).to(device)
            h = SparseTensor(torch.randn(m.count(s), ci, device=device), s, m)
            t_conv = timed(lambda conv=conv, h=h: conv(h), device, repeats)
            flops = 2.0 * m.count(s) * ci * co
            rows.append({"layer": f"down 2x2x2 {ci}->{co}", "stride": s, "voxels": m.count(s), "pairs": m.count(s),
                         "seconds": t_conv, "gflops": flops / t_conv / 1e9})
        for s, ci, co in up:
            conv = TransposedConv3d(ci, co).to(device)
            h = SparseTensor(torch.randn(m.count(s), ci, device=device), s, m)
            t_conv = timed(lambda conv=conv, h=h: conv(h), device, repeats)
            fine = m.count(s // 2)
            flops = 2.0 * fine * ci * co  # the children present (a dense form computes all 8 slots)
            rows.append({"layer": f"up 2x2x2 {ci}->{co}", "stride": s, "voxels": fine, "pairs": fine,
                         "seconds": t_conv, "gflops": flops / t_conv / 1e9})
    return rows


def print_layer_rows(rows: list[dict]) -> None:
    print("| layer | stride | voxels | pairs / voxel | kernel map | layer | GFLOP/s | dense matmul GFLOP/s | "
          "layer / dense |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        dense = r.get("dense_gflops")
        cells = [r["layer"], str(r["stride"]), f"{r['voxels']:,}", f"{r['pairs'] / r['voxels']:.1f}",
                 f"{1e3 * r['map_s']:.1f} ms" if "map_s" in r else "-", f"{1e3 * r['seconds']:.1f} ms",
                 f"{r['gflops']:.1f}", f"{dense:.1f}" if dense else "-",
                 f"{r['gflops'] / dense:.2f}" if dense else "-"]
        print("| " + " | ".join(cells) + " |", flush=True)
