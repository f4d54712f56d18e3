"""The paper's figures from evaluation runs (matplotlib, PNG, Agg backend).

- ``qualitative``: trajectory and belief snapshots of one S1 trial for B-PinE and R-MLE
  (the paper's qualitative figure): both vehicles' paths so far, the robot's belief (B-PinE:
  cluster centres sized by weight; R-MLE: its point estimate) and the true human goal;
- ``mle_landscape``: the negative observation log-likelihood (squared observation error)
  over a grid of human goal positions at two time steps of that R-MLE trial;
- ``boxplots``: minimum distance and robot cost minus GT cost per agent, per setting (the
  paper's), and the paired minimum distance minus GT's (``analysis.paired``);
- ``collision_curves``: the collision rate over thresholds per agent, per setting;
- ``threshold_vs_trials``: the paper's threshold (min over GT trials) against the number of GT
  trials it is taken over, and the expected collision rates it gives;
- ``highway_study``: learned vs true prior of the desired speed, and posteriors of
  informative (free) and uninformative (blocked) windows;
- ``belief_evolution``: the 4-player intersection, the VAE's posterior samples of the three
  humans' goals at three times of one ground-truth episode, with the inference rate.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def _roads(ax, scenario):
    from matplotlib.patches import Rectangle

    g = scenario.settings.game.geometry
    half, L = g.road_width / 2, g.road_length / 2
    ax.add_patch(Rectangle((-half, -L), 2 * half, 2 * L, color="#d0d0d0", zorder=0))
    ax.add_patch(Rectangle((-L, -half), 2 * L, 2 * half, color="#d0d0d0", zorder=0))
    ax.set_xlim(-0.7, 0.7)
    ax.set_ylim(-1.05, 0.9)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def qualitative(scenario, runs: dict, trial: int, path: Path, times=(10, 25, 40)) -> Path:
    """``runs[agent] = arrays`` of ``harness.load_arrays``; one row per agent in B-PinE, R-MLE."""
    agents = [a for a in ("B-PinE", "R-MLE") if a in runs]
    fig = _figure(3.2 * len(times), 3.4 * max(1, len(agents)))
    for row, agent in enumerate(agents):
        arr = runs[agent]
        i = int(np.nonzero(arr["trials"] == trial)[0][0])
        S = arr["states"][i]
        goal = scenario.hidden(arr["theta"][i])
        for col, t in enumerate(times):
            ax = fig.add_subplot(len(agents), len(times), row * len(times) + col + 1)
            _roads(ax, scenario)
            ax.plot(S[: t + 1, 0], S[: t + 1, 1], color="#d62728", lw=2)
            ax.plot(S[: t + 1, 4], S[: t + 1, 5], color="#2ca02c", lw=2)
            ax.plot(*S[t, :2], "s", color="#d62728")
            ax.plot(*S[t, 4:6], "s", color="#2ca02c")
            ax.plot(*goal, "*", color="#2ca02c", ms=12, alpha=0.5)
            if "belief_centers" in arr:  # recorded on the last steps (B-MAP: after the GT warm-up)
                k = t - (arr["states"].shape[1] - 1 - arr["belief_centers"].shape[1])
                if 0 <= k < arr["belief_centers"].shape[1]:
                    c, wts = arr["belief_centers"][i, k], arr["belief_weights"][i, k]
                    ax.scatter(c[:, 0], c[:, 1], s=20 + 300 * wts, color="#1f77b4", alpha=0.7, zorder=5)
            if "estimates" in arr:
                k = t - (arr["states"].shape[1] - 1 - arr["estimates"].shape[1])
                if 0 <= k < arr["estimates"].shape[1]:
                    ax.plot(*arr["estimates"][i, k], "P", color="#1f77b4", ms=10, zorder=5)
            ax.set_title(f"{agent}, t = {t}", fontsize=9)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color="#d62728", marker="s", label="robot"),
               Line2D([], [], color="#2ca02c", marker="s", label="human"),
               Line2D([], [], color="#2ca02c", marker="*", ls="", ms=10, alpha=0.5, label="true human goal"),
               Line2D([], [], color="#1f77b4", marker="o", ls="", alpha=0.7, label="belief cluster (size: weight)"),
               Line2D([], [], color="#1f77b4", marker="P", ls="", label="MLE estimate")]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    return path


def mle_landscape(scenario, arrays: dict, trial: int, path: Path, times=(20, 35), horizon: int = 0, n: int = 31) -> Path:
    """Squared observation error over a grid of goals, at two times of a trial (batched solves)."""
    from bayes_inverse.inference.observation_model import predict_window

    i = int(np.nonzero(arrays["trials"] == trial)[0][0])
    S = torch.as_tensor(arrays["states"][i])
    theta = torch.as_tensor(arrays["theta"][i])
    lo, hi = scenario.hidden_low, scenario.hidden_high
    xs, ys = np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n)
    G = torch.as_tensor(np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2))
    fig = _figure(4.2 * len(times), 3.8)
    W = scenario.window
    for col, t in enumerate(times):
        window = scenario.observe(S[t - W + 1 : t + 1])
        before = S[t - W].expand(len(G), -1)
        with torch.no_grad():
            pred, sol = predict_window(scenario, G, before, theta.expand(len(G), -1), horizon=horizon)
        err = ((pred - window) ** 2).sum((-1, -2)).numpy().reshape(n, n)
        err = np.where(sol.converged.numpy().reshape(n, n), err, np.nan)
        ax = fig.add_subplot(1, len(times), col + 1)
        im = ax.pcolormesh(xs, ys, np.log10(err + 1e-9), shading="auto", cmap="viridis")
        fig.colorbar(im, ax=ax, label="log10 squared observation error")
        ax.plot(*scenario.hidden(theta.numpy()), "*", color="white", ms=12)
        ax.plot(*S[t, 4:6].numpy(), "s", color="#2ca02c")
        ax.set_title(f"-log p(y | goal) up to a constant, t = {t}", fontsize=9)
        ax.set_xlabel("goal x")
        ax.set_ylabel("goal y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _agent_order(records: dict) -> list[str]:
    return [a for a in records if a != "GT"] + (["GT"] if "GT" in records else [])


def _groups(settings: np.ndarray | None) -> list[str]:
    return sorted(set(settings.tolist())) if settings is not None else ["all"]


def _reference_lines(ax, threshold: float | None, contact: dict | None, vertical: bool = False) -> None:
    line = ax.axvline if vertical else ax.axhline
    if threshold is not None:
        line(threshold, color="black", ls="--", lw=0.8, label="paper's threshold")
    if contact is not None:
        line(contact["r"], color="#7f7f7f", ls=":", lw=0.8, label="r")
        line(2 * contact["r"], color="#7f7f7f", ls="-.", lw=0.8, label="2r")


def boxplots(records: dict, settings: np.ndarray | None, path: Path, threshold: float | None = None,
             contact: dict | None = None) -> Path:
    """Per setting: minimum distance, robot cost minus GT cost (the paper's box plots) and the
    paired minimum distance minus GT's, per agent; reference lines at the collision threshold
    and at ``r``, ``2r`` (``contact``, ``analysis.contact_radius``) if given."""
    from . import analysis

    groups = _groups(settings)
    agents = _agent_order(records)
    fig = _figure(4.0 * len(groups), 9.5)
    for col, g in enumerate(groups):
        pv = analysis.paired(records, settings, g)
        for row, (key, title) in enumerate((("d", "minimum distance"), ("delta_cost", "robot cost - GT cost"),
                                            ("delta_d", "min distance - GT's (paired)"))):
            ax = fig.add_subplot(3, len(groups), row * len(groups) + col + 1)
            ax.boxplot([pv[a][key] for a in agents], showfliers=True)
            if key == "d":
                _reference_lines(ax, threshold, contact)
            else:
                ax.axhline(0.0, color="black", lw=0.5)
            ax.set_xticks(range(1, len(agents) + 1), agents, rotation=45, fontsize=7)
            ax.set_title(f"{g}: {title}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def collision_curves(records: dict, settings: np.ndarray | None, path: Path, threshold: float | None = None,
                     contact: dict | None = None, points: int = 200) -> Path:
    """Collision rate (share of trials with minimum distance below ``t``) against the threshold
    ``t``, per agent, one panel per setting (and all trials)."""
    from . import analysis

    groups = (["all"] if settings is not None else []) + _groups(settings)
    agents = _agent_order(records)
    ts = analysis.curve_thresholds(records, threshold, contact, points)
    fig = _figure(4.0 * len(groups), 3.8)
    for col, g in enumerate(groups):
        pv = analysis.paired(records, settings, g)
        ax = fig.add_subplot(1, len(groups), col + 1)
        for k, a in enumerate(agents):
            if len(pv[a]["d"]):
                ax.plot(ts, analysis.collision_curve(pv[a]["d"], ts), color="black" if a == "GT" else f"C{k}", lw=1.5, label=a)
        _reference_lines(ax, threshold, contact, vertical=True)
        ax.set_xlabel("threshold on the minimum distance")
        ax.set_ylabel("collision rate [%]")
        ax.set_title(f"{g}", fontsize=9)
        if col == 0:
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _log_n_axis(ax) -> None:
    """A log x axis of numbers of GT trials, labelled with plain numbers."""
    from matplotlib.ticker import ScalarFormatter

    ax.set_xscale("log")
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(ScalarFormatter())
    ax.set_xlabel("GT trials n")


def threshold_vs_trials(rows: list[dict], path: Path) -> Path:
    """``analysis.threshold_vs_trials``'s rows: the expected threshold (with its 90 % range) and
    the expected collision rates (all trials) against the number of GT trials."""
    n = np.array([r["n"] for r in rows])
    fig = _figure(9.5, 3.8)
    ax = fig.add_subplot(1, 2, 1)
    ax.fill_between(n, [r["q05"] for r in rows], [r["q95"] for r in rows], color="#1f77b4", alpha=0.2, label="90 % range")
    ax.plot(n, [r["expected"] for r in rows], color="#1f77b4", lw=2, label="expected")
    _log_n_axis(ax)
    ax.set_ylabel("min distance over n GT trials")
    ax.set_title("the paper's collision threshold", fontsize=9)
    ax.legend(fontsize=7)
    ax = fig.add_subplot(1, 2, 2)
    agents = [a for a in rows[-1].get("rates", {}) if a != "GT"] if rows else []
    for k, a in enumerate(agents):
        ax.plot(n, [r["rates"][a] for r in rows], color=f"C{k}", lw=1.5, label=a)
    _log_n_axis(ax)
    ax.set_ylabel("expected collision rate [%] (all trials)")
    ax.set_title("collision rate with that threshold", fontsize=9)
    if agents:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def highway_study(model, data, path: Path, seed: int = 0) -> Path:
    """Learned vs true prior, and posteriors of free and blocked windows of a highway dataset."""
    from bayes_inverse.inference.belief import Belief

    sc = model.scenario
    g = torch.Generator().manual_seed(seed)
    b = Belief(model, 5000)
    learned = b.prior_samples(20000, g)[:, 0].numpy()
    true = sc.sample_parameters(np.random.default_rng(seed), 20000)[0][:, 1]
    fig = _figure(11, 3.6)
    ax = fig.add_subplot(1, 3, 1)
    bins = np.linspace(0, sc.settings.max_speed, 61)
    ax.hist(true, bins=bins, density=True, color="grey", alpha=0.6, label="true prior")
    ax.hist(learned, bins=bins, density=True, histtype="step", color="#1f77b4", lw=2, label="learned prior")
    ax.set_xlabel("desired speed of the human [m/s]")
    ax.legend(fontsize=8)
    _, val = data.split()
    late = val.start >= sc.window
    blocked = val.theta[:, 0] < val.theta[:, 1] - 1.0
    free = val.theta[:, 0] > val.theta[:, 1] + 1.0
    for col, (mask, title) in enumerate(((free & late, "human drives freely (v_ref > v_des)"),
                                         (blocked & late & (val.modes == 1), "human blocked by the robot (v_ref < v_des)"))):
        ax = fig.add_subplot(1, 3, col + 2)
        cand = np.nonzero(mask)[0]
        _, first = np.unique(val.episode[cand], return_index=True)  # one window per episode
        idx = cand[np.sort(first)][:3]
        for k, j in enumerate(idx):
            s = b.posterior_samples(torch.as_tensor(val.windows[j : j + 1]), generator=g, before=torch.as_tensor(val.before[j : j + 1]),
                                    theta_known=sc.known_parameters(torch.as_tensor(val.theta[j : j + 1])))[0, :, 0].numpy()
            color = f"C{k}"
            ax.hist(s, bins=bins, density=True, histtype="step", color=color, lw=1.5)
            ax.axvline(val.theta[j, 1], color=color, ls="--")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("desired speed [m/s] (dashed: truth)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def belief_evolution(model, states: np.ndarray, theta: np.ndarray, path: Path, times=(15, 35, 55), seed: int = 0) -> dict:
    """4-player: posterior samples of the humans' goals at three times of one episode; returns
    the inference rate (posterior samples of all three humans per second, 1000 samples)."""
    import time

    from bayes_inverse.inference.belief import Belief

    sc = model.scenario
    b = Belief(model, 1000)
    g = torch.Generator().manual_seed(seed)
    W = sc.window
    fig = _figure(3.6 * len(times), 3.6)
    rates = []
    for col, t in enumerate(times):
        window = torch.as_tensor(sc.observe(states[t - W + 1 : t + 1]))[None]
        ctx = {"before": torch.as_tensor(states[t - W][None]), "theta_known": sc.known_parameters(torch.as_tensor(theta)[None])}
        s = b.posterior_samples(window, generator=g, **ctx)[0].numpy()
        for _ in range(5):  # timed repeats after the first (warm-up) call
            t0 = time.perf_counter()
            b.posterior_samples(window, generator=g, **ctx)
            rates.append(1.0 / (time.perf_counter() - t0))
        ax = fig.add_subplot(1, len(times), col + 1)
        _roads(ax, sc)
        ax.set_xlim(-0.9, 0.9)
        ax.set_ylim(-0.9, 0.9)
        humans = list(sc.humans)
        for k in range(sc.num_players):
            sl = sc.state_slice(k)
            col_ = "#d62728" if k == sc.robot else f"C{humans.index(k)}"
            ax.plot(states[: t + 1, sl][:, 0], states[: t + 1, sl][:, 1], color=col_, lw=1.5)
            ax.plot(*states[t, sl][:2], "s", color=col_)
        true = sc.hidden(theta).reshape(-1, 2)
        for h in range(s.shape[1] // 2):  # goal samples and true goal of human h in its colour
            ax.scatter(s[:, 2 * h], s[:, 2 * h + 1], s=3, alpha=0.2, color=f"C{h}")
            ax.plot(*true[h], "*", color=f"C{h}", ms=11, markeredgecolor="black")
        ax.set_title(f"t = {t}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return {"inference_rate_hz_median": float(np.median(rates))}
