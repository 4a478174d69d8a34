"""The generic runner of dask graphs: lists of delayed objects computed on one scheduler (a local one, or a
``tcp://`` dask.distributed scheduler), each finished item handed to a callback as it comes. ``build``,
``complete`` and ``generate`` run their stages through it."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

from lidpm_data.errors import DataError

LOCAL_SCHEDULERS = ("auto", "synchronous", "threads", "processes")
#: ``auto`` runs raw and map in threads (numpy releases the GIL; no partial maps to pickle) and crop + sample
#: in processes (fpsample holds the GIL) once at least this many scans are to do (worker start-up ~1-2 s).
AUTO_PROCESSES_MIN = 24


def _reachable(address: str, timeout: float = 5.0) -> None:
    """A DataError unless something listens at the ``tcp://HOST:PORT`` address (checked before any work)."""
    import socket

    host, _, port = address[len("tcp://"):].rstrip("/").rpartition(":")
    if not host or not port.isdigit():
        raise DataError(None, f"--scheduler {address}: expected tcp://HOST:PORT")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise DataError(None, f"--scheduler {address}: cannot reach the dask scheduler "
                              f"({exc.strerror or exc})") from None


class Runner:
    """Runs lists of dask delayed objects on one scheduler, reporting each finished item."""

    def __init__(self, scheduler: str = "synchronous", workers: int | None = None):
        self.scheduler = scheduler
        self.workers = workers
        self.client = None
        if scheduler.startswith("tcp://"):
            _reachable(scheduler)
            try:
                from distributed import Client

                self.client = Client(scheduler, timeout="20s")
            except OSError as exc:
                raise DataError(None, f"--scheduler {scheduler}: cannot reach the dask scheduler ({exc})") from None
        elif scheduler not in LOCAL_SCHEDULERS:
            raise DataError(None, f"--scheduler {scheduler!r}: use one of {', '.join(LOCAL_SCHEDULERS)} or "
                                  "tcp://HOST:PORT (a dask.distributed scheduler)")

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None

    def __enter__(self) -> Runner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def run(self, items: list, on_item: Callable[[int, Any], None] | None = None,
            watch: list[tuple[Any, Callable[[], None]]] | None = None, gil_bound: bool = False,
            keep: bool = True) -> list:
        """Compute ``items``; ``on_item(k, result)`` as each finishes; for each ``(delayed, callback)`` in
        ``watch`` (intermediate tasks of the same graphs) the callback runs when that task finishes.
        ``gil_bound``: the tasks hold the GIL much of the time (fpsample), so ``auto`` runs them in processes
        when there are enough of them to pay for the workers' start-up. ``keep=False``: the results are only
        handed to ``on_item`` (dict results are emptied after it, so the scheduler, which holds every output
        until the end, keeps nothing of them) and the list returned holds None."""
        if not items:
            return []
        watch = watch or []
        if self.client is not None:
            return self._run_distributed(items, on_item, watch, keep)
        import dask
        from dask.callbacks import Callback

        index = {d.key: k for k, d in enumerate(items)}
        hooks = {d.key: cb for d, cb in watch}

        def posttask(key, result, dsk, state, worker_id):
            if key in hooks:
                hooks[key]()
            if on_item is not None and key in index:
                on_item(index[key], result)
                if not keep and isinstance(result, dict):
                    result.clear()  # handed over: the scheduler's reference to it holds nothing now

        scheduler = self.scheduler
        if scheduler == "auto":
            many = gil_bound and len(items) >= AUTO_PROCESSES_MIN and (self.workers or os.cpu_count() or 1) > 1
            scheduler = "processes" if many else "threads"
        kw = {} if self.workers is None or scheduler == "synchronous" else {"num_workers": self.workers}
        pool = None
        if scheduler == "processes":
            from .workers import process_pool

            kw["chunksize"] = 1  # dask batches 6 tasks per dispatch by default: 4 long tasks ran in one process
            kw.pop("num_workers", None)
            pool = kw["pool"] = process_pool(self.workers)  # its workers die with this process (kill -9)
        try:
            with Callback(posttask=posttask):
                out = list(dask.compute(*items, scheduler=scheduler, **kw))
            return out if keep else [None] * len(out)
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)

    def _run_distributed(self, items, on_item, watch, keep: bool = True) -> list:
        from distributed import as_completed

        futures = self.client.compute(list(items) + [d for d, _ in watch])
        main, side = futures[:len(items)], futures[len(items):]
        index = {f.key: k for k, f in enumerate(main)}
        hooks = {f.key: cb for f, (_, cb) in zip(side, watch, strict=True)}
        results: list = [None] * len(items)
        for fut in as_completed(futures):
            if fut.key in hooks:
                hooks.pop(fut.key)()
                fut.release()  # the reduction keeps what it still needs; we hold nothing
                continue
            k = index[fut.key]
            result = fut.result()
            if on_item is not None:
                on_item(k, result)
            if keep:
                results[k] = result
            else:
                fut.release()
        return results
