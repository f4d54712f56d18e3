"""Datasets of observation windows from closed-loop ground-truth play.

Every player of every episode plays the scenario's game with the true parameters (receding
horizon, one applied control per solve, warm-started); the episodes are sliced into windows
of ``W`` consecutive observed feature vectors with stride 1: window ``k`` holds the features
of ``x_{k+1} .. x_{k+W}`` and remembers the joint state just before it, ``x_k`` (the initial
state of the game that explains it), the true parameters and the mode. An episode of
``S`` transitions gives ``S + 1 - W`` windows (61 for the intersection).

With ``observation_noise`` (``--observation-noise``: a standard deviation per observed
feature, in the scenario's units, or one for all; default 0) the windows and ``before`` are
what the robot observes: the humans' observed components plus noise drawn once per episode,
step and component from the episode's own stream (seeded by ``(seed, episode)``), the same
draw in a window and in the ``before`` of the windows that start there (``envs/noise.py``).
The episodes themselves are played on the true states. The file keeps the noise level
(``observation_noise``; files without it are noise-free).

Files are ``.npz`` with the arrays and the scenario's ``config()`` as JSON; ``load`` checks
the config against the scenario it is asked for and refuses a mismatch. The first
``train_episodes`` episodes are the training split, the rest validation. Same seed and batch
size, same file.

CLI (numbers are checked: ``--episodes`` and ``--batch-size`` >= 1, ``--train-episodes`` in
``0..episodes``, ``--seed`` >= 0; the path printed is the one written, ``.npz`` appended if
missing)::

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

from bayes_inverse.cli import non_negative_int, positive_int
from bayes_inverse.seeding import episode_seed

from . import noise as obs_noise
from .core import BatchedSimulation
from .scenarios import SCENARIOS, make_scenario
from .scenarios.base import Scenario

#: ``(episodes, training episodes)`` per scenario: each scenario's ``dataset_episodes``
DEFAULT_EPISODES = {name: cls.dataset_episodes for name, cls in SCENARIOS.items()}
FORMAT_VERSION = 1
#: the key of the observation noise's streams (``episode_seed(seed, episode, NOISE_STREAM)``)
NOISE_STREAM = 0x0B5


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
    observation_noise: np.ndarray | None = None  # (F,) the observation noise's standard deviations (None: 0)

    def __post_init__(self):
        if self.observation_noise is None:
            self.observation_noise = np.zeros(len(self.feature_names))
        self.observation_noise = np.asarray(self.observation_noise, dtype=np.float64)

    def __len__(self) -> int:
        return len(self.windows)

    def subset(self, mask: np.ndarray) -> WindowDataset:
        return WindowDataset(self.windows[mask], self.before[mask], self.theta[mask], self.modes[mask], self.episode[mask],
                             self.start[mask], self.config, self.train_episodes, self.feature_names,
                             self.observation_noise)

    def split(self) -> tuple[WindowDataset, WindowDataset]:
        """(training, validation) by episode."""
        train = self.episode < self.train_episodes
        return self.subset(train), self.subset(~train)

    def save(self, path: str | Path, extra: dict[str, np.ndarray] | None = None) -> Path:
        """Write the dataset; returns the path written (``.npz`` appended if missing, as numpy does).
        ``extra``: more arrays to keep in the same file under their own names (``load`` ignores
        them; e.g. ``sleep_simulations.save_episode_simulations``'s latents)."""
        extra = extra or {}
        clash = sorted(set(extra) & (set(_FIELDS) | {"observation_noise"}))
        if clash:
            raise ValueError(f"extra fields may not replace the dataset's own: {clash}")
        path = Path(path).expanduser()
        if not path.name.endswith(".npz"):
            path = path.with_name(path.name + ".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        # kept only where there is noise: a noise-free file is the format it was before
        noise = {"observation_noise": self.observation_noise} if (self.observation_noise > 0).any() else {}
        np.savez_compressed(
            path, windows=self.windows, before=self.before, theta=self.theta, modes=self.modes, episode=self.episode,
            start=self.start, config=json.dumps(self.config, sort_keys=True), train_episodes=self.train_episodes,
            feature_names=json.dumps(list(self.feature_names)), format_version=FORMAT_VERSION, **noise, **extra,
        )
        return path

    @staticmethod
    def load(path: str | Path, scenario: Scenario | None = None) -> WindowDataset:
        """Load a dataset; with ``scenario``, refuse one made for another scenario config.

        Every field is checked (presence, shape, dtype, finiteness, ranges; with ``scenario``
        also the window length, feature, state and parameter sizes and the mode labels):
        ``ValueError`` naming the field, what was expected and what was found.
        """
        with np.load(path, allow_pickle=False) as f:
            missing = [k for k in _FIELDS if k not in f.files]
            if missing:
                raise ValueError(f"{path}: not a window dataset: missing field(s) {missing} (found {sorted(f.files)})")
            fields = {k: f[k] for k in _FIELDS}
            noise = f["observation_noise"] if "observation_noise" in f.files else None
        version = _scalar(path, fields, "format_version", "iu")
        if version != FORMAT_VERSION:
            raise ValueError(f"{path}: dataset format {version}, this version reads {FORMAT_VERSION}")
        config = _json(path, fields, "config", dict)
        if scenario is not None:
            scenario.check_config(config, what=f"dataset {path}")
        feature_names = _json(path, fields, "feature_names", list)
        if not all(isinstance(n, str) for n in feature_names):
            raise ValueError(f"{path}: field 'feature_names' must be a JSON list of strings, found {feature_names!r}")
        train_episodes = _scalar(path, fields, "train_episodes", "iu")
        if train_episodes < 0:
            raise ValueError(f"{path}: field 'train_episodes' must be >= 0, found {train_episodes}")
        windows = _array(path, fields, "windows", 3, "f")
        N, W, F = windows.shape
        if F != len(feature_names):
            raise ValueError(f"{path}: field 'windows' must have {len(feature_names)} features per step "
                             f"(one per entry of 'feature_names'), found shape {windows.shape}")
        before = _array(path, fields, "before", 2, "f", N)
        theta = _array(path, fields, "theta", 2, "f", N)
        modes = _array(path, fields, "modes", 1, "iu", N)
        episode = _array(path, fields, "episode", 1, "iu", N)
        start = _array(path, fields, "start", 1, "iu", N)
        for name, arr in (("modes", modes), ("episode", episode), ("start", start)):
            if (arr < 0).any():
                raise ValueError(f"{path}: field {name!r} must be >= 0, found {int(arr.min())}")
        if scenario is not None:
            want = {"windows": ((N, scenario.window, scenario.feature_dim), windows.shape),
                    "before": ((N, scenario.state_dim), before.shape), "theta": ((N, scenario.game.param_dim), theta.shape)}
            for name, (exp, got) in want.items():
                if exp != got:
                    raise ValueError(f"{path}: field {name!r} must have shape {exp} for scenario {scenario.name!r}, found {got}")
            names = tuple(c.name for c in scenario.observed)
            if tuple(feature_names) != names:
                raise ValueError(f"{path}: field 'feature_names' must be {list(names)} for scenario {scenario.name!r}, "
                                 f"found {feature_names}")
            k = len(scenario.mode_names)
            if (modes >= k).any():
                raise ValueError(f"{path}: field 'modes' must hold labels in 0..{k - 1} for scenario {scenario.name!r}, "
                                 f"found {int(modes.max())}")
        if noise is not None and (noise.shape != (F,) or noise.dtype.kind != "f" or not np.isfinite(noise).all()
                                  or (noise < 0).any()):
            raise ValueError(f"{path}: field 'observation_noise' must hold {F} finite standard deviations >= 0 "
                             f"(one per feature), found {noise!r}")
        return WindowDataset(windows, before, theta, modes, episode, start, config, train_episodes, tuple(feature_names),
                             noise)


_FIELDS = ("windows", "before", "theta", "modes", "episode", "start", "config", "train_episodes", "feature_names",
           "format_version")
_KINDS = {"f": "a floating-point", "iu": "an integer"}


def _array(path, fields: dict, name: str, ndim: int, kinds: str, rows: int | None = None) -> np.ndarray:
    """Field ``name`` checked for its number of axes, dtype kind, rows and (floats) finiteness."""
    arr = fields[name]
    axes = {1: "(N,)", 2: "(N, d)", 3: "(N, W, F)"}[ndim]
    if arr.ndim != ndim:
        raise ValueError(f"{path}: field {name!r} must be a {ndim}-D array {axes}, found shape {arr.shape}")
    if arr.dtype.kind not in kinds:
        raise ValueError(f"{path}: field {name!r} must have {_KINDS[kinds]} dtype, found {arr.dtype}")
    if rows is not None and arr.shape[0] != rows:
        raise ValueError(f"{path}: field {name!r} must have {rows} rows (one per window of 'windows'), found shape {arr.shape}")
    if kinds == "f" and not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{path}: field {name!r} must be finite, found {arr[tuple(bad)]} at index {tuple(int(i) for i in bad)}")
    return arr


def _scalar(path, fields: dict, name: str, kinds: str) -> int:
    arr = fields[name]
    if arr.shape != () or arr.dtype.kind not in kinds:
        raise ValueError(f"{path}: field {name!r} must be {_KINDS[kinds]} scalar, found dtype {arr.dtype} shape {arr.shape}")
    return int(arr)


def _json(path, fields: dict, name: str, kind: type):
    arr = fields[name]
    if arr.shape != () or arr.dtype.kind != "U":
        raise ValueError(f"{path}: field {name!r} must be a JSON string, found dtype {arr.dtype} shape {arr.shape}")
    try:
        value = json.loads(str(arr))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: field {name!r} must be valid JSON ({e})") from None
    if not isinstance(value, kind):
        raise ValueError(f"{path}: field {name!r} must be a JSON {kind.__name__}, found {type(value).__name__}")
    return value


def generate_episodes(scenario: Scenario, episodes: int, seed: int, batch_size: int | None = None,
                      solver_options: SolverOptions | None = None, progress: bool = True, device: str = "cpu",
                      hidden: np.ndarray | None = None):
    """Closed-loop ground-truth episodes: ``states (E, S+1, n)``, ``theta (E, p)``,
    ``modes (E,)`` and the number of fallback steps per episode ``(E,)``. ``hidden (E, h)``: the
    players' hidden parameters in place of the scenario's prior draws (``Scenario.sample_episodes``)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    batch_size = episodes if batch_size is None else batch_size
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    rng = np.random.default_rng(seed)
    x0, theta, modes = scenario.sample_episodes(rng, episodes, hidden)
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
                  train_episodes: int, observation_noise=None, seed: int = 0) -> WindowDataset:
    """All windows (stride 1) of episodes ``states (E, S+1, n)``; with ``observation_noise``,
    as the robot observes them (see the module docstring; ``seed`` seeds the noise streams)."""
    std = obs_noise.noise_std(scenario, observation_noise)
    E, S1, _ = states.shape
    if (std > 0).any():
        z = obs_noise.draw([np.random.default_rng(episode_seed(seed, e, NOISE_STREAM)) for e in range(E)], S1, std)
        states = obs_noise.add_noise(scenario, states, z, scenario.robot)
    W = scenario.window
    starts = np.arange(S1 - W)
    idx = starts[:, None] + 1 + np.arange(W)[None]  # (K, W) state indices of each window
    feats = scenario.observe(states)  # (E, S+1, F)
    windows = feats[:, idx].reshape(E * len(starts), W, -1)
    before = states[:, starts].reshape(E * len(starts), -1)
    ep = np.repeat(np.arange(E), len(starts))
    return WindowDataset(windows, before, theta[ep], modes[ep], ep, np.tile(starts, E), scenario.config(), train_episodes,
                         tuple(c.name for c in scenario.observed), std)


def generate_dataset(scenario: Scenario, episodes: int | None = None, train_episodes: int | None = None, seed: int = 0,
                     observation_noise=None, **kwargs) -> tuple[WindowDataset, dict]:
    """Generate episodes and slice them (with ``observation_noise``, into noisy windows); returns
    the dataset and a summary (timing, fallbacks)."""
    std = obs_noise.noise_std(scenario, observation_noise)  # checked before any episode is played
    d_ep, d_tr = scenario.dataset_episodes
    episodes = d_ep if episodes is None else episodes
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    train_episodes = round(episodes * d_tr / d_ep) if train_episodes is None else train_episodes
    if not 0 <= train_episodes <= episodes:
        raise ValueError(f"train_episodes must be in [0, {episodes}], got {train_episodes}")
    t = time.perf_counter()
    states, theta, modes, fallbacks = generate_episodes(scenario, episodes, seed, **kwargs)
    data = slice_windows(scenario, states, theta, modes, train_episodes, std, seed)
    summary = {"scenario": scenario.name, "episodes": episodes, "train_episodes": train_episodes, "windows": len(data),
               "observation_noise": std.tolist(),
               "seconds": time.perf_counter() - t, "fallback_steps": int(fallbacks.sum()),
               "episodes_with_fallbacks": int((fallbacks > 0).sum()), "seed": seed}
    return data, summary




def main(argv=None) -> None:
    """The CLI (see the module docstring); prints a JSON summary whose ``path`` is the file written."""
    from .scenarios import SCENARIOS

    ap = argparse.ArgumentParser(description="Generate a dataset of observation windows from closed-loop ground-truth play.")
    ap.add_argument("--scenario", default="intersection", choices=sorted(SCENARIOS))
    ap.add_argument("--episodes", type=positive_int, default=None,
                    help="episodes, >= 1 (default: the paper's: 700 intersection, 770 highway, 150 intersection4)")
    ap.add_argument("--train-episodes", type=non_negative_int, default=None,
                    help="episodes of the training split, 0..episodes (default 80 %%)")
    ap.add_argument("--seed", type=non_negative_int, default=0)
    ap.add_argument("--batch-size", type=positive_int, default=None, help="episodes simulated in lockstep, >= 1 (default: all)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--observation-noise", type=float, nargs="+", default=None, metavar="STD",
                    help="standard deviation of the observation noise: one number, or one per observed feature "
                         "(scenario units; default 0)")
    ap.add_argument("--out", required=True, help="output path (.npz is appended if missing)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    episodes = args.episodes if args.episodes is not None else DEFAULT_EPISODES[args.scenario][0]
    if args.train_episodes is not None and args.train_episodes > episodes:
        ap.error(f"argument --train-episodes: must be at most --episodes ({episodes}), got {args.train_episodes}")
    torch.manual_seed(args.seed)
    scenario = make_scenario(args.scenario)
    noise = args.observation_noise
    try:
        std = obs_noise.noise_std(scenario, noise[0] if noise is not None and len(noise) == 1 else noise)
    except ValueError as e:
        ap.error(f"argument --observation-noise: {e}")
    data, summary = generate_dataset(scenario, args.episodes, args.train_episodes, args.seed, observation_noise=std,
                                     batch_size=args.batch_size, progress=not args.quiet, device=args.device)
    path = data.save(args.out)
    summary["path"] = str(path)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
