"""Make the bundled checkpoint: a training checkpoint without optimizer/RNG state (inference only).

    .venv/bin/python scripts/bundle_checkpoint.py RUN/checkpoints/last.pt lidpm_model/resources/tiny_synthetic.pt \
        --note "trained on the synthetic world only: ..."

The result still loads with ``lidpm_model.checkpoint.load_checkpoint`` (format, config, weights, step) and
carries a ``provenance`` string; its weights are float32. A refinement checkpoint (``train --task refine``)
stays one (``task: refine``; the bundled ``refine_tiny_synthetic.pt``), and so does a one-pass completer
(``train --task onepass``, ``task: onepass``; the bundled ``onepass_tiny_synthetic.pt``).
"""

from __future__ import annotations

import argparse

from lidpm_model.checkpoint import load_checkpoint, save_checkpoint
from lidpm_model.errors import CheckpointError

KEEP = ("format", "version", "task", "config", "net_config", "model", "step", "epoch", "world_size")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--note", default="", help="provenance: data, command, steps")
    args = ap.parse_args()
    try:
        ckpt = load_checkpoint(args.src, task=("diffusion", "refine", "onepass"))
    except CheckpointError as exc:
        raise SystemExit(str(exc)) from None
    out = {k: ckpt[k] for k in KEEP if k in ckpt}
    if "init_from" in out["config"]:
        # a fine-tuned run names the checkpoint it started from by a path of the training machine: the note
        # carries the history instead
        out["config"] = {**out["config"], "init_from": None}
    out["provenance"] = args.note
    path = save_checkpoint(args.dst, out)
    print(f"{path}: step {out['step']}, {path.stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
