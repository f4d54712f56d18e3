"""Evaluation benchmark: wall time of the README's quick run and of the full study.

Runs the study of ``evaluate.py`` into a temporary folder (or ``--out``) and reports the
total wall time and the seconds per agent; ``--full`` runs the paper's 1500 trials x six
agents (53 min here with ``--backend processes --workers 2``, about twice that in one process;
docs/benchmarks.md), the default is the quick run (24 trials); ``--trials`` and
``--agents`` pick another size, ``--profile`` a profile and ``--compile`` the solver's compiled
kernels (``evaluate.py --compile``), ``--backend processes [--workers N]`` worker processes
on this machine (``evaluate.py --backend processes``). The last line is one JSON object.

    python benchmarks/evaluate.py [--full] [--backend processes] [--out runs/bench_eval]
    python benchmarks/evaluate.py --agents R-MLE --trials 64 [--compile]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from bayes_inverse.agents import PAPER_AGENTS
from bayes_inverse.evaluation.study import EvalConfig, run_study

from bayes_inverse.cli import non_negative_int, positive_int


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--out", default=None)
    ap.add_argument("--seed", type=non_negative_int, default=0)
    ap.add_argument("--trials", type=positive_int, default=None, help="trials per agent (default: 24, 1500 with --full)")
    ap.add_argument("--agents", nargs="+", default=list(PAPER_AGENTS))
    ap.add_argument("--profile", default="default")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--backend", default="local", choices=["local", "processes"])
    ap.add_argument("--workers", type=positive_int, default=None, help="with --backend processes (default: one per core)")
    args = ap.parse_args()
    trials = args.trials if args.trials is not None else (1500 if args.full else 24)
    cfg = EvalConfig(agents=tuple(args.agents), trials=trials, seed=args.seed, chunk_size=min(trials, 250), profile=args.profile,
                     compile=args.compile, backend=args.backend)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp) / "run"
        t = time.perf_counter()
        result = run_study(cfg, out, progress=False, workers=args.workers)
        total = time.perf_counter() - t
    per = result["seconds_this_session"]
    for agent, s in per.items():
        print(f"{agent}: {s:.1f} s ({1e3 * s / trials:.0f} ms per trial)")
    print(f"total {total:.1f} s for {trials} trials x {len(per)} agents (figures included)")
    print(json.dumps({"trials": trials, "agents": list(per), "profile": args.profile, "compile": args.compile,
                      "backend": args.backend, "workers": args.workers, "total_seconds": total, "seconds_per_agent": per}))


if __name__ == "__main__":
    main()
