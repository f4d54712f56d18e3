"""Where an agent's trials part from GT's: the closest approach, paired with the GT trial.

The study's paired Δd says how much distance an agent loses against GT in the same trial (same
initial state and human goal); this report says how. Per agent and setting, the trials are
split by whether they lose more than ``loss`` (default 0.01) of distance, and for each part:

- the medians of the players' positions at each trial's closest approach (robot to the nearest
  human), and of the robot's speed there, beside GT's in the same trials;
- the share of trials in which the robot, once at its speed limit, slows below 95 % of it
  before the closest approach (whether it yields at all), agent and GT;
- for agents that record an estimate of the hidden parameters (MLE estimates, St-BP's prior
  sample, the heaviest belief centre): the estimate at the closest approach, its distance to
  the truth, and the shares in the wrong mode and on the edge of the box of hidden parameters.

Everything comes from the run folder's records and trajectories (no simulation). ::

    python -m bayes_inverse.evaluation.approach_report runs/<folder> [--agents R-MLE St-BP] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.evaluation.profiles import get_profile

from . import analysis
from .harness import load_arrays
from .report_cli import run_report

#: the state components reported at the closest approach, when the player's model has them
ROBOT_STATES = ("px", "py", "p", "v")
HUMAN_STATES = ("px", "py", "p")


def _components(scenario, player: int, names) -> dict[str, int]:
    dyn = scenario.game.dynamics.subsystems[player]
    off = scenario.game.structure.xoff[player]
    return {c: off + dyn.state_names.index(c) for c in names if c in dyn.state_names}


def _speed_limit(scenario) -> float | None:
    dyn = scenario.game.dynamics.subsystems[scenario.robot]
    if "v" not in dyn.state_names:
        return None
    v = float(dyn.state_upper[dyn.state_names.index("v")])
    return v if np.isfinite(v) else None


def _sorted_arrays(agent_dir: Path) -> dict:
    a = load_arrays(agent_dir)
    if not a:
        raise ValueError(f"{agent_dir} has no trajectory files")
    order = np.argsort(a["trials"])
    return {k: np.asarray(v)[order] for k, v in a.items()}


def closest_approach(scenario, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per trial of ``states (N, T+1, n)``: the step of the smallest robot-human distance, that
    distance, and the nearest human there."""
    p = np.asarray(scenario.positions(states))  # (N, T+1, players, d)
    humans = list(scenario.humans)
    d = np.linalg.norm(p[:, :, humans] - p[:, :, [scenario.robot]], axis=-1)  # (N, T+1, humans)
    flat = d.reshape(d.shape[0], -1).argmin(-1)
    step, which = np.unravel_index(flat, d.shape[1:])
    return step, d[np.arange(len(d)), step, which], np.asarray(humans)[which]


def _yields(states: np.ndarray, step: np.ndarray, v_index: int, limit: float) -> np.ndarray:
    """Whether the robot slows below 95 % of ``limit`` after first reaching 99.5 % of it and
    before ``step``."""
    v = np.abs(states[:, :, v_index])
    at = v >= 0.995 * limit
    first = np.where(at.any(-1), at.argmax(-1), v.shape[1])  # the first step at the limit
    t = np.arange(v.shape[1])
    between = (t >= first[:, None]) & (t <= np.asarray(step)[:, None])
    return (between & (v < 0.95 * limit)).any(-1) & (first < step)


def approach(run: Path, agents=None, loss: float = 0.01) -> dict:
    """The report's numbers (see the module docstring) for the agents of ``run`` (default: all
    but GT)."""
    run = Path(run)
    cfg = json.loads((run / "config.json").read_text())
    sc = get_profile(cfg.get("profile", "default")).scenario(cfg["scenario"])
    if not (run / "GT").is_dir():
        raise ValueError(f"{run} has no GT records: the report pairs every trial with GT's")
    names = [a for a in (agents or cfg["agents"]) if a != "GT"]
    for a in names:
        if not (run / a).is_dir():
            raise ValueError(f"{run} has no records of agent {a!r}")
    gt = _sorted_arrays(run / "GT")
    settings = sc.trial_settings(gt["states"], gt["modes"])
    robot = _components(sc, sc.robot, ROBOT_STATES)
    # per state component every human's model has: its index in the joint state, by player
    comps = {h: _components(sc, h, HUMAN_STATES) for h in sc.humans}
    human = {}
    for name in HUMAN_STATES:
        if all(name in c for c in comps.values()):
            human[name] = np.zeros(sc.num_players, dtype=int)
            for h, c in comps.items():
                human[name][h] = c[name]
    limit = _speed_limit(sc)
    box = (np.asarray(sc.hidden_low, dtype=float), np.asarray(sc.hidden_high, dtype=float))
    g_step, g_dist, g_who = closest_approach(sc, gt["states"])
    out = {"run": str(run), "loss": loss, "speed_limit": limit, "agents": {}}
    for a in names:
        ar = _sorted_arrays(run / a)
        common, gi, ai = np.intersect1d(gt["trials"], ar["trials"], return_indices=True)
        step, dist, who = closest_approach(sc, ar["states"][ai])
        dd = dist - g_dist[gi]
        est = analysis.recorded_estimates(ar)
        groups = {"all": np.ones(len(common), dtype=bool)}
        if settings is not None:
            s = np.asarray(settings)[gi]
            groups.update({g: s == g for g in sorted(set(s.tolist()))})
        rows = {}
        for g, gm in groups.items():
            for part, pm in (("loses", dd < -loss), ("rest", dd >= -loss)):
                k = np.nonzero(gm & pm)[0]
                if not len(k):
                    continue
                row = {"trials": len(k), "delta_d_median": float(np.median(dd[k])),
                       "step": [float(np.median(g_step[gi][k])), float(np.median(step[k]))]}
                gs, xs = gt["states"][gi][k], ar["states"][ai][k]
                for name, i in robot.items():
                    row[f"robot_{name}"] = [float(np.median(gs[np.arange(len(k)), g_step[gi][k], i])),
                                            float(np.median(xs[np.arange(len(k)), step[k], i]))]
                for name, of_human in human.items():
                    row[f"human_{name}"] = [float(np.median(states[np.arange(len(k)), st, of_human[hu]]))
                                            for states, st, hu in ((gs, g_step[gi][k], g_who[gi][k]), (xs, step[k], who[k]))]
                if limit is not None and "v" in robot:
                    row["slows"] = [analysis._rate(_yields(gs, g_step[gi][k], robot["v"], limit)),
                                    analysis._rate(_yields(xs, step[k], robot["v"], limit))]
                if est is not None:
                    hidden, source = est
                    off = analysis.estimate_offset(sc, ar, hidden.shape[1])
                    col = np.clip(step[k] - off, 0, hidden.shape[1] - 1)
                    e = hidden[ai][k, col]
                    truth = np.asarray(sc.hidden(torch.as_tensor(ar["theta"][ai][k])), dtype=float)
                    full = sc.with_hidden(torch.as_tensor(ar["theta"][ai][k], dtype=torch.float64), torch.as_tensor(e))
                    span = box[1] - box[0]
                    edge = ((np.abs(e - box[0]) < 1e-3 * span) | (np.abs(e - box[1]) < 1e-3 * span)).any(-1)
                    row["estimate"] = {"source": source, "median": np.median(e, 0).tolist(), "truth_median": np.median(truth, 0).tolist(),
                                       "error_median": float(np.median(np.linalg.norm(e - truth, axis=-1))),
                                       "wrong_mode": analysis._rate(sc.mode_of(full.numpy()) != sc.mode_of(ar["theta"][ai][k])),
                                       "on_box_edge": analysis._rate(edge)}
                rows[f"{g}/{part}"] = row
        out["agents"][a] = rows
    return out


def markdown(rep: dict) -> str:
    def pair(v, f="{:.3f}"):
        return "-" if v is None else " / ".join(f.format(x) for x in v)

    def pct(r):
        return "-" if r is None else f"{r['percent']:.1f}"

    states = [c for c in (*(f"robot_{n}" for n in ROBOT_STATES), *(f"human_{n}" for n in HUMAN_STATES))
              if any(c in r for rows in rep["agents"].values() for r in rows.values())]
    head = ["agent", "setting", f"Δd < -{rep['loss']:g}", "trials", "Δd median", "step GT / agent",
            *(f"{c.replace('_', ' ')} GT / agent" for c in states), "slows below 95 % of the limit, GT / agent %",
            "estimate at the closest approach", "its error", "wrong mode %", "on the box edge %"]
    lines = [f"Closest approach, {rep['run']}: every trial against the GT trial with the same initial state and goal "
             f"(medians; robot speed limit {rep['speed_limit']}).", "",
             "| " + " | ".join(head) + " |", "|---|---|---|" + "---:|" * (len(head) - 3)]
    for a, rows in rep["agents"].items():
        for key, r in rows.items():
            g, part = key.split("/")
            e = r.get("estimate")
            cells = [a, g, "yes" if part == "loses" else "no", str(r["trials"]), f"{r['delta_d_median']:+.4f}",
                     pair(r["step"], "{:.0f}"), *(pair(r.get(c)) for c in states),
                     "-" if "slows" not in r else " / ".join(pct(x) for x in r["slows"]),
                     "-" if e is None else "(" + ", ".join(f"{x:.3f}" for x in e["median"]) + ")",
                     "-" if e is None else f"{e['error_median']:.3f}", "-" if e is None else pct(e["wrong_mode"]),
                     "-" if e is None else pct(e["on_box_edge"])]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="a run folder with GT records")
    ap.add_argument("--agents", nargs="+", default=None, help="agents to report (default: all of the run but GT)")
    ap.add_argument("--loss", type=float, default=0.01, help="the split: trials losing more than this distance against GT")
    ap.add_argument("--json", default=None, help="also write the report as JSON here")
    args = ap.parse_args(argv)
    run_report(ap, args, lambda: approach(Path(args.run), args.agents, args.loss), markdown)


if __name__ == "__main__":
    main()
