"""Tables of the study: ``summary.md`` and ``summary.csv`` from ``analysis.summarize``, and
``json_safe`` for ``result.json``."""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from .analysis import DELTA_D_CUTS, PAPER_COLLISION_RATES, TABLE_NS


def json_safe(obj):
    """``obj`` with numpy scalars and arrays as plain values and non-finite floats (``nan``: not
    enough data; ``inf``: never settles) as ``None``, for strict JSON."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _f(v, fmt: str = "{:.3f}") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "never" if v > 0 else "-inf"
    return fmt.format(v)


def _ci(row: dict, key: str, fmt: str) -> str:
    lo, hi = row.get(f"{key}_ci_low"), row.get(f"{key}_ci_high")
    if lo is None and hi is None:
        return ""
    return f" [{_f(lo, fmt)}, {_f(hi, fmt)}]"


def _with_ci(row: dict, key: str, fmt: str, value_key: str | None = None) -> str:
    v = row.get(value_key or key)
    return "-" if v is None else _f(v, fmt) + _ci(row, key, fmt)


def _groups(summary: dict) -> list[str]:
    return sorted({g for a in summary.values() for g in a}, key=lambda g: (g != "all", g))


def oracle_note(oracle: dict[str, str | None]) -> str | None:
    """The sentence that marks the agents that read the truth (``agents.oracle_use``)."""
    always = [a for a, u in oracle.items() if u == "always"]
    first = [a for a, u in oracle.items() if u == "first window"]
    if not always and not first:
        return None
    parts = ([f"{', '.join(always)} at every step"] if always else []) + (
        [f"{', '.join(first)} in the first window only (the reference's GT warm-up)"] if first else [])
    return "Agents that read the true parameters (the oracle channel): " + "; ".join(parts) + "."


def table_markdown(summary: dict, threshold: float | None, scenario: str, detail: dict | None = None,
                   contact: dict | None = None, threshold_vs_n: list[dict] | None = None,
                   oracle: dict[str, str | None] | None = None) -> str:
    groups = _groups(summary)
    lines = [f"# Monte Carlo study, {scenario}", ""]
    notes = []
    if threshold:
        t = f"Collision threshold {threshold:.4f} (the paper's: min distance over GT trials without solver failures"
        if detail:
            t += f"; {detail['excluded']} GT trial(s) with fallback steps excluded, min over all GT trials {detail['all_trials']:.4f}"
        notes.append(t + "); a trial collides if its min distance is below it.")
    if contact:
        notes.append(f"Contact radius r = {contact['r']:.4g} ({contact['source']}); d < 2r: the vehicles touch.")
    notes.append("Δd: an agent's min distance minus GT's in the same trial (same initial state and human goal); "
                 "cost - GT likewise for the robot's cost. Brackets: 95 % intervals (Wilson score for rates, "
                 "order statistics for medians and percentiles; '-': too few trials). Rates in %.")
    if oracle and oracle_note(oracle):
        notes.append(oracle_note(oracle))
    lines += [" ".join(notes), ""]
    has_paper = any(PAPER_COLLISION_RATES.get(g) for g in groups)
    for g in groups:
        rows = [(a, r[g]) for a, r in summary.items() if g in r]
        n = max(r["trials"] for _, r in rows)
        lines += [f"## Setting {g} ({n} trials)", ""]
        head = ["agent", "trials", "collision % [CI]"] + (["paper %"] if has_paper else []) + [
            "Δd median [CI]", "Δd p10", "Δd < -0.01 % [CI]", "d < 2r % [CI]", "d < r % [CI]", "cost - GT median [CI]"]
        lines += ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
        for agent, r in rows:
            cells = [agent, str(r["trials"]), _with_ci(r, "collision_rate", "{:.2f}", "collision_rate_percent")]
            if has_paper:
                cells.append(_f(PAPER_COLLISION_RATES.get(g, {}).get(agent), "{:.2f}"))
            cells += [_with_ci(r, "delta_d_median", "{:+.4f}"), _f(r.get("delta_d_p10"), "{:+.4f}"),
                      _with_ci(r, "delta_d_below_minus_0.01", "{:.1f}", "delta_d_below_minus_0.01_percent"),
                      _with_ci(r, "contact_2r", "{:.1f}", "contact_2r_percent"),
                      _with_ci(r, "contact_r", "{:.1f}", "contact_r_percent"),
                      _with_ci(r, "cost_minus_gt_median", "{:+.3f}")]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## More paired and contact statistics", ""]
    head = ["agent", "setting", "Δd p10 [CI]", "Δd < -0.02 % [CI]", "min distance (median) [CI]", "min distance (min)",
            "cost - GT (mean)", "robot fallback steps"]
    lines += ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    for agent, rows in summary.items():
        for g in groups:
            if g in rows:
                r = rows[g]
                lines.append(f"| {agent} | {g} | {_with_ci(r, 'delta_d_p10', '{:+.4f}')} | "
                             f"{_with_ci(r, 'delta_d_below_minus_0.02', '{:.1f}', 'delta_d_below_minus_0.02_percent')} | "
                             f"{_with_ci(r, 'min_distance_median', '{:.4f}')} | {_f(r['min_distance_min'], '{:.4f}')} | "
                             f"{_f(r.get('cost_minus_gt_mean'), '{:+.3f}')} | {r['robot_fallback_steps']} |")
    lines.append("")
    settled = [(a, g, rows[g]) for a, rows in summary.items() for g in groups if g in rows and "settle_trials" in rows[g]]
    if settled:
        lines += ["## Inference: the step from which the estimate stays in the true mode", "",
                  "MLE agents: their estimate, recorded from the first step after the GT warm-up (the earliest "
                  "step they can settle at); Bayesian agents: the belief centre of largest weight, from step 0; "
                  "mode: the scenario's `mode_of`, against that of the true parameters. 'never': wrong at the last step. "
                  "St-BP: its one prior sample. The last columns split the paired Δd by whether the estimate of the "
                  "last step is in the wrong mode (never settles) or not.", "",
                  "| agent | setting | estimate | trials | settle step median [CI] | never settles % [CI] | "
                  "Δd median, never settles [CI] | Δd median, settles [CI] |",
                  "|---|---|---|---:|---:|---:|---:|---:|"]
        for agent, g, r in settled:
            lines.append(f"| {agent} | {g} | {r['settle_source']} | {r['settle_trials']} | "
                         f"{_with_ci(r, 'settle_step_median', '{:.0f}')} | "
                         f"{_with_ci(r, 'never_settled', '{:.1f}', 'never_settled_percent')} | "
                         f"{_with_ci(r, 'delta_d_median_wrong_mode', '{:+.4f}')} | "
                         f"{_with_ci(r, 'delta_d_median_right_mode', '{:+.4f}')} |")
        lines.append("")
    if threshold_vs_n:
        N = threshold_vs_n[-1]["n"]
        agents = [a for a in summary if a != "GT" and a in threshold_vs_n[-1].get("rates", {})]
        lines += ["## The paper's threshold and the number of GT trials", "",
                  f"The minimum over a random subset of n of the {N} GT trials (without solver failures): its expected "
                  "value, 90 % range, and the expected collision rate (%, all trials) it gives.", "",
                  "| GT trials n | expected threshold | 90 % range | " + " | ".join(agents) + " |",
                  "|---:|---:|---:|" + "---:|" * len(agents)]
        marks = [n for n in TABLE_NS if n < N] + [N]
        for row in threshold_vs_n:
            if row["n"] in marks:
                rates = " | ".join(_f(row.get("rates", {}).get(a), "{:.2f}") for a in agents)
                lines.append(f"| {row['n']} | {row['expected']:.4f} | [{row['q05']:.4f}, {row['q95']:.4f}] | {rates} |")
        lines.append("")
    lines += ["## Overview", ""]
    head = "| agent | setting | trials | collision rate % | paper % | cost - GT (mean) | cost - GT (median) | min distance (median) | robot fallback steps |"
    lines += [head, "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for agent, rows in summary.items():
        for g in groups:
            if g not in rows:
                continue
            r = rows[g]
            paper = PAPER_COLLISION_RATES.get(g, {}).get(agent)
            lines.append(f"| {agent} | {g} | {r['trials']} | {_f(r.get('collision_rate_percent'), '{:.2f}')} | "
                         f"{_f(paper, '{:.2f}')} | {_f(r.get('cost_minus_gt_mean'))} | {_f(r.get('cost_minus_gt_median'))} | "
                         f"{_f(r['min_distance_median'], '{:.4f}')} | {r['robot_fallback_steps']} |")
    return "\n".join(lines) + "\n"


CSV_FIELDS = ["agent", "setting", "trials", "collision_rate_percent", "paper_collision_rate_percent", "cost_minus_gt_mean",
              "cost_minus_gt_median", "min_distance_median", "min_distance_min", "robot_fallback_steps",
              # added with the paired statistics
              "collisions", "collision_rate_ci_low", "collision_rate_ci_high",
              "min_distance_median_ci_low", "min_distance_median_ci_high",
              "cost_minus_gt_median_ci_low", "cost_minus_gt_median_ci_high", "paired_trials",
              "delta_d_median", "delta_d_median_ci_low", "delta_d_median_ci_high",
              "delta_d_p10", "delta_d_p10_ci_low", "delta_d_p10_ci_high",
              *(f"delta_d_below_minus_{c:g}_{s}" for c in DELTA_D_CUTS for s in ("percent", "ci_low", "ci_high")),
              "contact_radius", *(f"contact_{k}_{s}" for k in ("r", "2r") for s in ("percent", "ci_low", "ci_high")),
              "settle_source", "settle_trials", "settle_step_median", "settle_step_median_ci_low", "settle_step_median_ci_high",
              "never_settled_percent", "never_settled_ci_low", "never_settled_ci_high",
              *(f"delta_d_median_{m}_mode{s}" for m in ("wrong", "right") for s in ("", "_ci_low", "_ci_high"))]


def table_csv(summary: dict) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS)
    w.writeheader()
    for agent, rows in summary.items():
        for g, r in rows.items():
            vals = {k: (None if isinstance(r[k], float) and math.isnan(r[k]) else r[k]) for k in CSV_FIELDS if k in r}
            w.writerow({"agent": agent, "setting": g, "paper_collision_rate_percent": PAPER_COLLISION_RATES.get(g, {}).get(agent),
                        **vals})
    return buf.getvalue()


def threshold_vs_n_csv(rows: list[dict]) -> str:
    """``analysis.threshold_vs_trials``'s rows: n, the expected threshold, its 90 % range and
    the expected collision rate (%, all trials) of every agent at it."""
    agents = list(rows[0].get("rates", {})) if rows else []
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["gt_trials", "expected_threshold", "q05", "q95", *(f"rate_percent_{a}" for a in agents)])
    for r in rows:
        w.writerow([r["n"], r["expected"], r["q05"], r["q95"], *(r["rates"][a] for a in agents)])
    return buf.getvalue()


def curves_csv(rows: list[dict]) -> str:
    """``analysis.collision_curves``'s rows, one per setting, agent and threshold."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["setting", "agent", "threshold", "collision_rate_percent"])
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def write_tables(out: Path, summary: dict, threshold: float | None, scenario: str, detail: dict | None = None,
                 contact: dict | None = None, threshold_vs_n: list[dict] | None = None,
                 curves: list[dict] | None = None, oracle: dict[str, str | None] | None = None) -> None:
    """``summary.md`` and ``summary.csv``; with them ``threshold_vs_gt_trials.csv`` and
    ``collision_curves.csv`` when those tables are given (the data of the figures of the same names).
    ``oracle``: each agent's ``oracle_use``, noted in ``summary.md``."""
    (out / "summary.md").write_text(table_markdown(summary, threshold, scenario, detail, contact, threshold_vs_n, oracle))
    (out / "summary.csv").write_text(table_csv(summary))
    if threshold_vs_n:
        (out / "threshold_vs_gt_trials.csv").write_text(threshold_vs_n_csv(threshold_vs_n))
    if curves:
        (out / "collision_curves.csv").write_text(curves_csv(curves))
