"""Monte Carlo evaluation of robot agents: the paper's planning study, tables and figures.

    python evaluate.py --quick                        # 24 trials per agent, a few minutes
    python evaluate.py --trials 1500                  # the paper's study (six agents)
    python evaluate.py --agents GT B-PinE --trials 200 --out runs/mine
    python evaluate.py --resume runs/<folder>         # finish an interrupted run

All trials of an agent run in lockstep through the native vector environment, in chunks
whose records are appended as they finish (``evaluation/harness.py``); trial ``i`` has the
same initial state and human goal under every agent. The run folder
(``runs/<scenario>__<agents>__<seed>__<time>/``) holds ``config.json``, one folder per agent
with ``records.jsonl`` and trajectories, ``summary.md`` / ``summary.csv`` (settings S1-S3,
collision rates with the paper's beside them, costs relative to GT, minimum distances) and
``figures/``. Agents are looked up in the registry (``bayes_inverse.agents``), so an agent
registered by a plugin module (``--plugin my_module``) can be evaluated the same way.
"""
from __future__ import annotations

import argparse
import importlib
import json
import time
from pathlib import Path

import torch
from bayes_inverse.agents import PAPER_AGENTS, available
from bayes_inverse.evaluation.study import EvalConfig, run_study


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--agents", nargs="+", default=None, help=f"agents (default: {' '.join(PAPER_AGENTS)}); 'all' for every registered one")
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk-size", type=int, default=None)
    ap.add_argument("--backend", default="local", choices=["local", "ray"])
    ap.add_argument("--out", default=None)
    ap.add_argument("--resume", default=None, help="a run folder to finish (its config.json is reused)")
    ap.add_argument("--quick", action="store_true", help="24 trials per agent: the README's quick run")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--plugin", action="append", default=[], help="module to import first (registers agents)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    for mod in args.plugin:
        importlib.import_module(mod)
    if args.resume:
        out = Path(args.resume)
        stored = json.loads((out / "config.json").read_text())
        cfg = EvalConfig(**{**stored, "agents": tuple(stored["agents"])})
    else:
        agents = PAPER_AGENTS if args.agents is None else (tuple(available()) if args.agents == ["all"] else tuple(args.agents))
        trials = args.trials or (24 if args.quick else 1500)
        chunk = args.chunk_size or min(trials, 250)
        cfg = EvalConfig(args.scenario, agents, trials, args.seed, chunk, args.backend, not args.no_figures)
        out = Path(args.out) if args.out else Path("runs") / (
            f"{cfg.scenario}__{'-'.join(a.lower() for a in agents) if len(agents) <= 2 else 'agents'}__{cfg.seed}__"
            f"{time.strftime('%Y%m%d-%H%M%S')}")
    torch.manual_seed(cfg.seed)
    t = time.perf_counter()
    result = run_study(cfg, out, progress=not args.quiet)
    print((out / "summary.md").read_text())
    print(json.dumps({"run": str(out), "seconds": time.perf_counter() - t, "collision_threshold": result["collision_threshold"],
                      "settings": result.get("settings_counts")}))


if __name__ == "__main__":
    main()
