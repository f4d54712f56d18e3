"""The report's outputs: its markdown (``markdown``) and its reliability figure (``reliability_figure``)."""
from __future__ import annotations

import math
from pathlib import Path


def reliability_figure(report: dict, path: Path) -> Path:
    """Coverage of the truth against the nominal level, overall and per window group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cal = report["calibration"]
    fig, ax = plt.subplots(figsize=(4.6, 4.2))
    ax.plot([0, 100], [0, 100], color="#7f7f7f", ls=":", lw=1, label="calibrated")
    for k, (g, cov) in enumerate(cal["coverage"].items()):
        if cov is None:
            continue
        levels = [100 * float(a) for a in cov]
        ax.plot(levels, list(cov.values()), color="black" if g == "all" else f"C{k}", lw=2 if g == "all" else 1,
                marker="o", ms=2.5, label=f"{g} ({report['table'][g]['windows']})")
    refined = (report.get("refinement") or {}).get("coverage", {}).get("all")
    if refined:
        ax.plot([100 * float(a) for a in refined], list(refined.values()), color="black", ls="--", lw=1.5, marker="s", ms=2.5,
                label=f"refined, all ({report['refinement']['proposals']} proposals)")
    ax.set_xlabel("nominal level of the highest-density region [%]")
    ax.set_ylabel("windows whose truth it covers [%]")
    ax.set_title(f"Posterior calibration, {report['scenario']}", fontsize=9)
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def markdown(report: dict) -> str:
    cols = ["windows", "VAE posterior mean", "VAE MAP", "VAE NLL of truth", "VAE median NLL of truth", "R-MLE", "BP-MLE"]
    if "refinement" in report:
        cols += ["refined posterior mean", "refined NLL of truth", "refined median NLL of truth", "refined median ESS"]
    lines = [f"Inference quality, {report['scenario']}: {report['windows']} held-out windows, {report['samples']} posterior "
             f"samples, MLE after {report['mle_gradient_steps']} gradient steps. Errors: Euclidean norm of the hidden-parameter "
             "error.", "", "| group | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for g, row in report["table"].items():
        vals = [("-" if row[c] is None else (f"{row[c]:.4f}" if isinstance(row[c], float) else str(row[c]))) for c in cols]
        lines.append(f"| {g} | " + " | ".join(vals) + " |")
    cal = report.get("calibration")
    if cal:
        se, eps = cal.get("standard_error", {}), cal.get("episodes", {})  # absent in reports made before they were
        lines += ["", "Calibration: coverage of the truth by the posterior's 50 % and 90 % highest-density regions "
                  "(percent of windows; nominal 50 / 90). ± is the standard error with each episode's windows one "
                  "cluster (they share its truth): with few held-out episodes it is several points.", "",
                  "| group | windows | episodes | 50 % HDR | 90 % HDR |", "|---|---:|---:|---:|---:|"]
        pm = lambda g, a: f" ± {se[g][a]:.1f}" if se.get(g) and se[g][a] is not None else ""  # noqa: E731
        for g, cov in cal["coverage"].items():
            if cov is not None:
                lines.append(f"| {g} | {report['table'][g]['windows']} | {eps.get(g, '-')} | {cov['0.50']:.1f}{pm(g, '0.50')} | "
                             f"{cov['0.90']:.1f}{pm(g, '0.90')} |")
    if report.get("refinement"):
        rf = report["refinement"]
        lines += ["", f"Refined posterior (importance sampling through the solver, `refinement.py`): {rf['proposals']} proposals "
                  f"per window from q widened {rf['widen']:g}x with {rf['prior_share']:g} of them from the prior; "
                  f"{rf['converged_percent']:.1f} % of the proposals' solves converged. Coverage of the truth by its "
                  "50 % and 90 % highest-density regions, and its mass per mode:", "",
                  "| group | 50 % HDR | 90 % HDR | mass per mode |", "|---|---:|---:|---|"]
        for g, cov in rf["coverage"].items():
            if cov is not None:
                mass = " / ".join(f"{v:.3f}" for v in rf["mode_mass"][g].values())
                lines.append(f"| {g} | {cov['0.50']:.1f} | {cov['0.90']:.1f} | {mass} |")
    fmt = lambda v: "-" if v is None else "(" + ", ".join(f"{x:.3f}" for x in v) + ")"  # noqa: E731
    if report.get("prior"):
        lines += ["", "Learned prior against the true prior (samples labelled by the scenario's `mode_of`): weight, and "
                  "mean of the hidden parameters per mode.", "", "| mode | weight | true weight | mean | true mean |",
                  "|---|---:|---:|---|---|"]
        for m, r in report["prior"].items():
            lines.append(f"| {m} | {r['weight']:.3f} | {r['true_weight']:.3f} | {fmt(r['mean'])} | {fmt(r['true_mean'])} |")
    if report.get("prior_per_human"):
        lines += ["", "Each human's prior (its own modes, its own hidden parameters; the same samples): weight, mean, "
                  "largest error of the mean.", "", "| human | mode | weight | true weight | mean | true mean | largest error |",
                  "|---|---|---:|---:|---|---|---:|"]
        for row in report["prior_per_human"]:
            for m, r in row.items():
                if m != "human":
                    err = "-" if r["max_abs_mean_error"] is None else f"{r['max_abs_mean_error']:.3f}"
                    lines.append(f"| {row['human']} | {m} | {r['weight']:.3f} | {r['true_weight']:.3f} | {fmt(r['mean'])} | "
                                 f"{fmt(r['true_mean'])} | {err} |")
    if report.get("saturation"):
        sat = dict(report["saturation"])
        level = sat.pop("level")
        lines += ["", f"Decoder saturation at the posterior means: windows whose largest pre-tanh output |a| exceeds "
                  f"{level:g} (tanh' < {1 - math.tanh(level) ** 2:.3f}), and the median largest |a|.", "",
                  "| group | windows | saturated % | median max abs(a) |", "|---|---:|---:|---:|"]
        for g, r in sat.items():
            lines.append(f"| {g} | {r['windows']} | {r['saturated_percent']:.1f} | {r['median_max_abs']:.2f} |")
    if report.get("mode_mass"):
        names = list(next(iter(report["mode_mass"].values()))["posterior"])
        lines += ["", "Posterior mass per mode, averaged over each group's windows, beside the share of those windows "
                  "whose truth is in the mode (over a whole dataset, an exact posterior's average is that share).", "",
                  f"| group | windows | posterior mass {' / '.join(names)} | truth {' / '.join(names)} |", "|---|---:|---:|---:|"]
        for g, r in report["mode_mass"].items():
            post = " / ".join(f"{r['posterior'][m]:.3f}" for m in names)
            true = " / ".join(f"{r['truth'][m]:.3f}" for m in names)
            lines.append(f"| {g} | {r['windows']} | {post} | {true} |")
    if report.get("worst_windows"):
        tf = report.get("truth_fit")
        limit = "" if tf is None else (f" (above {tf['threshold']:.0f}, the chi-square quantile {tf['level']:g} of the window's "
                                       f"entries, the model misfits the window at the truth: {tf['misfitted_windows']} of the "
                                       f"{report['windows']} windows)")
        lines += ["", "The windows of largest posterior-mean error: the posterior's heaviest mode and its mass, the "
                  "observation model's squared residuals at the true parameters in units of its variance" + limit + ", and the "
                  "coordinates of the start state and the features of the window outside the training windows' range.", "",
                  "| episode | start | true mode | mean error | NLL of truth | heaviest mode (mass) | misfit at truth | "
                  "outside the training range |", "|---:|---:|---|---:|---:|---|---:|---|"]
        for r in report["worst_windows"]:
            out = r["outside_training_range"]
            out = "-" if out is None else (", ".join(out) or "none")
            fit = r.get("misfit_at_truth", "-")
            fit = "failed" if fit is None else (fit if isinstance(fit, str) else f"{fit:.3g}")
            lines.append(f"| {r['episode']} | {r['start']} | {r['true_mode']} | {r['posterior_mean_error']:.4f} | "
                         f"{r['nll_of_truth']:.1f} | {r['heaviest_mode']} ({r['heaviest_mode_mass']:.3f}) | {fit} | {out} |")
    if "importance_sampling" in report:
        isr = dict(report["importance_sampling"])
        table_is = isr.pop("posteriors", None)
        lines += ["", "Reference posterior by importance sampling: " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in isr.items())]
        if table_is:
            names = [k[5:] for k in next(iter(table_is.values())) if k.startswith("mass_")]
            lines += ["", f"On these {isr['windows']} windows: each posterior's energy distance to the reference (true prior) and "
                      "to the model's exact posterior under its learned prior (the best an encoder can do), the error of "
                      "its mean, its coverage of the truth, and its mass per mode.", "",
                      f"| posterior | ED to reference | the same, unbiased | ED to exact under learned prior | mean error | 50 % HDR | "
                      f"90 % HDR | mass {' / '.join(names)} |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
            for name, r in table_is.items():
                mass = " / ".join(f"{r['mass_' + m]:.3f}" for m in names)
                lines.append(f"| {name} | {r['energy_distance_to_reference']:.4f} | {r['energy_distance_to_reference_unbiased']:.4f} | "
                             f"{'-' if r['energy_distance_to_learned_prior_exact'] is None else format(r['energy_distance_to_learned_prior_exact'], '.4f')} | "
                             f"{r['posterior_mean_error']:.4f} | {r['coverage_50']:.1f} | {r['coverage_90']:.1f} | {mass} |")
            first = next(iter(table_is.values()))
            if "energy_distance_by_true_mode" in first:
                modes = list(first["energy_distance_by_true_mode"])
                lines += ["", "Where the distance to the reference is: its mean over the windows of each true mode, and the "
                          "energy distance of each hidden coordinate's marginal.", "",
                          f"| posterior | ED, windows of true mode {' / '.join(modes)} | ED of coordinate "
                          f"{' / '.join(str(c) for c in range(len(first['energy_distance_per_coordinate'])))} |", "|---|---:|---:|"]
                fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
                for name, r in table_is.items():
                    lines.append(f"| {name} | {' / '.join(fmt(v) for v in r['energy_distance_by_true_mode'].values())} | "
                                 f"{' / '.join(f'{v:.4f}' for v in r['energy_distance_per_coordinate'])} |")
    return "\n".join(lines) + "\n"
