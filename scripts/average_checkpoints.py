"""Interpolate the weights of two checkpoints of the same network: ``(1 - w) * A + w * B`` (a weight average).

    .venv/bin/python scripts/average_checkpoints.py lidpm_model/resources/tiny_synthetic.pt \
        FT/checkpoints/step_0000400.pt --weight 0.5 -o averaged.pt --note "bundle and its fine-tune, halfway"

A fine-tune that helps one kind of data and hurts another can keep most of both gains halfway back to where it
started (the two share a starting point, so their weights lie in one basin). Both checkpoints must be of the same
task and network config; every floating-point tensor is interpolated, integer ones (counters) are taken from B.
The result is an inference checkpoint (no optimizer state, as ``bundle_checkpoint.py`` writes) with B's
training config, its step, and a ``provenance`` note that names the weight.
"""

from __future__ import annotations

import argparse

import torch

from lidpm_model.checkpoint import load_checkpoint, save_checkpoint
from lidpm_model.errors import CheckpointError
from lidpm_model.network import NetConfig

KEEP = ("format", "version", "task", "config", "net_config", "model", "step", "epoch", "world_size")
TASKS = ("diffusion", "refine", "onepass")


def interpolate(a: dict, b: dict, weight: float) -> dict:
    """``(1 - weight) * a + weight * b`` for every floating tensor of two state dicts with the same keys and
    shapes; other tensors from ``b``."""
    if a.keys() != b.keys():
        raise ValueError(f"the checkpoints hold different tensors: {sorted(a.keys() ^ b.keys())[:5]}")
    out = {}
    for name, tb in b.items():
        ta = a[name]
        if ta.shape != tb.shape:
            raise ValueError(f"{name}: shape {tuple(ta.shape)} against {tuple(tb.shape)}")
        out[name] = torch.lerp(ta.float(), tb.float(), weight).to(tb.dtype) if tb.is_floating_point() else tb
    return out


def network(ckpt: dict):
    """A checkpoint's network config with every default filled in (older checkpoints omit some)."""
    if ckpt.get("task") == "refine":
        from lidpm_model.refine import RefineConfig

        return RefineConfig(**ckpt["net_config"])
    return NetConfig(**ckpt["net_config"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="checkpoint A (weight 1 - w)")
    ap.add_argument("b", help="checkpoint B (weight w)")
    ap.add_argument("--weight", type=float, required=True, help="w, in [0, 1]")
    ap.add_argument("-o", "--out", required=True)
    ap.add_argument("--note", default="", help="provenance: what A and B are")
    args = ap.parse_args()
    if not 0.0 <= args.weight <= 1.0:
        raise SystemExit(f"--weight {args.weight}: must lie in [0, 1]")
    try:
        ca = load_checkpoint(args.a, task=TASKS)
        cb = load_checkpoint(args.b, task=TASKS)
    except CheckpointError as exc:
        raise SystemExit(str(exc)) from None
    if ca.get("task", "diffusion") != cb.get("task", "diffusion") or network(ca) != network(cb):
        raise SystemExit(f"{args.a} and {args.b}: not the same task and network")
    try:
        weights = interpolate(ca["model"], cb["model"], args.weight)
    except ValueError as exc:
        raise SystemExit(f"{args.a} and {args.b}: {exc}") from None
    out = {k: cb[k] for k in KEEP if k in cb} | {"model": weights}
    if "init_from" in out["config"]:
        out["config"] = {**out["config"], "init_from": None}
    out["provenance"] = f"{1 - args.weight:g} x A + {args.weight:g} x B; {args.note}".rstrip("; ")
    path = save_checkpoint(args.out, out)
    print(f"{path}: step {out['step']}, weight {args.weight:g}, {path.stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
