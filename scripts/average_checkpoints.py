"""Interpolate the weights of two checkpoints of the same network: ``(1 - w) * A + w * B`` (a weight average),
or (``--mean``) take the plain mean of several: the stages of one run (stochastic weight averaging).

    .venv/bin/python scripts/average_checkpoints.py lidpm_model/resources/tiny_synthetic.pt \
        FT/checkpoints/step_0000400.pt --weight 0.5 -o averaged.pt --note "bundle and its fine-tune, halfway"
    .venv/bin/python scripts/average_checkpoints.py FT/checkpoints/step_000*.pt --mean -o swa.pt

A fine-tune that helps one kind of data and hurts another can keep most of both gains halfway back to where it
started (the two share a starting point, so their weights lie in one basin). Both checkpoints must be of the same
task and network config; every floating-point tensor is interpolated, integer ones (counters) are taken from B.
The result is an inference checkpoint (no optimizer state, as ``bundle_checkpoint.py`` writes) with the last
checkpoint's training config, its step, and a ``provenance`` note that names the weights.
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


def mean(states: list[dict]) -> dict:
    """The plain mean of every floating tensor of several state dicts with the same keys and shapes (accumulated
    in float64); other tensors from the last."""
    last = states[-1]
    if any(s.keys() != last.keys() for s in states):
        raise ValueError("the checkpoints hold different tensors")
    out = {}
    for name, t in last.items():
        if any(s[name].shape != t.shape for s in states):
            raise ValueError(f"{name}: shapes differ")
        out[name] = (torch.stack([s[name].double() for s in states]).mean(0).to(t.dtype)
                     if t.is_floating_point() else t)
    return out


def network(ckpt: dict):
    """A checkpoint's network config with every default filled in (older checkpoints omit some)."""
    if ckpt.get("task") == "refine":
        from lidpm_model.refine import RefineConfig

        return RefineConfig(**ckpt["net_config"])
    return NetConfig(**ckpt["net_config"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", help="A B (with --weight) or two or more (with --mean)")
    ap.add_argument("--weight", type=float, default=None, help="w, in [0, 1]: (1 - w) x A + w x B")
    ap.add_argument("--mean", action="store_true", help="the plain mean of every checkpoint given")
    ap.add_argument("-o", "--out", required=True)
    ap.add_argument("--note", default="", help="provenance: what the checkpoints are")
    args = ap.parse_args()
    paths = args.checkpoints
    if args.mean == (args.weight is not None):
        ap.error("give --weight (two checkpoints) or --mean (two or more)")
    if len(paths) < 2 or (args.weight is not None and len(paths) != 2):
        ap.error(f"{len(paths)} checkpoint(s): --weight takes two, --mean two or more")
    if args.weight is not None and not 0.0 <= args.weight <= 1.0:
        ap.error(f"--weight {args.weight}: must lie in [0, 1]")
    try:
        cks = [load_checkpoint(p, task=TASKS) for p in paths]
    except CheckpointError as exc:
        ap.error(str(exc))
    first = cks[0]
    for path, ck in zip(paths[1:], cks[1:], strict=True):
        if ck.get("task", "diffusion") != first.get("task", "diffusion") or network(ck) != network(first):
            ap.error(f"{paths[0]} and {path}: not the same task and network")
    try:
        weights = (interpolate(first["model"], cks[1]["model"], args.weight) if args.weight is not None
                   else mean([ck["model"] for ck in cks]))
    except ValueError as exc:
        ap.error(f"{', '.join(paths)}: {exc}")
    last = cks[-1]
    out = {k: last[k] for k in KEEP if k in last} | {"model": weights}
    if "init_from" in out["config"]:
        out["config"] = {**out["config"], "init_from": None}
    how = (f"{1 - args.weight:g} x A + {args.weight:g} x B" if args.weight is not None
           else f"mean of {len(cks)} checkpoints (steps {', '.join(str(ck.get('step')) for ck in cks)})")
    out["provenance"] = f"{how}; {args.note}".rstrip("; ")
    path = save_checkpoint(args.out, out)
    print(f"{path}: step {out['step']}, {how}, {path.stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
