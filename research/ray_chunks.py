"""Ray backend throughput: chunks/s of the evaluation harness with 1 and 2 local Ray workers.

GT on the intersection, ``--trials`` trials in chunks of ``--chunk-size`` (default 8 chunks of
16), run by the local backend (one process) and by Ray with ``num_cpus`` = 1 and 2 (one torch
thread per worker task); each run writes into its own temporary folder. Wall times include
Ray's start-up. The last line is one JSON object.

    python research/ray_chunks.py
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time

import torch
from bayes_inverse.evaluation.harness import TrialSpec, run_trials


def timed(spec: TrialSpec, backend: str) -> float:
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        run_trials(spec, d, backend=backend, progress=False)
        return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=128)
    ap.add_argument("--chunk-size", type=int, default=16)
    args = ap.parse_args()
    import ray

    torch.set_num_threads(1)
    spec = TrialSpec("intersection", "GT", args.trials, 0, args.chunk_size)
    chunks = len(spec.chunks)
    out = {"trials": args.trials, "chunks": chunks, "local_seconds": timed(spec, "local")}
    for workers in (1, 2):
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        out[f"ray_{workers}_seconds"] = timed(spec, "ray")
        ray.shutdown()
    for k in ("local", "ray_1", "ray_2"):
        out[f"{k}_chunks_per_s"] = chunks / out[f"{k}_seconds"]
        print(f"{k}: {out[f'{k}_seconds']:.1f} s, {out[f'{k}_chunks_per_s']:.3f} chunks/s", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
