"""The paper's quantitative study from trial records: settings, collision rates, costs.

Settings (2-player intersection; from the ground-truth trials, which share every trial's
initial state and human goal with the other agents' trials):

- S1: the human turns left and passes the intersection first;
- S2: the human turns left and the robot passes first;
- S3: the human goes straight.

"Passes first": in the GT trial, the human reaches the robot's lane (``px >= r``, having turned
left across it) before the robot reaches the human's lane after the turn
(``py >= -r``, the top edge of the eastbound lane). Collision threshold: the minimum over the GT
trials of the minimum robot-human distance (the paper's definition); a trial collides if its
minimum distance is below it. We take the minimum over the GT trials in which no game solve
failed (no robot or human fallback step): a GT trial whose joint solve failed brakes both
players, and one such trial (1 in 1500 here) otherwise sets the threshold far below every
trial that played the equilibrium (0.095 against 0.116) and hides every collision. The
threshold over all GT trials is reported beside it. Costs are reported relative to the GT
trial of the same index.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

#: collision rates reported in the paper (percent), S1 and S2
PAPER_COLLISION_RATES = {
    "S1": {"B-PinE": 0.0, "B-MAP": 0.78, "R-MLE": 17.05, "BP-MLE": 16.28, "St-BP": 17.83},
    "S2": {"B-PinE": 0.86, "B-MAP": 2.24, "R-MLE": 7.59, "BP-MLE": 6.03, "St-BP": 7.59},
}


def first_time(mask: np.ndarray) -> np.ndarray:
    """Index of the first True along the last axis (``inf`` if never)."""
    any_ = mask.any(-1)
    idx = mask.argmax(-1).astype(float)
    return np.where(any_, idx, np.inf)


def intersection_settings(scenario, gt_states: np.ndarray, modes: np.ndarray) -> np.ndarray:
    """Setting labels ``"S1" | "S2" | "S3"`` of the trials from their GT trajectories ``(N, S+1, 8)``."""
    r = scenario.settings.game.geometry.vehicle_radius
    human_in_robot_lane = first_time(gt_states[:, :, 4] >= r)
    robot_past_turn = first_time(gt_states[:, :, 1] >= -r)
    left = modes == scenario.mode_names.index("left")
    human_first = human_in_robot_lane < robot_past_turn
    return np.where(~left, "S3", np.where(human_first, "S1", "S2"))


def collision_threshold(gt_records: list[dict]) -> dict:
    """The collision threshold from the GT records: ``{"threshold", "all_trials", "excluded"}``.

    ``threshold`` is the minimum distance over GT trials without solver fallback steps (over all
    trials if every one has some), ``all_trials`` the minimum over every GT trial (the paper's
    literal definition), ``excluded`` the number of GT trials left out."""
    if not gt_records:
        raise ValueError("the collision threshold needs GT records, got none")
    d = np.array([r["min_distance"] for r in gt_records])
    clean = np.array([r.get("robot_fallback_steps", 0) == 0 and r.get("human_fallback_steps", 0) == 0 for r in gt_records])
    thr = d[clean].min() if clean.any() else d.min()
    return {"threshold": float(thr), "all_trials": float(d.min()), "excluded": int((~clean).sum())}


def summarize(records: dict[str, list[dict]], settings: np.ndarray | None, threshold: float | None) -> dict:
    """Per agent and setting: trials, collision rate, cost minus GT cost, minimum distance."""
    gt = {r["trial"]: r for r in records.get("GT", [])}
    out = {}
    groups = ["all"] + (sorted(set(settings.tolist())) if settings is not None else [])
    for agent, recs in records.items():
        out[agent] = {}
        by_trial = {r["trial"]: r for r in recs}
        trials = sorted(by_trial)
        for g in groups:
            sel = [t for t in trials if g == "all" or (settings is not None and t < len(settings) and settings[t] == g)]
            if not sel:
                continue
            d = np.array([by_trial[t]["min_distance"] for t in sel])
            c = np.array([by_trial[t]["robot_cost"] - gt[t]["robot_cost"] for t in sel if t in gt])
            row = {"trials": len(sel), "min_distance_median": float(np.median(d)), "min_distance_min": float(d.min()),
                   "robot_fallback_steps": int(sum(by_trial[t]["robot_fallback_steps"] for t in sel))}
            if threshold is not None:
                row["collision_rate_percent"] = float(100 * np.mean(d < threshold))
            if len(c):
                row["cost_minus_gt_mean"] = float(c.mean())
                row["cost_minus_gt_median"] = float(np.median(c))
            out[agent][g] = row
    return out


def table_markdown(summary: dict, threshold: float | None, scenario: str, detail: dict | None = None) -> str:
    groups = sorted({g for a in summary.values() for g in a}, key=lambda g: (g != "all", g))
    head = f"Monte Carlo study, {scenario}"
    if threshold:
        head += f"; collision threshold {threshold:.4f} (min distance over GT trials without solver failures"
        if detail:
            head += f"; {detail['excluded']} GT trials with fallback steps excluded, min over all GT trials {detail['all_trials']:.4f}"
        head += ")"
    lines = [head, ""]
    head = "| agent | setting | trials | collision rate % | paper % | cost - GT (mean) | cost - GT (median) | min distance (median) | robot fallback steps |"
    lines += [head, "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for agent, rows in summary.items():
        for g in groups:
            if g not in rows:
                continue
            r = rows[g]
            paper = PAPER_COLLISION_RATES.get(g, {}).get(agent)
            fmt = lambda v, f="{:.3f}": "-" if v is None else f.format(v)  # noqa: E731
            lines.append(f"| {agent} | {g} | {r['trials']} | {fmt(r.get('collision_rate_percent'), '{:.2f}')} | "
                         f"{fmt(paper, '{:.2f}')} | {fmt(r.get('cost_minus_gt_mean'))} | {fmt(r.get('cost_minus_gt_median'))} | "
                         f"{fmt(r['min_distance_median'], '{:.4f}')} | {r['robot_fallback_steps']} |")
    return "\n".join(lines) + "\n"


def table_csv(summary: dict) -> str:
    buf = io.StringIO()
    fields = ["agent", "setting", "trials", "collision_rate_percent", "paper_collision_rate_percent", "cost_minus_gt_mean",
              "cost_minus_gt_median", "min_distance_median", "min_distance_min", "robot_fallback_steps"]
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    for agent, rows in summary.items():
        for g, r in rows.items():
            w.writerow({"agent": agent, "setting": g, "paper_collision_rate_percent": PAPER_COLLISION_RATES.get(g, {}).get(agent),
                        **{k: r.get(k) for k in fields if k in r}})
    return buf.getvalue()


def write_tables(out: Path, summary: dict, threshold: float | None, scenario: str, detail: dict | None = None) -> None:
    (out / "summary.md").write_text(table_markdown(summary, threshold, scenario, detail))
    (out / "summary.csv").write_text(table_csv(summary))
