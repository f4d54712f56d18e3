"""Two study runs of the same trials, paired: how often each agent loses to GT in one and not
the other (e.g. the same study under two profiles, two checkpoints).

Per agent and trial, ``Δd`` is its minimum distance minus GT's in the same run; a trial is a
loss where ``Δd < -loss``. The two runs must hold the same trials (same seed and trial count);
the exact McNemar test on the discordant trials says whether the loss rates differ. ::

    python -m bayes_inverse.evaluation.compare_runs runs/<a> runs/<b> --agents B-PinE St-BP [--loss 0.01] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
from math import comb
from pathlib import Path

import numpy as np
from bayes_inverse.evaluation.harness import load_records


def paired(run: Path, agent: str) -> dict[int, tuple[float, float, int]]:
    """``trial -> (Δd, robot cost - GT's, true mode)`` of ``agent`` in ``run``."""
    for name in ("GT", agent):
        if not (run / name).is_dir():
            raise ValueError(f"{run}: no folder of agent {name!r} (agents there: {sorted(p.name for p in run.glob('*') if p.is_dir())})")
    gt = {r["trial"]: r for r in load_records(run / "GT")}
    out = {}
    for r in load_records(run / agent):
        g = gt.get(r["trial"])
        if g is not None:
            out[r["trial"]] = (r["min_distance"] - g["min_distance"], r["robot_cost"] - g["robot_cost"], int(g["mode"]))
    return out


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value (binomial on the discordant pairs)."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    return min(1.0, 2 * sum(comb(n, i) for i in range(k + 1)) / 2**n)


def compare(run_a: Path, run_b: Path, agents: list[str], loss: float = 0.01) -> dict:
    out = {"runs": [str(run_a), str(run_b)], "loss": loss, "agents": {}}
    for agent in agents:
        a, b = paired(run_a, agent), paired(run_b, agent)
        trials = sorted(set(a) & set(b))
        if not trials:
            raise ValueError(f"{agent}: no trial in both runs")
        if set(a) != set(b):
            raise ValueError(f"{agent}: the runs hold different trials ({len(a)} and {len(b)}, {len(trials)} shared)")
        da, ca, mode = (np.array([a[t][i] for t in trials]) for i in range(3))
        db, cb = (np.array([b[t][i] for t in trials]) for i in range(2))
        la, lb = da < -loss, db < -loss
        out["agents"][agent] = {
            "trials": len(trials), "loss_percent": [float(100 * la.mean()), float(100 * lb.mean())],
            "losses_only_a": int((la & ~lb).sum()), "losses_only_b": int((~la & lb).sum()), "losses_both": int((la & lb).sum()),
            "mcnemar_p": mcnemar_p(int((la & ~lb).sum()), int((~la & lb).sum())),
            "loss_percent_by_true_mode": {int(m): [float(100 * la[mode == m].mean()), float(100 * lb[mode == m].mean())]
                                          for m in np.unique(mode)},
            "cost_minus_gt_mean": [float(ca.mean()), float(cb.mean())],
            "max_abs_delta_d": [float(np.abs(da).max()), float(np.abs(db).max())]}
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_a")
    ap.add_argument("run_b")
    ap.add_argument("--agents", nargs="+", required=True)
    ap.add_argument("--loss", type=float, default=0.01, help="a loss: Δd below minus this")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    res = compare(Path(args.run_a), Path(args.run_b), args.agents, args.loss)
    text = json.dumps(res, indent=1)
    if args.json:
        Path(args.json).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
