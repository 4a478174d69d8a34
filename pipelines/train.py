"""``lidpm-data train``: the build store's samples fed to :func:`lidpm_model.training.train`.

The store (``lidpm_data.store``) holds per scan a ``sample`` stage with ``scan (18000, 3)`` and
``gt (180000, 3)``; :class:`StoreSamples` reads them lazily, one pair per index, so the training loop can
shuffle without loading the whole store.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np


class StoreSamples(Sequence):
    """(scan, gt) pairs of the built ``sample`` stage of ``keys`` (``[(sequence, scan index)]``)."""

    def __init__(self, store, keys: list[tuple[str, int]]):
        self.store = store
        self.keys = list(keys)

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[override]
        s = self.store.read_samples(*self.keys[i])
        return s["scan"], s["gt"]


def store_samples(path: str | Path, sequences: list[str] | None = None) -> StoreSamples:
    """The training pairs of a store; :class:`~lidpm_data.errors.DataError` when it has none."""
    from lidpm_data.errors import DataError
    from lidpm_data.kitti import select_sequences
    from lidpm_data.store import open_store

    st = open_store(path)
    if sequences is not None:
        select_sequences(st.sequences, sequences, path)
    keys = st.scan_keys(stage="sample", sequences=sequences)
    if not keys:
        raise DataError(path, "no built training samples (stage 'sample'); run `lidpm-data build` first")
    return StoreSamples(st, keys)


def run_training(store: str | Path, out_dir: str | Path, config, resume: bool = False,
                 sequences: list[str] | None = None, callback: Callable | None = None, rerun: str | Path | None = None):
    """Train on the store's samples; ``rerun`` records loss curves and previews to an .rrd file."""
    from lidpm_model.training import train

    samples = store_samples(store, sequences)
    rec = None
    if rerun is not None:
        from . import recording

        rec = recording.open_recording(rerun)

    def on_step(p) -> None:
        if rec is not None:
            from . import recording

            recording.log_train_step(rec, p.step, p.loss, p.mse, p.reg, p.lr)
            if p.preview is not None:
                recording.log_train_preview(rec, p.step, p.preview)
        if callback is not None:
            callback(p)

    try:
        return train(config, samples, out_dir, resume=resume, callback=on_step)
    finally:
        if rec is not None:
            from . import recording

            recording.close_recording(rec)


def run_refine_training(store: str | Path, out_dir: str | Path, config, resume: bool = False,
                        sequences: list[str] | None = None, callback: Callable | None = None,
                        rerun: str | Path | None = None):
    """Train the refinement network on the store's samples; ``rerun`` records the loss and previews."""
    from lidpm_model.refine_training import train_refine

    samples = store_samples(store, sequences)
    rec = None
    if rerun is not None:
        from . import recording

        rec = recording.open_recording(rerun)

    def on_step(p) -> None:
        if rec is not None:
            from . import recording

            recording.log_train_step(rec, p.step, p.loss, p.loss, None, p.lr)
            if p.preview is not None:
                recording.log_refine_preview(rec, p.step, p.preview)
        if callback is not None:
            callback(p)

    try:
        return train_refine(config, samples, out_dir, resume=resume, callback=on_step)
    finally:
        if rec is not None:
            from . import recording

            recording.close_recording(rec)
