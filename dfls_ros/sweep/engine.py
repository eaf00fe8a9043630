"""Run a campaign on Dask distributed: batches as tasks, rows written as each batch completes.

By default an embedded ``LocalCluster`` (one worker process per core, one thread each, and
one BLAS thread: Dask's nanny sets ``OMP/OPENBLAS/MKL_NUM_THREADS=1`` and each run also holds
:func:`dfls_ros.models._optim.blas_threads` (1)); with ``scheduler`` an existing cluster (its
workers need this package installed; they get every file's text with the tasks).

Robustness comes from Dask and the store: a task whose worker dies is rescheduled by the
scheduler (the client writes a batch's rows only when its result arrives, so nothing is lost
or written twice); a task that fails for good (e.g. ``KilledWorker``) becomes rows with that
error; an interrupted campaign keeps its part files and a restart skips their run keys.
Graph runs (``--graph``) are one run per task, submitted before the offline batches.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dfls_ros.sweep import store
from dfls_ros.sweep.keys import canonical, sha
from dfls_ros.sweep.spec import Campaign
from dfls_ros.sweep.worker import run_batch, settings_columns

__all__ = ["batches", "dask_client", "run_campaign"]


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A Dask client: on ``scheduler`` (``tcp://host:8786``) or on an embedded LocalCluster."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        client = Client(scheduler, timeout="30s")
        try:
            client.wait_for_workers(1, timeout=60)
            yield client
        finally:
            client.close()
        return
    n = int(workers or os.cpu_count() or 1)
    scratch = tempfile.mkdtemp(prefix="dfls-sweep-")  # the workers' scratch space, removed
    try:
        with dask.config.set({"temporary-directory": scratch}), \
                LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                             dashboard_address=None, silence_logs=logging.ERROR,
                             local_directory=scratch) as cluster, Client(cluster) as client:
            client.wait_for_workers(n, timeout=120)
            yield client
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def batches(runs: list[dict[str, Any]], size: int) -> list[list[dict[str, Any]]]:
    """Consecutive batches of ``size`` runs (the last may be shorter)."""
    return [runs[i:i + size] for i in range(0, len(runs), size)]


def auto_batch_size(n_runs: int, n_workers: int) -> int:
    """About 4 batches per worker (load balance at the end), at most 50 runs per task (10^4
    runs -> 200 tasks: the scheduler's ~1 ms per task is then nothing)."""
    return max(1, min(50, math.ceil(n_runs / max(1, 4 * n_workers))))


def _failed_rows(batch: list[dict[str, Any]], exc: BaseException) -> list[dict[str, Any]]:
    err = f"task failed: {type(exc).__name__}: {exc}"
    return [dict(settings_columns(r), error=err, wall_s=None, worker=None) for r in batch]


def run_campaign(campaign: Campaign, out: str | Path, client: Any, batch_size: int | None = None,
                 retry_failed: bool = False, progress: bool = True) -> dict[str, Any]:
    """Run the campaign's runs that are not in ``out``'s table yet; returns a summary dict."""
    from distributed import as_completed
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done = store.done_keys(out, retry_failed=retry_failed)
    todo = [r for r in campaign.runs if r["run_key"] not in done]
    n_workers = max(1, len(client.scheduler_info(n_workers=-1)["workers"]))
    offline = [r for r in todo if r.get("mode", "offline") != "graph"]
    graph = [r for r in todo if r.get("mode", "offline") == "graph"]
    size = int(batch_size or auto_batch_size(len(offline), n_workers))
    # a graph run (dfls-bench, seconds to a minute) is a task of its own, submitted first:
    # the longest tasks start first and the offline batches fill the other workers
    groups = [[g] for g in graph] + batches(offline, size)
    t0 = time.perf_counter()
    futures = {}
    for b in groups:
        key = sha(canonical([r["run_key"] for r in b]))[:16]
        res = {k: campaign.resources[k] for k in
               {r["profile_sha"] for r in b} | {r["ampc_base_sha"] for r in b}
               | {r["plant_params_sha"] for r in b if r["plant_params_sha"]}}
        fut = client.submit(run_batch, b, res, key=f"dfls-sweep-{key}", pure=False)
        futures[fut] = (key, b)
    n_failed = n_done = 0
    bar = tqdm(total=len(todo), unit="run", desc=campaign.name, disable=not progress,
               dynamic_ncols=True)
    try:
        for fut in as_completed(list(futures)):
            key, b = futures.pop(fut)
            try:
                rows = fut.result()
            except Exception as exc:  # the batch failed for good (e.g. KilledWorker)
                rows = _failed_rows(b, exc)
            store.write_part(out, key, rows)
            n_done += len(rows)
            n_failed += sum(r["error"] is not None for r in rows)
            bar.update(len(rows))
            bar.set_postfix(failed=n_failed, refresh=False)
            fut.release()
    finally:
        bar.close()
        if futures:  # interrupted: give the cluster its tasks back, keep the parts written
            client.cancel(list(futures))
    wall = time.perf_counter() - t0
    return {"campaign": campaign.name, "runs": len(campaign.runs),
            "skipped": len(campaign.runs) - len(todo),
            "ran": n_done, "failed": n_failed, "graph_runs": len(graph),
            "tasks": len(groups), "batch_size": size,
            "workers": n_workers, "wall_s": wall}
