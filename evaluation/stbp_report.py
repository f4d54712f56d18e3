"""Why St-BP is unsafe: the mode of its one prior sample against the human's, per setting.

St-BP plans the whole episode with one sample of the learned prior. Where that sample lies in
the other mode than the human's true goal, the robot plans against the wrong human. This
report splits St-BP's paired Δd (its minimum distance minus GT's in the same trial) and its
collision rates by that, per setting, at the run's collision threshold and at others given.

The samples are recomputed from the agent's per-trial seeds (``StaticPrior.samples_for``; an
episode's sample depends on its seed alone), so the report also works on run folders made
before St-BP recorded its sample. ::

    python -m bayes_inverse.evaluation.stbp_report runs/<folder> [--thresholds 0.0954 0.1163]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.agents import make
from bayes_inverse.evaluation.profiles import get_profile

from . import analysis
from .harness import TrialSpec, load_arrays, load_records
from .report_cli import run_report


def prior_sample_split(run: Path, thresholds=()) -> dict:
    """Per setting: trials, the share whose sample is in the wrong mode (with its interval),
    the median paired Δd of wrong- and right-mode trials, and collision rates at the run's
    threshold and at ``thresholds``, overall and per group."""
    run = Path(run)
    cfg = json.loads((run / "config.json").read_text())
    for agent in ("GT", "St-BP"):
        if not (run / agent).is_dir():
            raise ValueError(f"{run} has no {agent} records")
    profile = get_profile(cfg.get("profile", "default"))
    sc = profile.scenario(cfg["scenario"])
    gt = {r["trial"]: r for r in load_records(run / "GT")}
    st = sorted(load_records(run / "St-BP"), key=lambda r: r["trial"])
    trials = [r["trial"] for r in st if r["trial"] in gt]
    st = [r for r in st if r["trial"] in gt]
    ga = load_arrays(run / "GT")
    order = np.argsort(ga["trials"])
    settings_all = sc.trial_settings(ga["states"][order], ga["modes"][order])
    if settings_all is None:
        raise ValueError(f"the St-BP report needs a study with trial settings; {cfg['scenario']!r} has none")
    setting_of = dict(zip(np.asarray(ga["trials"])[order].tolist(), settings_all.tolist()))
    threshold = analysis.collision_threshold(list(gt.values()))["threshold"]
    spec = TrialSpec(cfg["scenario"], "St-BP", cfg["trials"], cfg["seed"], cfg["chunk_size"], profile=profile.name)
    agent = make("St-BP", sc, seed=cfg["seed"], **profile.agent_kwargs(cfg["scenario"]))
    samples = agent.samples_for([spec.agent_seed(t) for t in trials])
    # the mode depends on the hidden entries only: the known ones are left at zero
    theta = sc.with_hidden(torch.zeros(len(trials), sc.game.param_dim, dtype=torch.float64), samples).numpy()
    wrong = sc.mode_of(theta) != np.array([r["mode"] for r in st])
    d = np.array([r["min_distance"] for r in st])
    dd = d - np.array([gt[t]["min_distance"] for t in trials])
    setting = np.array([setting_of[t] for t in trials])
    cuts: list[float] = []
    for c in (threshold, *map(float, thresholds)):  # each distinct threshold once, as the table prints it
        if f"{c:.4f}" not in {f"{k:.4f}" for k in cuts}:
            cuts.append(c)
    sample_modes = sc.mode_of(theta)
    shares = {name: float(np.mean(sample_modes == i)) for i, name in enumerate(sc.mode_names)}
    out = {"run": str(run), "threshold": threshold, "thresholds": cuts, "trials": len(trials),
           "sample_mode_shares": shares, "settings": {}}
    for g in ["all", *sorted(set(setting.tolist()))]:
        m = np.ones(len(trials), dtype=bool) if g == "all" else setting == g
        row = {"trials": int(m.sum()), "wrong_mode": analysis._rate(wrong[m])}
        for name, k in (("wrong", m & wrong), ("right", m & ~wrong)):
            row[f"{name}_trials"] = int(k.sum())
            row[f"delta_d_median_{name}"] = float(np.median(dd[k])) if k.any() else None
            row[f"delta_d_below_minus_0.01_{name}"] = analysis._rate(dd[k] < -0.01) if k.any() else None
        row["collision"] = {f"{c:.4f}": {"all": analysis._rate(d[m] < c),
                                          "wrong": analysis._rate(d[m & wrong] < c) if (m & wrong).any() else None,
                                          "right": analysis._rate(d[m & ~wrong] < c) if (m & ~wrong).any() else None}
                            for c in cuts}
        out["settings"][g] = row
    return out


def markdown(rep: dict) -> str:
    def pct(r):
        return "-" if r is None else f"{r['percent']:.1f} [{r['ci_low']:.1f}, {r['ci_high']:.1f}]"

    def num(v):
        return "-" if v is None else f"{v:+.4f}"

    shares = ", ".join(f"{k} {100 * v:.1f} %" for k, v in rep["sample_mode_shares"].items())
    lines = [f"St-BP, {rep['run']}: {rep['trials']} trials, collision threshold {rep['threshold']:.4f}; "
             f"modes of the prior samples: {shares}", "",
             "| setting | trials | sample in wrong mode % [CI] | Δd median, wrong / right | "
             + " | ".join(f"collides at {c:.4f}: all / wrong / right %" for c in rep["thresholds"]) + " |",
             "|---|---:|---:|---:|" + "---:|" * len(rep["thresholds"])]
    for g, r in rep["settings"].items():
        coll = " | ".join(" / ".join("-" if v is None else f"{v['percent']:.1f}" for v in (c["all"], c["wrong"], c["right"]))
                          for c in r["collision"].values())
        lines.append(f"| {g} | {r['trials']} | {pct(r['wrong_mode'])} | {num(r['delta_d_median_wrong'])} / "
                     f"{num(r['delta_d_median_right'])} | {coll} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="a run folder with GT and St-BP records")
    ap.add_argument("--thresholds", type=float, nargs="*", default=[], help="further collision thresholds")
    ap.add_argument("--json", default=None, help="also write the report as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    run_report(ap, args, lambda: prior_sample_split(Path(args.run), args.thresholds), markdown)


if __name__ == "__main__":
    main()
