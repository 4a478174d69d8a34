"""``lidpm-data train``: the build store's samples fed to the training loop (:mod:`lidpm_model.trainer`) of the
diffusion, the refinement or the one-pass task.

The store (``lidpm_data.store``) holds per scan a ``sample`` stage with ``scan (18000, 3)`` and
``gt (180000, 3)``; :class:`StoreSamples` reads them lazily, one pair per index, so the training loop can
shuffle without loading the whole store. A store behind a URL (``s3://...``) is streamed: each pair is
fetched once and kept in a local cache (``cache``; default ``$LIDPM_CACHE/samples``), keyed by the store and
the sample's record, so a rebuilt sample is fetched again and every later epoch reads local files.

Several stores train together (:func:`training_samples`: a synthetic world beside a real drive's label-free
store, say), each with its own scan selection; the run folder's ``data.yaml`` records which scans of which
store were training samples, so a held-out scan can be checked to be out of training.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np


class StoreSamples(Sequence):
    """(scan, gt) pairs of the built ``sample`` stage of ``keys`` (``[(sequence, scan index)]``); with
    ``cache`` (a folder), each pair is read from the store once and from the cache afterwards. With ``run``,
    (scan, gt, completion) triples: the third the run's stored diffusion output of the scan (never cached)."""

    def __init__(self, store, keys: list[tuple[str, int]], cache: str | Path | None = None, run: str | None = None):
        self.store = store
        self.keys = list(keys)
        self.run = run
        self.cache = None
        if cache is not None:
            from lidpm_data.store import digest_json

            self.cache = Path(cache) / digest_json(store.loc.url)
        self.fetched = 0  # pairs read from the store (not from the cache)

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, i: int) -> tuple[np.ndarray, ...]:  # type: ignore[override]
        pair = self._pair(i)
        if self.run is None:
            return pair
        return (*pair, self.store.read_run(self.run, *self.keys[i], stage="diffusion"))

    def _pair(self, i: int) -> tuple[np.ndarray, np.ndarray]:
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


class JoinedSamples(Sequence):
    """The samples of several :class:`StoreSamples` one after the other (index ``i`` of the join is sample
    ``i - offset`` of the part it falls in)."""

    def __init__(self, parts: list[StoreSamples]):
        self.parts = list(parts)
        self.starts = np.cumsum([0] + [len(p) for p in self.parts])

    def __len__(self) -> int:
        return int(self.starts[-1])

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[override]
        if not 0 <= i < len(self):
            raise IndexError(i)
        j = int(np.searchsorted(self.starts, i, side="right")) - 1
        return self.parts[j][i - int(self.starts[j])]


def default_sample_cache() -> Path:
    from .build import cache_dir

    return cache_dir() / "samples"


def store_samples(path: str | Path, sequences: list[str] | None = None, storage_options: dict | None = None,
                  cache: str | Path | None = None, scans: set[int] | None = None,
                  run: str | None = None) -> StoreSamples:
    """The training pairs of a store (local path or URL), only the scan indices ``scans`` when given (in every
    selected sequence); :class:`~lidpm_data.errors.DataError` when it has none, or none of ``scans``. A remote
    store gets the default local cache unless ``cache`` is given. ``run``: triples with the run's completions,
    which every selected scan must have."""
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
    if scans is not None:
        from .complete import select_store_scans

        keys = select_store_scans(st, sequences, scans)
    if cache is None and is_url(path):
        cache = default_sample_cache()
    if run is not None:
        st.run_config(run)  # one line naming the store and its runs when there is no such run
        done = set(st.run_keys(run))
        missing = [k for k in keys if k not in done]
        if missing:
            seq, i = missing[0]
            raise DataError(st.path, f"run {run!r} has no completion of {len(missing)} of the {len(keys)} training "
                                     f"scans (the first: {seq}/{i:06d}); complete them first "
                                     f"(lidpm-data complete STORE --run {run} --refine none)")
    return StoreSamples(st, keys, cache, run)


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


def training_samples(stores: list[str | Path], sequences: list[str] | None = None,
                     scans: list[set[int] | None] | None = None, storage_options: dict | None = None,
                     cache: str | Path | None = None, run: str | None = None) -> JoinedSamples:
    """The samples of every store in ``stores``, joined in that order; ``scans[i]`` selects the scan indices of
    store ``i`` (None: all of them; one selection for several stores applies to each); ``sequences`` applies to
    every store; ``run``: each store's run of that name adds its completions (:func:`store_samples`)."""
    from lidpm_data.errors import DataError

    if not stores:
        raise DataError(None, "no training store given")
    if scans is None:
        scans = [None] * len(stores)
    elif len(scans) == 1:
        scans = list(scans) * len(stores)
    elif len(scans) != len(stores):
        raise DataError(None, f"--scans given {len(scans)} times for {len(stores)} stores: give it once (for "
                              "every store) or once per store, in the stores' order ('all' for every scan)")
    return JoinedSamples([store_samples(s, sequences, storage_options, cache, sel, run)
                          for s, sel in zip(stores, scans, strict=True)])


def scan_ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2,5,7-8' (sorted, duplicates dropped)."""
    out: list[str] = []
    for i in sorted(set(indices)):
        if out and out[-1].split("-")[-1] == str(i - 1):
            out[-1] = f"{out[-1].split('-')[0]}-{i}"
        else:
            out.append(str(i))
    return ",".join(out)


def data_record(samples: JoinedSamples) -> dict:
    """What ``RUN/data.yaml`` says: per store (as given), per sequence, the scan indices it trained on."""
    stores = []
    for part in samples.parts:
        seqs: dict[str, list[int]] = {}
        for seq, k in part.keys:
            seqs.setdefault(seq, []).append(k)
        stores.append({"store": str(part.store.loc.url), "samples": len(part),
                       "scans": {seq: scan_ranges(ks) for seq, ks in seqs.items()}})
    return {"samples": len(samples), "stores": stores}


def write_data_record(out_dir: str | Path, samples: JoinedSamples, resume: bool) -> None:
    """``out_dir/data.yaml`` (:func:`data_record`); a resumed run adds its data under ``resumed`` when it
    differs from what the run trained on so far."""
    import yaml

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "data.yaml"
    rec = data_record(samples)
    if resume and path.is_file():
        old = yaml.safe_load(path.read_text()) or {}
        if {k: old.get(k) for k in rec} == rec:
            return
        rec = {**old, "resumed": [*old.get("resumed", []), rec]}
    tmp = out / f".data.yaml.tmp{os.getpid()}"
    tmp.write_text(yaml.safe_dump(rec, sort_keys=False))
    os.replace(tmp, path)


def run_training(store: str | Path | list[str | Path], out_dir: str | Path, config, resume: bool = False,
                 sequences: list[str] | None = None, callback: Callable | None = None, rerun: str | Path | None = None,
                 storage_options: dict | None = None, cache: str | Path | None = None,
                 scans: list[set[int] | None] | None = None):
    """Train ``config``'s task (a ``TrainConfig``: the diffusion network; a ``RefineTrainConfig``: the refinement
    network; a ``OnePassTrainConfig``: the one-pass completer) on the samples of a store or of several (local
    paths or URLs; ``scans``: per-store selections, see :func:`training_samples`; ``cache``: see
    :func:`store_samples`); ``rerun`` records loss curves and previews to an .rrd file. The run folder's
    ``data.yaml`` lists the scans trained on."""
    stores = list(store) if isinstance(store, (list, tuple)) else [store]
    samples = training_samples(stores, sequences, scans, storage_options, cache,
                               input_run(config, out_dir, resume))
    if int(os.environ.get("RANK", "0")) == 0:
        write_data_record(out_dir, samples, resume)
    with _step_hook(rerun, callback) as on_step:
        return training_task(config.task).train(config, samples, out_dir, resume=resume, callback=on_step)


def input_run(config, out_dir: str | Path, resume: bool | str | Path) -> str | None:
    """The run whose completions the refinement network trains on: the config's ``input_run``, or a resumed run's
    own (its checkpoint's config is the one the loop continues with; an explicit other one is refused there)."""
    if "input_run" not in type(config).model_fields:
        return None
    if not resume or "input_run" in config.model_fields_set:
        return config.input_run
    from lidpm_model.checkpoint import load_checkpoint
    from lidpm_model.trainer import run_checkpoint

    path = Path(resume) if not isinstance(resume, bool) else run_checkpoint(Path(out_dir))
    return load_checkpoint(path, task=config.task)["config"].get("input_run")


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
