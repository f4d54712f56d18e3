"""Spread trial chunks over a Ray cluster (extra ``ray``).

Each chunk becomes one Ray task running the harness's task (``harness.run_chunk_task``, passed in
by ``harness.run_trials``) with the chunk's own seed, so the records are the ones a local run writes. A task uses one torch thread
(``torch.set_num_threads(1)`` at its start): Ray runs one task per CPU, and several tasks
each with torch's default of one thread per core oversubscribe the cores (on 2 cores, several
such processes ran 12x slower instead of about 3x). Connect to a cluster with
``connect(address)`` (``ray.init(address=...)``) before calling; without it Ray starts a local one. The spec's
plugin modules are imported in the workers before the agent is made.
"""
from __future__ import annotations


def _ray():
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the installation
        raise ImportError("the ray backend needs ray: pip install 'bayes-inverse-games[ray]'") from e
    return ray


def connect(address: str) -> None:
    """Join the Ray cluster at ``address`` (``"auto"``, ``"ray://host:10001"``, ...)."""
    if not address:
        raise ValueError("a Ray address must be a non-empty string")
    _ray().init(address=address, ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)


def run_chunks_on_ray(task, spec, chunks):
    """As ``process_backend.run_chunks_in_processes``, each chunk ``task(spec, k, first, n)`` a Ray task."""
    ray = _ray()

    if not ray.is_initialized():
        ray.init(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(task)
    futures = {remote.remote(spec, k, first, n): k for k, first, n in chunks}
    pending = list(futures)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for f in done:
                records, arrays = ray.get(f)
                yield futures[f], records, arrays
    finally:  # interrupted (Ctrl-C, an error writing a chunk): leave no tasks running
        for f in pending:
            try:
                ray.cancel(f)
            except Exception:
                pass
