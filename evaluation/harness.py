"""Monte Carlo trials of agents, in lockstep through the native vector environment.

Trials are split into chunks of ``chunk_size``; a chunk's trials run together (one vector
environment of ``chunk_size`` episodes, one batched agent) and its per-trial records are
appended to ``<agent>/records.jsonl`` when it finishes, with its trajectories in
``<agent>/chunk_<k>.npz``. A run that is interrupted resumes at the first missing chunk, and
the records of a resumed run equal those of an uninterrupted one: chunk ``k`` is seeded by
``SeedSequence([seed, k])`` (initial states, hidden parameters, the agent's randomness), so
trial ``i`` sees the same situation under every agent and every backend.

Backends: ``local`` runs the chunks one after the other; ``ray`` (extra ``ray``) runs them as
Ray tasks on a cluster (``ray.init(address=...)`` is the caller's business) and writes the same
records.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import bayes_inverse.agents  # noqa: F401  (registers the paper's agents)
import numpy as np
from bayes_inverse.agents import make
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv


@dataclass(frozen=True)
class TrialSpec:
    """What to run: one agent on ``trials`` trials of a scenario."""

    scenario: str
    agent: str
    trials: int
    seed: int = 0
    chunk_size: int = 250
    agent_kwargs: tuple = ()  # ((key, value), ...)

    @property
    def chunks(self) -> list[tuple[int, int, int]]:
        """``(chunk index, first trial, number of trials)``."""
        out, k = [], 0
        for lo in range(0, self.trials, self.chunk_size):
            out.append((k, lo, min(self.chunk_size, self.trials - lo)))
            k += 1
        return out

    def chunk_seed(self, k: int) -> int:
        return int(np.random.SeedSequence([self.seed, k]).generate_state(1)[0])


def run_chunk(spec: TrialSpec, k: int, first: int, n: int) -> tuple[list[dict], dict]:
    """Run chunk ``k``: returns the per-trial records and the trajectory arrays."""
    seed = spec.chunk_seed(k)
    env = BayesInverseVectorEnv(num_envs=n, scenario=spec.scenario)
    sc = env.scenario
    agent = make(spec.agent, sc, seed=seed, **dict(spec.agent_kwargs))
    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed)
    agent.reset(obs, info)
    sim = env.sim
    cost = np.zeros(n)
    robot_fallbacks = np.zeros(n, dtype=int)
    extras: dict[str, list] = {}
    for _ in range(sc.episode_steps):
        actions = agent.act(obs, info)
        obs, rew, term, trunc, info = env.step(actions)
        cost -= rew
        step = getattr(agent, "last_step", {}) or {}
        robot_fallbacks += np.asarray(step.get("fallback", np.zeros(n, dtype=bool)), dtype=int)
        for key in ("belief_centers", "belief_weights", "estimates"):
            if key in step:
                extras.setdefault(key, []).append(step[key])
    seconds = time.perf_counter() - t0
    states = sim.states.cpu().numpy()
    theta = sim.theta.cpu().numpy()
    records = []
    r = sc.robot
    for i in range(n):
        records.append({
            "agent": spec.agent, "scenario": spec.scenario, "trial": first + i, "chunk": k,
            "mode": int(sim.modes[i]), "min_distance": float(sim.min_distance[i, r].min()),
            "robot_cost": float(cost[i]), "robot_fallback_steps": int(robot_fallbacks[i]),
            "human_fallback_steps": int(sim.fallbacks[i]), "clipped_actions": int(sim.clipped[i]),
            "hidden_parameters": sc.hidden(theta[i]).tolist(), "initial_state": states[i, 0].tolist(),
            "seconds_per_trial": seconds / n,
        })
    arrays = {"states": states, "theta": theta, "modes": sim.modes.cpu().numpy(), "trials": np.arange(first, first + n)}
    for key, v in extras.items():
        arrays[key] = np.stack(v, 1)
    return records, arrays


def completed_chunks(agent_dir: Path) -> set[int]:
    path = agent_dir / "records.jsonl"
    if not path.exists():
        return set()
    done = set()
    for line in path.read_text().splitlines():
        if line.strip():
            done.add(json.loads(line)["chunk"])
    return {k for k in done if (agent_dir / f"chunk_{k}.npz").exists()}


def _write(agent_dir: Path, k: int, records: list[dict], arrays: dict) -> None:
    np.savez_compressed(agent_dir / f"chunk_{k}.npz", **arrays)
    with open(agent_dir / "records.jsonl", "a") as f:
        for rec in records:
            f.write(json.dumps(rec) + "\n")


def run_trials(spec: TrialSpec, out_dir: Path, backend: str = "local", progress: bool = True) -> list[dict]:
    """Run (or resume) ``spec`` into ``out_dir/<agent>/``; returns all its records."""
    agent_dir = Path(out_dir) / spec.agent
    agent_dir.mkdir(parents=True, exist_ok=True)
    done = completed_chunks(agent_dir)
    todo = [c for c in spec.chunks if c[0] not in done]
    if backend == "local":
        bar = None
        if progress and todo:
            from tqdm import tqdm

            bar = tqdm(total=sum(c[2] for c in todo), desc=f"{spec.agent}", unit="trial")
        for k, first, n in todo:
            records, arrays = run_chunk(spec, k, first, n)
            _write(agent_dir, k, records, arrays)
            if bar is not None:
                bar.update(n)
        if bar is not None:
            bar.close()
    elif backend == "ray":
        from .ray_backend import run_chunks_on_ray

        for k, records, arrays in run_chunks_on_ray(spec, todo):
            _write(agent_dir, k, records, arrays)
    else:
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    return load_records(agent_dir)


def load_records(agent_dir: Path) -> list[dict]:
    path = Path(agent_dir) / "records.jsonl"
    if not path.exists():
        return []
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    # a chunk written twice (an interrupted write, then a rerun) keeps its last copy
    by_trial = {r["trial"]: r for r in recs}
    return [by_trial[t] for t in sorted(by_trial)]


def load_arrays(agent_dir: Path) -> dict:
    """The trajectory arrays of all chunks of an agent, concatenated in trial order."""
    files = sorted(Path(agent_dir).glob("chunk_*.npz"), key=lambda p: int(p.stem.split("_")[1]))
    parts = [dict(np.load(f)) for f in files]
    if not parts:
        return {}
    keys = set.intersection(*(set(p) for p in parts))
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


