"""Spread trial chunks over worker processes on this machine (``--backend processes``).

Each chunk runs the harness's task (``harness.run_chunk_task``, passed in by ``harness.run_trials``)
in a worker with the chunk's own seeds, so the records are the ones a local run writes; the
parent writes each chunk's files as it arrives. Workers are started with ``spawn`` (a forked
copy of a process whose torch thread pool already runs is unsafe); the task uses one torch
thread each (``harness.TASK_THREADS``).
The default number of workers is the number of cores this process may use.
Nothing beyond the standard library is needed (the ``ray`` backend does the same on a
cluster). As with Ray, a worker knows the registry's agents and those of the spec's plugin
modules (imported in the worker); an agent registered by code in the calling process only
(``register_policy`` in a script) is unknown there: put it in a plugin module. A script that
calls ``run_study`` or ``run_trials`` with this backend must do so under ``if __name__ ==
"__main__":`` (spawned workers import the main module).
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def check_workers(workers) -> int:
    """``workers`` as a positive int (``None``: ``default_workers()``); ``ValueError`` otherwise."""
    if workers is None:
        return default_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    return workers


def run_chunks_in_processes(task, spec, chunks, workers: int | None = None):
    """Yield ``(k, records, arrays)`` for every chunk ``(k, first, n)`` of ``chunks``, in the
    order they finish, ``task(spec, k, first, n)`` (a module-level function, so that it pickles)
    computed by up to ``workers`` processes. An error in a chunk is raised
    here (the chunks still queued are cancelled; the finished ones have been yielded)."""
    chunks = list(chunks)
    if not chunks:
        return
    workers = min(check_workers(workers), len(chunks))
    pool = cf.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = {pool.submit(task, spec, k, first, n): k for k, first, n in chunks}
        for f in cf.as_completed(futures):
            records, arrays = f.result()
            yield futures[f], records, arrays
    except KeyboardInterrupt:  # Ctrl-C reaches the workers too, SIGTERM only this process: stop them now
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            proc.terminate()
        raise
    finally:  # finished, failed or interrupted: leave no queued chunk behind
        pool.shutdown(wait=True, cancel_futures=True)
