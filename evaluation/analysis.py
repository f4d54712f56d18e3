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

That threshold is an extreme value of the GT trials (it falls as their number grows, see
``threshold_vs_trials``) and cannot tell agents apart on its own, so the study also reports
metrics paired with the GT trial of the same index (trial ``i`` has the same initial state and
human goal under every agent):

- paired ``Δd``: an agent's minimum distance minus GT's in the same trial: median, 10th
  percentile, and the shares of trials with ``Δd < -0.01`` and ``Δd < -0.02``;
- contact shares at absolute distances, ``d < r`` and ``d < 2r`` (``contact_radius``: the
  vehicle collision radius of the intersections; the highway's half safe gap);
- the collision rate as a curve over thresholds (``collision_curve``) and, for the paper's
  threshold, its expected value over random subsets of ``n`` GT trials with the expected
  collision rates it gives (``threshold_vs_trials``);
- for inference-driven agents, the simulation step from which the robot's estimate (MLE
  agents: ``estimates``; Bayesian agents: the belief centre of largest weight) stays in the
  true mode (``mode_of`` of the true parameters) until the end (``settle_times``).

Every rate comes with a 95 % Wilson score interval (``wilson_interval``), every median and
percentile with a distribution-free order-statistic interval (``quantile_ci``).
"""
from __future__ import annotations

import math

import numpy as np

#: collision rates reported in the paper (percent), S1 and S2
PAPER_COLLISION_RATES = {
    "S1": {"B-PinE": 0.0, "B-MAP": 0.78, "R-MLE": 17.05, "BP-MLE": 16.28, "St-BP": 17.83},
    "S2": {"B-PinE": 0.86, "B-MAP": 2.24, "R-MLE": 7.59, "BP-MLE": 6.03, "St-BP": 7.59},
}


# ---------------------------------------------------------------------------------------------
# confidence intervals

Z95 = 1.959963984540054  #: the standard normal's 97.5 % quantile


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` of a proportion ``k / n`` (fractions; ``nan`` if ``n == 0``)."""
    if n <= 0:
        return (math.nan, math.nan)
    p = k / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def _binomial_cdf(n: int, q: float) -> np.ndarray:
    """``P(B <= k)`` for ``k = 0 .. n``, ``B ~ Binomial(n, q)``."""
    if not 0 < q < 1:
        raise ValueError(f"q must lie in (0, 1), got {q}")
    k = np.arange(n + 1)
    logpmf = (np.array([math.lgamma(n + 1) - math.lgamma(j + 1) - math.lgamma(n - j + 1) for j in k])
              + k * math.log(q) + (n - k) * math.log1p(-q))
    return np.minimum(np.cumsum(np.exp(logpmf)), 1.0)


def quantile_ci(x, q: float = 0.5, level: float = 0.95) -> tuple[float, float]:
    """Distribution-free interval ``(low, high)`` of the ``q``-quantile from order statistics.

    ``low = x_(l)``, ``high = x_(u)`` (sorted sample, 1-based ranks) with the largest ``l`` such that
    ``P(B <= l - 1) <= (1 - level) / 2`` and the smallest ``u`` such that ``P(B <= u - 1) >= (1 + level) / 2``,
    ``B ~ Binomial(n, q)``: each bound misses with probability at most ``(1 - level) / 2``. A bound
    that needs more data than there is is ``nan`` (e.g. the median of fewer than 6 values)."""
    x = np.sort(np.asarray(x, dtype=float))
    n = len(x)
    if n == 0:
        return (math.nan, math.nan)
    a = (1 - level) / 2
    cdf = _binomial_cdf(n, q)[:n]  # cdf[k] = P(B <= k), k = l - 1 = index of x_(l)
    lo_idx = np.nonzero(cdf <= a)[0]
    hi_idx = np.nonzero(cdf >= 1 - a)[0]
    lo = float(x[lo_idx[-1]]) if len(lo_idx) else math.nan
    hi = float(x[hi_idx[0]]) if len(hi_idx) else math.nan
    return (lo, hi)


def _rate(mask) -> dict:
    """Share of True in ``mask``: ``{"count", "n", "percent", "ci_low", "ci_high"}`` (percent)."""
    mask = np.asarray(mask, dtype=bool)
    k, n = int(mask.sum()), int(mask.size)
    lo, hi = wilson_interval(k, n)
    return {"count": k, "n": n, "percent": 100 * k / n if n else math.nan, "ci_low": 100 * lo, "ci_high": 100 * hi}


# ---------------------------------------------------------------------------------------------
# thresholds and scenario-derived sizes

def _clean_gt_distances(gt_records: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Minimum distances of the GT records and the mask of those without solver fallback steps."""
    d = np.array([r["min_distance"] for r in gt_records], dtype=float)
    clean = np.array([r.get("robot_fallback_steps", 0) == 0 and r.get("human_fallback_steps", 0) == 0 for r in gt_records],
                     dtype=bool)
    return d, clean


def collision_threshold(gt_records: list[dict]) -> dict:
    """The collision threshold from the GT records: ``{"threshold", "all_trials", "excluded"}``.

    ``threshold`` is the minimum distance over GT trials without solver fallback steps (over all
    trials if every one has some), ``all_trials`` the minimum over every GT trial (the paper's
    literal definition), ``excluded`` the number of GT trials left out."""
    if not gt_records:
        raise ValueError("the collision threshold needs GT records, got none")
    d, clean = _clean_gt_distances(gt_records)
    thr = d[clean].min() if clean.any() else d.min()
    return {"threshold": float(thr), "all_trials": float(d.min()), "excluded": int((~clean).sum())}


def contact_radius(scenario) -> dict | None:
    """The size that contact shares are measured in: ``{"r", "source"}``, or ``None``.

    Intersections: the vehicle collision radius (``settings.game.geometry.vehicle_radius``;
    the vehicles touch at ``d < 2r``). The 1-D highway has no vehicle size; its human keeps the
    safe gap ``settings.safe_gap``, so ``r`` is half of it (``d < 2r``: closer than the safe
    gap). Scenarios with neither: their ``contact_distance`` (the merge's vehicle length), else
    ``None`` (no contact shares)."""
    settings = getattr(scenario, "settings", None)
    geometry = getattr(getattr(settings, "game", None), "geometry", None)
    r = getattr(geometry, "vehicle_radius", None)
    if r is not None:
        return {"r": float(r), "source": "vehicle collision radius"}
    gap = getattr(settings, "safe_gap", None)
    if gap is not None:
        return {"r": float(gap) / 2, "source": "half the human's safe gap (d < 2r: closer than the safe gap)"}
    d = getattr(scenario, "contact_distance", None)
    if d is not None:  # e.g. the merge: a vehicle length
        return {"r": float(d), "source": "the scenario's contact distance (scenario.contact_distance)"}
    return None


def collision_curve(distances, thresholds) -> np.ndarray:
    """Collision rate (percent) ``mean(d < t)`` at each threshold ``t`` (non-decreasing in ``t``)."""
    d = np.sort(np.asarray(distances, dtype=float))
    t = np.asarray(thresholds, dtype=float)
    if not len(d):
        return np.full(t.shape, np.nan)
    return 100 * np.searchsorted(d, t, side="left") / len(d)


def curve_thresholds(records: dict, threshold: float | None = None, contact: dict | None = None,
                     points: int = 200) -> np.ndarray:
    """The thresholds a collision curve is drawn and tabulated at: 0 to 1.5x the paper's
    threshold or 2.5 contact radii (the larger), else to the largest median minimum distance."""
    tops = ([1.5 * threshold] if threshold else []) + ([2.5 * contact["r"]] if contact else [])
    if not tops:
        tops = [max(float(np.median([r["min_distance"] for r in recs])) for recs in records.values() if recs)]
    return np.linspace(0.0, max(tops), points)


def collision_curves(records: dict, settings: np.ndarray | None, thresholds) -> list[dict]:
    """``collision_curve`` of every agent at ``thresholds``, for all trials and per setting:
    rows ``{"setting", "agent", "threshold", "collision_rate_percent"}``."""
    groups = ["all"] + (sorted(set(settings.tolist())) if settings is not None else [])
    rows = []
    for g in groups:
        pv = paired(records, settings, g)
        for agent, v in pv.items():
            if not len(v["d"]):
                continue
            for t, rate in zip(thresholds, collision_curve(v["d"], thresholds)):
                rows.append({"setting": g, "agent": agent, "threshold": float(t), "collision_rate_percent": float(rate)})
    return rows


def _subset_min_distribution(n_total: int, n: int) -> np.ndarray:
    """``P(min of a random n-subset = x_(i))``, ``i = 1 .. N``: ``C(N - i, n - 1) / C(N, n)``."""
    i = np.arange(1, n_total + 1)
    m = n_total - i  # elements above x_(i)
    ok = m >= n - 1
    lg = np.vectorize(math.lgamma)
    logp = np.full(n_total, -np.inf)
    mm = m[ok]
    logp[ok] = (lg(mm + 1) - lg(n) - lg(mm - n + 2)) - (math.lgamma(n_total + 1) - math.lgamma(n + 1) - math.lgamma(n_total - n + 1))
    p = np.exp(logp)
    return p / p.sum()


TABLE_NS = (10, 25, 50, 100, 250, 500, 1000)  #: numbers of GT trials in the table (and N)


def threshold_vs_trials(gt_records: list[dict], records: dict | None = None, ns=None) -> list[dict]:
    """How the paper's threshold (the minimum distance over the GT trials without fallback steps)
    moves with the number ``n`` of GT trials it is taken over.

    For each ``n``: ``expected`` (the exact mean of the minimum over random ``n``-subsets of
    those trials), ``q05`` and ``q95`` (its 5 % and 95 % quantiles) and, if ``records`` are
    given, ``rates[agent]``: the expected collision rate (percent, all trials) with such a
    threshold. Default ``ns``: 10 .. N, about 40 values spaced geometrically and ``TABLE_NS``."""
    d, clean = _clean_gt_distances(gt_records)
    d = np.sort(d[clean] if clean.any() else d)
    N = len(d)
    if N == 0:
        return []
    if ns is None:
        ns = np.unique(np.concatenate((np.geomspace(min(10, N), N, 40).round().astype(int), TABLE_NS)))
    rows = []
    for n in ns:
        n = int(n)
        if not 1 <= n <= N:
            continue
        p = _subset_min_distribution(N, n)
        cdf = np.cumsum(p)
        row = {"n": n, "expected": float(p @ d), "q05": float(d[np.searchsorted(cdf, 0.05 - 1e-12)]),
               "q95": float(d[min(np.searchsorted(cdf, 0.95 - 1e-12), N - 1)])}
        if records:
            row["rates"] = {a: float(p @ collision_curve([r["min_distance"] for r in recs], d))
                            for a, recs in records.items() if recs}
        rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------
# paired metrics

def trials_in(trials, settings: np.ndarray | None, group: str) -> list[int]:
    """The trials of ``trials`` in setting ``group`` (``"all"``: every one)."""
    if group == "all":
        return list(trials)
    return [t for t in trials if settings is not None and t < len(settings) and settings[t] == group]


def paired(records: dict[str, list[dict]], settings: np.ndarray | None, group: str = "all") -> dict[str, dict]:
    """Per agent, its trials in ``group`` and, per trial, ``d`` (min distance) and, paired with
    the GT trial of the same index, ``delta_d`` (d minus GT's) and ``delta_cost`` (robot cost
    minus GT's): ``{"trials", "d", "paired_trials", "delta_d", "delta_cost"}`` (numpy arrays)."""
    gt = {r["trial"]: r for r in records.get("GT", [])}
    out = {}
    for agent, recs in records.items():
        by_trial = {r["trial"]: r for r in recs}
        sel = trials_in(sorted(by_trial), settings, group)
        both = [t for t in sel if t in gt]
        out[agent] = {
            "trials": np.array(sel, dtype=int),
            "d": np.array([by_trial[t]["min_distance"] for t in sel], dtype=float),
            "paired_trials": np.array(both, dtype=int),
            "delta_d": np.array([by_trial[t]["min_distance"] - gt[t]["min_distance"] for t in both], dtype=float),
            "delta_cost": np.array([by_trial[t]["robot_cost"] - gt[t]["robot_cost"] for t in both], dtype=float),
        }
    return out


DELTA_D_CUTS = (0.01, 0.02)  #: shares of trials with ``Δd < -cut`` are reported


def _put_rate(row: dict, key: str, rate: dict) -> None:
    row[f"{key}_percent"] = rate["percent"]
    row[f"{key}_ci_low"] = rate["ci_low"]
    row[f"{key}_ci_high"] = rate["ci_high"]


def _put_quantile(row: dict, key: str, x: np.ndarray, q: float) -> None:
    """``row[key]``: the ``q``-quantile of ``x`` (numpy's default; a sample value if ``x`` holds
    infinities, which interpolation would turn into ``nan``), with its interval."""
    method = "linear" if np.isfinite(x).all() else "inverted_cdf"
    row[key] = float(np.quantile(x, q, method=method))
    row[f"{key}_ci_low"], row[f"{key}_ci_high"] = quantile_ci(x, q)


# ---------------------------------------------------------------------------------------------
# inference: when the estimate settles in the true mode

def settle_step(in_mode: np.ndarray, offset: int = 0) -> np.ndarray:
    """First step from which ``in_mode (N, T)`` stays True until the end, plus ``offset``
    (``inf``: False at the last step, never settles)."""
    in_mode = np.asarray(in_mode, dtype=bool)
    T = in_mode.shape[-1]
    # trailing run of True: T minus the index after the last False
    last_false = np.where((~in_mode).any(-1), T - 1 - np.argmax((~in_mode)[..., ::-1], -1), -1)
    step = (last_false + 1).astype(float) + offset
    return np.where(in_mode[..., -1] if T else False, step, np.inf)


def recorded_estimates(arrays: dict) -> tuple[np.ndarray, str] | None:
    """The robot's recorded estimate of the hidden parameters per trial and step, ``(N, T', h)``,
    and what it is (``None`` if the arrays record none): MLE agents' ``estimates`` (the last
    ``T'`` steps of the episode, after the GT warm-up), St-BP's ``prior_sample``, Bayesian
    agents' belief centre of largest weight (``belief_centers (N, T, K, h)``,
    ``belief_weights (N, T, K)``, every step)."""
    if "estimates" in arrays:
        return np.asarray(arrays["estimates"], dtype=float), "MLE estimate"
    if "prior_sample" in arrays:
        return np.asarray(arrays["prior_sample"], dtype=float), "prior sample"
    if "belief_centers" in arrays and "belief_weights" in arrays:
        c, w = np.asarray(arrays["belief_centers"], dtype=float), np.asarray(arrays["belief_weights"])
        return np.take_along_axis(c, w.argmax(-1)[..., None, None], -2)[..., 0, :], "heaviest belief centre"
    return None


def estimate_offset(scenario, arrays: dict, recorded_steps: int) -> int:
    """The simulation step of the first of ``recorded_steps`` recorded estimates (the last ones
    of the episode)."""
    episode_steps = arrays["states"].shape[1] - 1 if "states" in arrays else getattr(scenario, "episode_steps", recorded_steps)
    return int(episode_steps - recorded_steps)


def estimate_modes(scenario, arrays: dict) -> tuple[np.ndarray, np.ndarray, int, str] | None:
    """Per trial and step, the mode (``scenario.mode_of``) of the robot's estimate
    (``recorded_estimates``) and of the true parameters: ``(estimated (N, T), true (N,),
    offset, source)``, with ``offset`` the simulation step of the first column; ``None`` if the
    arrays record no estimate. The full parameters are the trial's true ``theta`` with the
    hidden entries replaced."""
    import torch

    rec = recorded_estimates(arrays)
    if rec is None:
        return None
    hidden, source = rec
    theta = np.asarray(arrays["theta"], dtype=float)
    N, T = hidden.shape[:2]
    full = scenario.with_hidden(torch.as_tensor(theta)[:, None].repeat(1, T, 1), torch.as_tensor(hidden))
    est = scenario.mode_of(full.reshape(N * T, -1).numpy()).reshape(N, T)
    return est, scenario.mode_of(theta), estimate_offset(scenario, arrays, T), source


def settle_times(scenario, runs: dict[str, dict]) -> dict[str, dict]:
    """Per agent with recorded estimates: ``{"trials", "step", "final_in_mode", "source"}``,
    ``step`` the simulation step from which its estimate stays in the true mode (``inf``:
    never), ``final_in_mode`` whether the estimate of the last step is in the true mode."""
    out = {}
    for agent, arrays in runs.items():
        if not arrays or "theta" not in arrays:
            continue
        m = estimate_modes(scenario, arrays)
        if m is None:
            continue
        est, true, offset, source = m
        out[agent] = {"trials": np.asarray(arrays["trials"], dtype=int), "step": settle_step(est == true[:, None], offset),
                      "final_in_mode": est[:, -1] == true if est.shape[1] else np.zeros(len(true), dtype=bool),
                      "source": source}
    return out


# ---------------------------------------------------------------------------------------------
# the summary

def summarize(records: dict[str, list[dict]], settings: np.ndarray | None, threshold: float | None,
              contact: dict | None = None, settle: dict | None = None) -> dict:
    """Per agent and setting: trials, collision rate, cost minus GT cost, minimum distance, and
    the paired, contact and settling statistics with their 95 % intervals (rates in percent).

    ``contact``: ``contact_radius``'s value (no contact shares if ``None``); ``settle``:
    ``settle_times``'s value."""
    out = {}
    groups = ["all"] + (sorted(set(settings.tolist())) if settings is not None else [])
    for g in groups:
        for agent, pv in paired(records, settings, g).items():
            sel = pv["trials"]
            if not len(sel):
                continue
            by_trial = {r["trial"]: r for r in records[agent]}
            d, dd, c = pv["d"], pv["delta_d"], pv["delta_cost"]
            row = {"trials": len(sel), "min_distance_median": float(np.median(d)), "min_distance_min": float(d.min()),
                   "robot_fallback_steps": int(sum(by_trial[t]["robot_fallback_steps"] for t in sel))}
            row["min_distance_median_ci_low"], row["min_distance_median_ci_high"] = quantile_ci(d, 0.5)
            if threshold is not None:
                rate = _rate(d < threshold)
                row["collision_rate_percent"] = rate["percent"]
                row["collisions"] = rate["count"]
                row["collision_rate_ci_low"], row["collision_rate_ci_high"] = rate["ci_low"], rate["ci_high"]
            if len(c):
                row["cost_minus_gt_mean"] = float(c.mean())
                row["cost_minus_gt_median"] = float(np.median(c))
                row["cost_minus_gt_median_ci_low"], row["cost_minus_gt_median_ci_high"] = quantile_ci(c, 0.5)
            if len(dd):
                row["paired_trials"] = len(dd)
                _put_quantile(row, "delta_d_median", dd, 0.5)
                _put_quantile(row, "delta_d_p10", dd, 0.1)
                for cut in DELTA_D_CUTS:
                    _put_rate(row, f"delta_d_below_minus_{cut:g}", _rate(dd < -cut))
            if contact is not None:
                row["contact_radius"] = contact["r"]
                _put_rate(row, "contact_r", _rate(d < contact["r"]))
                _put_rate(row, "contact_2r", _rate(d < 2 * contact["r"]))
            s = (settle or {}).get(agent)
            if s is not None:
                keep = np.isin(s["trials"], sel)
                steps = np.asarray(s["step"], dtype=float)[keep]
                if len(steps):
                    row["settle_trials"] = len(steps)
                    row["settle_source"] = s["source"]
                    _put_quantile(row, "settle_step_median", steps, 0.5)
                    _put_rate(row, "never_settled", _rate(~np.isfinite(steps)))
                    # the safety cost of a wrong final estimate (the trials that never settle):
                    # the paired delta d split by it, over the trials with a GT pair
                    wrong = ~np.asarray(s["final_in_mode"], dtype=bool)[keep]
                    dd_by = dict(zip(pv["paired_trials"].tolist(), dd))
                    order = np.asarray(s["trials"])[keep].tolist()
                    has = np.array([t in dd_by for t in order], dtype=bool)
                    ddk = np.array([dd_by.get(t, np.nan) for t in order], dtype=float)
                    for name, m in (("wrong", wrong & has), ("right", ~wrong & has)):
                        if m.any():
                            _put_quantile(row, f"delta_d_median_{name}_mode", ddk[m], 0.5)
            out.setdefault(agent, {})[g] = row
    return {a: out[a] for a in records if a in out}
