"""The Newton-matrix assembly of this checkout against that of another git revision, in one
process, alternating (so drift of a shared machine hits both): ``newton_matrix`` alone at
converged iterates, and whole cold solves with the solver's Newton matrix swapped. The other
revision's ``solver/newton.py`` is read with ``git show`` and imported as a module of its own
(it must expose ``newton_matrix(struct, lin)`` over the same ``Linearization``); everything
else is this checkout's. Also checks that both give the same matrix.

    python research/newton_revision.py --against 8a73f0b [--horizons 15 20] [--batches 1 16 64 256]

Mixed instance pool of ``benchmarks/solver.py``; one thread unless ``--threads``; the last
line is one JSON object.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.inference.observation_model import prediction_game
from bayes_inverse.solver import assembly, compiled, newton, solve

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # timing, solver: the benchmarks' helpers
from timing import median_time

from solver import SCENARIO, instance_pool

ROOT = pathlib.Path(__file__).resolve().parents[1]


def load_revision(rev: str):
    src = subprocess.run(["git", "show", f"{rev}:solver/newton.py"], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    src = src.replace("from .", "from bayes_inverse.solver.")
    path = pathlib.Path(tempfile.mkdtemp()) / "newton_at_revision.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("newton_at_revision", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", required=True, help="git revision whose solver/newton.py is the baseline")
    ap.add_argument("--horizons", type=int, nargs="+", default=[15, 20])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    ap.add_argument("--rounds", type=int, default=3, help="alternations; each times both with --repeats calls")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    base = load_revision(args.against)
    impls = {"baseline": base.newton_matrix, "this": newton.newton_matrix}
    out = {"machine": platform.processor() or platform.machine(), "torch": torch.__version__, "threads": args.threads,
           "against": args.against, "results": {}}
    for T in args.horizons:
        game = prediction_game(SCENARIO, T)
        st = game.structure
        x0, theta, _ = instance_pool(game, max(args.batches), np.random.default_rng(0))
        for B in args.batches:
            x, th = x0[:B], theta[:B]
            sol = solve(game, x, th)
            lin = assembly.evaluate(st, x, th, sol.unknowns, sol.multipliers, sol.slacks)
            Ks = {k: f(st, lin) for k, f in impls.items()}
            lin.rows.clear()
            diff = float(((Ks["this"] - Ks["baseline"]).abs().amax((1, 2)) / Ks["baseline"].abs().amax((1, 2))).max())
            t = {f"{what}_{k}": [] for what in ("newton", "solve") for k in impls}
            for _ in range(args.rounds):
                for k, f in impls.items():
                    def assemble(f=f):
                        lin.rows.clear()  # the sensitivity rows are gathered once per pass in a solve
                        return f(st, lin)
                    t[f"newton_{k}"].append(median_time(assemble, args.repeats))
                    compiled.newton_matrix = f  # what the solver's eager kernels call
                    try:
                        t[f"solve_{k}"].append(median_time(lambda: solve(game, x, th), max(1, args.repeats // 2)))
                    finally:
                        compiled.newton_matrix = newton.newton_matrix
            med = {k: float(np.median(v)) for k, v in t.items()}
            r = {"newton_ms": {k: 1e3 * med[f"newton_{k}"] for k in impls},
                 "solves_per_s": {k: B / med[f"solve_{k}"] for k in impls},
                 "newton_speedup": med["newton_baseline"] / med["newton_this"],
                 "solve_speedup": med["solve_baseline"] / med["solve_this"], "max_relative_difference": diff}
            out["results"][f"T{T}_B{B}"] = r
            print(f"T={T} B={B:4d}: newton {r['newton_ms']['baseline']:.2f} -> {r['newton_ms']['this']:.2f} ms "
                  f"({r['newton_speedup']:.2f}x), cold solves {r['solves_per_s']['baseline']:.1f} -> "
                  f"{r['solves_per_s']['this']:.1f}/s ({r['solve_speedup']:.2f}x), matrices agree to {diff:.1e}",
                  flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    sys.exit(main())
