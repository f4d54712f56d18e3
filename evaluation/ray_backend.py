"""Spread trial chunks over a Ray cluster (extra ``ray``).

Each chunk becomes one Ray task running ``harness.run_chunk`` with the chunk's own seed, so
the records are the ones a local run writes. Connect to a cluster with ``ray.init(address=...)``
before calling; without it Ray starts a local one.
"""
from __future__ import annotations


def run_chunks_on_ray(spec, chunks):
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the installation
        raise ImportError("the ray backend needs ray: pip install 'bayes-inverse-games[ray]'") from e
    from .harness import run_chunk

    if not ray.is_initialized():
        ray.init(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(run_chunk)
    futures = {remote.remote(spec, k, first, n): k for k, first, n in chunks}
    pending = list(futures)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        for f in done:
            records, arrays = ray.get(f)
            yield futures[f], records, arrays
