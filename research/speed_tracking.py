"""Speed tracking of the robots of a highway study's run folder (issue 53, item 7).

Per agent of ``<run>`` (an ``evaluate.py --scenario highway`` folder): the root-mean-square of
``v^r - v_ref`` over each trial's 40 steps (median and p90 over trials), the largest
``|v^r - v_ref|``, the return (minus the robot's cost: median and p10), the trials with a
limited action and the minimum distance, as one JSON line per agent.

    .venv/bin/python research/speed_tracking.py runs/highway_ppo_200
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def agent_figures(folder: Path) -> dict:
    states, theta, recs = [], [], []
    for npz in sorted(folder.glob("chunk_*.npz")):
        d = np.load(npz, allow_pickle=False)
        states.append(d["states"])
        theta.append(d["theta"])
    for jl in sorted(folder.glob("chunk_*.jsonl")):
        recs += [json.loads(line) for line in jl.read_text().splitlines() if line.strip()]
    s, th = np.concatenate(states), np.concatenate(theta)
    dv = s[:, 1:, 1] - th[:, :1]  # robot speed (state 1) against v_ref (parameter 0)
    rms = np.sqrt((dv ** 2).mean(1))
    cost = np.array([r["robot_cost"] for r in recs])
    dist = np.array([r["min_distance"] for r in recs])
    return {"agent": folder.name, "trials": len(recs), "speed_rms_median": float(np.median(rms)),
            "speed_rms_p90": float(np.percentile(rms, 90)), "speed_error_max": float(np.abs(dv).max()),
            "return_median": float(-np.median(cost)), "return_p10": float(-np.percentile(cost, 90)),
            "trials_with_limited_actions": int(sum(r["clipped_actions"] > 0 for r in recs)),
            "min_distance_median": float(np.median(dist)), "min_distance_min": float(dist.min())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    args = ap.parse_args()
    agents = json.loads((args.run / "config.json").read_text())["agents"]
    for name in agents:
        print(json.dumps(agent_figures(args.run / name)))


if __name__ == "__main__":
    main()
