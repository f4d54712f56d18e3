"""Datasets of observation windows from closed-loop ground-truth play.

Every player of every episode plays the scenario's game with the true parameters (receding
horizon, one applied control per solve, warm-started); the episodes are sliced into windows
of ``W`` consecutive observed feature vectors with stride 1: window ``k`` holds the features
of ``x_{k+1} .. x_{k+W}`` and remembers the joint state just before it, ``x_k`` (the initial
state of the game that explains it), the true parameters and the mode. An episode of
``S`` transitions gives ``S + 1 - W`` windows (61 for the intersection).

Files are ``.npz`` with the arrays and the scenario's ``config()`` as JSON; ``load`` checks
the config against the scenario it is asked for and refuses a mismatch. The first
``train_episodes`` episodes are the training split, the rest validation. Same seed and batch
size, same file.

CLI::

    python -m bayes_inverse.envs.datasets --scenario intersection --out data/intersection.npz
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from bayes_inverse.solver import SolverOptions

from .core import BatchedSimulation
from .scenarios import make_scenario
from .scenarios.base import Scenario

#: paper defaults: 700 intersection episodes (560 train), 20,000 highway windows
DEFAULT_EPISODES = {"intersection": (700, 560), "highway": (770, 616), "intersection4": (150, 120)}
FORMAT_VERSION = 1


@dataclass
class WindowDataset:
    windows: np.ndarray  # (N, W, F) observed features
    before: np.ndarray  # (N, n) joint state just before each window
    theta: np.ndarray  # (N, p) true parameters
    modes: np.ndarray  # (N,) mode labels
    episode: np.ndarray  # (N,) episode index
    start: np.ndarray  # (N,) time index of the state before the window
    config: dict  # scenario config
    train_episodes: int
    feature_names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.windows)

    def subset(self, mask: np.ndarray) -> WindowDataset:
        return WindowDataset(self.windows[mask], self.before[mask], self.theta[mask], self.modes[mask], self.episode[mask],
                             self.start[mask], self.config, self.train_episodes, self.feature_names)

    def split(self) -> tuple[WindowDataset, WindowDataset]:
        """(training, validation) by episode."""
        train = self.episode < self.train_episodes
        return self.subset(train), self.subset(~train)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path, windows=self.windows, before=self.before, theta=self.theta, modes=self.modes, episode=self.episode,
            start=self.start, config=json.dumps(self.config, sort_keys=True), train_episodes=self.train_episodes,
            feature_names=json.dumps(list(self.feature_names)), format_version=FORMAT_VERSION,
        )
        return path

    @staticmethod
    def load(path: str | Path, scenario: Scenario | None = None) -> WindowDataset:
        """Load a dataset; with ``scenario``, refuse one made for another scenario config."""
        with np.load(path, allow_pickle=False) as f:
            if int(f["format_version"]) != FORMAT_VERSION:
                raise ValueError(f"{path}: dataset format {int(f['format_version'])}, this version reads {FORMAT_VERSION}")
            config = json.loads(str(f["config"]))
            if scenario is not None:
                scenario.check_config(config, what=f"dataset {path}")
            return WindowDataset(f["windows"], f["before"], f["theta"], f["modes"], f["episode"], f["start"], config,
                                 int(f["train_episodes"]), tuple(json.loads(str(f["feature_names"]))))


def generate_episodes(scenario: Scenario, episodes: int, seed: int, batch_size: int | None = None,
                      solver_options: SolverOptions | None = None, progress: bool = True, device: str = "cpu"):
    """Closed-loop ground-truth episodes: ``states (E, S+1, n)``, ``theta (E, p)``,
    ``modes (E,)`` and the number of fallback steps per episode ``(E,)``."""
    rng = np.random.default_rng(seed)
    x0, theta, modes = scenario.sample_episodes(rng, episodes)
    batch_size = batch_size or episodes
    out_states, out_fb = [], []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes * scenario.episode_steps, desc=f"{scenario.name} episodes", unit="step", smoothing=0.1)
    for lo in range(0, episodes, batch_size):
        hi = min(lo + batch_size, episodes)
        sim = BatchedSimulation(scenario, hi - lo, external=(), solver_options=solver_options, device=device)
        sim.reset(rng, x0=x0[lo:hi], theta=theta[lo:hi], modes=modes[lo:hi])
        while not sim.done:
            sim.step({})
            if bar is not None:
                bar.update(hi - lo)
        out_states.append(sim.states.cpu().numpy())
        out_fb.append(sim.fallbacks.cpu().numpy())
    if bar is not None:
        bar.close()
    return np.concatenate(out_states), theta, modes, np.concatenate(out_fb)


def slice_windows(scenario: Scenario, states: np.ndarray, theta: np.ndarray, modes: np.ndarray,
                  train_episodes: int) -> WindowDataset:
    """All windows (stride 1) of episodes ``states (E, S+1, n)``."""
    E, S1, _ = states.shape
    W = scenario.window
    starts = np.arange(S1 - W)
    idx = starts[:, None] + 1 + np.arange(W)[None]  # (K, W) state indices of each window
    feats = scenario.observe(states)  # (E, S+1, F)
    windows = feats[:, idx].reshape(E * len(starts), W, -1)
    before = states[:, starts].reshape(E * len(starts), -1)
    ep = np.repeat(np.arange(E), len(starts))
    return WindowDataset(windows, before, theta[ep], modes[ep], ep, np.tile(starts, E), scenario.config(), train_episodes,
                         tuple(c.name for c in scenario.observed))


def generate_dataset(scenario: Scenario, episodes: int | None = None, train_episodes: int | None = None, seed: int = 0,
                     **kwargs) -> tuple[WindowDataset, dict]:
    """Generate episodes and slice them; returns the dataset and a summary (timing, fallbacks)."""
    d_ep, d_tr = DEFAULT_EPISODES.get(scenario.name, (100, 80))
    episodes = episodes or d_ep
    train_episodes = round(episodes * d_tr / d_ep) if train_episodes is None else train_episodes
    if not 0 <= train_episodes <= episodes:
        raise ValueError(f"train_episodes must be in [0, {episodes}], got {train_episodes}")
    t = time.perf_counter()
    states, theta, modes, fallbacks = generate_episodes(scenario, episodes, seed, **kwargs)
    data = slice_windows(scenario, states, theta, modes, train_episodes)
    summary = {"scenario": scenario.name, "episodes": episodes, "train_episodes": train_episodes, "windows": len(data),
               "seconds": time.perf_counter() - t, "fallback_steps": int(fallbacks.sum()),
               "episodes_with_fallbacks": int((fallbacks > 0).sum()), "seed": seed}
    return data, summary


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Generate a dataset of observation windows from closed-loop ground-truth play.")
    ap.add_argument("--scenario", default="intersection", help="intersection | highway | intersection4")
    ap.add_argument("--episodes", type=int, default=None, help="episodes (default: the paper's: 700 intersection, 770 highway)")
    ap.add_argument("--train-episodes", type=int, default=None, help="episodes of the training split (default 80 %%)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-size", type=int, default=None, help="episodes simulated in lockstep (default: all)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", required=True, help="output .npz path")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    torch.manual_seed(args.seed)
    scenario = make_scenario(args.scenario)
    data, summary = generate_dataset(scenario, args.episodes, args.train_episodes, args.seed, batch_size=args.batch_size,
                                     progress=not args.quiet, device=args.device)
    path = data.save(args.out)
    summary["path"] = str(path)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
