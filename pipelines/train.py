"""``lidpm-data train``: the build store's samples fed to the training loop (:mod:`lidpm_model.trainer`) of the
diffusion, the refinement or the one-pass task.

The store (``lidpm_data.store``) holds per scan a ``sample`` stage with ``scan (18000, 3)`` and
``gt (180000, 3)``; :class:`StoreSamples` reads them lazily, one pair per index, so the training loop can
shuffle without loading the whole store. A store behind a URL (``s3://...``) is streamed: each pair is
fetched once and kept in a local cache (``cache``; default ``$LIDPM_CACHE/samples``), keyed by the store and
the sample's record, so a rebuilt sample is fetched again and every later epoch reads local files.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np


class StoreSamples(Sequence):
    """(scan, gt) pairs of the built ``sample`` stage of ``keys`` (``[(sequence, scan index)]``); with
    ``cache`` (a folder), each pair is read from the store once and from the cache afterwards."""

    def __init__(self, store, keys: list[tuple[str, int]], cache: str | Path | None = None):
        self.store = store
        self.keys = list(keys)
        self.cache = None
        if cache is not None:
            from lidpm_data.store import digest_json

            self.cache = Path(cache) / digest_json(store.loc.url)
        self.fetched = 0  # pairs read from the store (not from the cache)

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[override]
        seq, k = self.keys[i]
        if self.cache is None:
            s = self.store.read_samples(seq, k)
            self.fetched += 1
            return s["scan"], s["gt"]
        from lidpm_data.store import digest_json

        rec = self.store.scan_record(seq, k, "sample")
        path = self.cache / f"{seq}_{k:06d}_{digest_json([rec.get('params'), rec.get('inputs')])}.npz"
        if path.is_file():
            try:
                with np.load(path) as z:
                    return z["scan"], z["gt"]
            except (OSError, ValueError, KeyError):
                pass  # a damaged cache file: fetch again
        s = self.store.read_samples(seq, k)
        self.fetched += 1
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.partial.npz")
        np.savez(tmp, scan=s["scan"], gt=s["gt"])
        os.replace(tmp, path)  # concurrent ranks write the same bytes; readers never see a part
        return s["scan"], s["gt"]


def default_sample_cache() -> Path:
    from .build import cache_dir

    return cache_dir() / "samples"


def store_samples(path: str | Path, sequences: list[str] | None = None, storage_options: dict | None = None,
                  cache: str | Path | None = None) -> StoreSamples:
    """The training pairs of a store (local path or URL); :class:`~lidpm_data.errors.DataError` when it has
    none. A remote store gets the default local cache unless ``cache`` is given."""
    from lidpm_data.errors import DataError
    from lidpm_data.formats.kitti import select_sequences
    from lidpm_data.storage import is_url
    from lidpm_data.store import open_store

    st = open_store(path, storage_options=storage_options)
    if sequences is not None:
        select_sequences(st.sequences, sequences, path)
    keys = st.scan_keys(stage="sample", sequences=sequences)
    if not keys:
        raise DataError(st.path, "no built training samples (stage 'sample'); run `lidpm-data build` first")
    if cache is None and is_url(path):
        cache = default_sample_cache()
    return StoreSamples(st, keys, cache)


def training_task(name: str):
    """The :class:`lidpm_model.trainer.Task` of ``--task NAME`` (``diffusion``, ``refine`` or ``onepass``)."""
    if name == "onepass":
        from lidpm_model.onepass import ONEPASS

        return ONEPASS
    if name == "refine":
        from lidpm_model.refine_training import REFINE

        return REFINE
    from lidpm_model.training import DIFFUSION

    return DIFFUSION


def run_training(store: str | Path, out_dir: str | Path, config, resume: bool = False,
                 sequences: list[str] | None = None, callback: Callable | None = None, rerun: str | Path | None = None,
                 storage_options: dict | None = None, cache: str | Path | None = None):
    """Train ``config``'s task (a ``TrainConfig``: the diffusion network; a ``RefineTrainConfig``: the refinement
    network; a ``OnePassTrainConfig``: the one-pass completer) on the store's samples (a local path or URL;
    ``cache``: see :func:`store_samples`); ``rerun`` records loss curves and previews to an .rrd file."""
    samples = store_samples(store, sequences, storage_options, cache)
    with _step_hook(rerun, callback) as on_step:
        return training_task(config.task).train(config, samples, out_dir, resume=resume, callback=on_step)


@contextlib.contextmanager
def _step_hook(rerun: str | Path | None, callback: Callable | None) -> Iterator[Callable]:
    """The ``callback(progress)`` of the training loop: the loss, and the previews of either task, into the rerun
    recording ``rerun`` (opened here and closed after the loop; none without ``rerun``), then the caller's
    ``callback``."""
    rec = None
    if rerun is not None:
        from . import recording

        rec = recording.open_recording(rerun)

    def on_step(p) -> None:
        if rec is not None:
            recording.log_train_step(rec, p.step, p.loss, p.loss if p.mse is None else p.mse, p.reg, p.lr)
            if p.preview is not None:
                log = recording.log_refine_preview if p.task == "refine" else recording.log_train_preview
                log(rec, p.step, p.preview)
        if callback is not None:
            callback(p)

    try:
        yield on_step
    finally:
        if rec is not None:
            recording.close_recording(rec)
