"""Monte Carlo trials of agents, in lockstep through the native vector environment.

Trials are split into chunks of ``chunk_size``; a chunk's trials run together (one vector
environment of ``chunk_size`` episodes, one batched agent). Chunk ``k`` of an agent is stored as
two files in ``<run>/<agent>/``, each written atomically (a temporary file, then
``os.replace``): ``chunk_<k>.npz`` (trajectories) first, then ``chunk_<k>.jsonl`` (one record
per trial), so a chunk's record file exists only once its trajectories do. A run that is
interrupted resumes by verifying every chunk: a chunk is done only if its ``.npz`` loads and
holds its trials, and its ``.jsonl`` parses and holds one record for each of its trials;
any other chunk (missing, partial or corrupt files) is run again and its files replaced, so no
record is lost or duplicated. Every trial has its own seeds, ``episode_seed(seed, i)`` for its
initial state and hidden parameters and ``episode_seed(seed, i, 1)`` for the agent's randomness
(one stream per episode), and a batched solve treats every instance as if it were alone: so
trial ``i`` sees the same situation under every agent and every backend, and its record does
not depend on the chunk size or on which trials share its chunk; the records of a resumed run
equal those of an uninterrupted one. Run folders written before this layout (one ``<agent>/records.jsonl`` appended per
chunk) are still read, and resumed: their complete chunks are kept.

While it runs, a run holds an exclusive lock on its folder (``<run>/.lock``, ``fcntl.flock``);
a second process that tries to run into the same folder gets ``RunFolderInUse``.

Backends: ``local`` runs the chunks one after the other; ``processes`` runs them in worker
processes on this machine (``process_backend.py``, one per core by default, one torch thread
each); ``ray`` (extra ``ray``) runs them as Ray tasks on a cluster (``ray.init(address=...)`` is
the caller's business), one torch thread per task. All three write the same records.
"""
from __future__ import annotations

import contextlib
import importlib
import json
import os
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import bayes_inverse.agents  # noqa: F401  (registers the paper's agents)
import numpy as np
from bayes_inverse.agents import make
from bayes_inverse.envs.vector_env import BayesInverseVectorEnv
from bayes_inverse.evaluation.profiles import get_profile
from bayes_inverse.solver import compiled_solves

from bayes_inverse.seeding import episode_seed

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: runs are not locked
    fcntl = None

LEGACY_RECORDS = "records.jsonl"
LOCK_FILE = ".lock"


@dataclass(frozen=True)
class TrialSpec:
    """What to run: one agent on ``trials`` trials of a scenario.

    ``plugins``: modules imported before the agent is made (they register agents), also in
    Ray workers. ``profile``: the name of the evaluation profile (``envs/scenarios/profiles.py``)
    that configures the scenario, the environment and the agent. ``compile``: every game
    solve of the chunk runs the solver's compiled kernels (``solver.compiled_solves``; the
    same iterates to rounding, a compile on a process's first solve of each game; see
    ``EvalConfig.compile``)."""

    scenario: str
    agent: str
    trials: int
    seed: int = 0
    chunk_size: int = 250
    agent_kwargs: tuple = ()  # ((key, value), ...)
    plugins: tuple = ()
    profile: str = "default"
    compile: bool = False
    policies: tuple = ()  # ("NAME=PATH", ...): policy files registered as agents (``register_policy_file``)
    observation_noise: tuple = ()  # the robot's observation noise (``spec_noise``); () exact

    def __post_init__(self):
        if not isinstance(self.compile, bool):
            raise ValueError(f"TrialSpec.compile must be a bool, got {self.compile!r}")
        object.__setattr__(self, "observation_noise", canonical_noise(self.observation_noise))
        for name, lo in (("trials", 1), ("chunk_size", 1), ("seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"TrialSpec.{name} must be an integer >= {lo}, got {v!r}")
        get_profile(self.profile).check_scenario(self.scenario)

    @property
    def chunks(self) -> list[tuple[int, int, int]]:
        """``(chunk index, first trial, number of trials)``."""
        out, k = [], 0
        for lo in range(0, self.trials, self.chunk_size):
            out.append((k, lo, min(self.chunk_size, self.trials - lo)))
            k += 1
        return out

    def trial_seed(self, trial: int) -> int:
        """Seed of trial ``trial``'s initial state and hidden parameters."""
        return episode_seed(self.seed, trial)

    def noise_seed(self, trial: int) -> int:
        """Seed of the generator trial ``trial``'s observation noise stream is drawn from."""
        return episode_seed(self.seed, trial, 2)

    def agent_seed(self, trial: int) -> int:
        """Seed of the agent's random stream in trial ``trial``."""
        return episode_seed(self.seed, trial, 1)

    def episodes(self, scenario, first: int, n: int):
        """``(x0 (n, nx), theta (n, p), modes (n,))`` of trials ``first .. first + n - 1``,
        each drawn from its own seed."""
        draws = [scenario.sample_episodes(np.random.default_rng(self.trial_seed(t)), 1) for t in range(first, first + n)]
        return tuple(np.concatenate([d[j] for d in draws]) for j in range(3))


class RunFolderInUse(RuntimeError):
    """Another process holds the lock of a run folder."""


def import_plugins(plugins, policies=()) -> None:
    """Import the plugin modules ``plugins`` and register the policy files ``policies``
    (``"NAME=PATH"`` entries, ``agents.learned.register_policy_file``)."""
    for mod in plugins:
        importlib.import_module(mod)
    if policies:
        from bayes_inverse.agents.learned import register_policy_file

        for entry in policies:
            name, path = split_policy(entry)
            register_policy_file(name, path)


def split_policy(entry: str) -> tuple[str, str]:
    """``(NAME, PATH)`` of a ``"NAME=PATH"`` policy entry; ``ValueError`` for another form."""
    name, sep, path = str(entry).partition("=")
    if not sep or not name or not path:
        raise ValueError(f"a policy is given as NAME=PATH (e.g. mine=runs/ppo/policy.pt), got {entry!r}")
    return name, path


def run_chunk(spec: TrialSpec, k: int, first: int, n: int) -> tuple[list[dict], dict]:
    """Run chunk ``k``: returns the per-trial records and the trajectory arrays."""
    with compiled_solves(spec.compile):
        return _run_chunk(spec, k, first, n)


#: torch threads of a chunk run by a worker process (``processes`` and ``ray`` backends): a
#: second thread buys nothing for one solver process, and more busy threads than cores slow
#: every process down many times (``docs/benchmarks.md``)
TASK_THREADS = 1


def canonical_noise(noise) -> tuple[float, ...]:
    """A configuration's observation noise as stored: a tuple of floats, ``()`` where every entry
    is 0 (exact observations); ``ValueError`` for anything but numbers."""
    try:
        values = tuple(float(v) for v in (noise or ()))
    except (TypeError, ValueError):
        raise ValueError(f"observation_noise must be a sequence of numbers, got {noise!r}") from None
    return () if all(v == 0 for v in values) else values


def spec_noise(noise: tuple):
    """The environments' ``observation_noise`` of a configuration's tuple: ``()`` exact, one
    number for every feature, or one per observed feature."""
    noise = tuple(float(v) for v in noise)
    return 0.0 if not noise else noise[0] if len(noise) == 1 else noise


def run_chunk_task(spec: TrialSpec, k: int, first: int, n: int, threads: int = TASK_THREADS) -> tuple[list[dict], dict]:
    """``run_chunk`` in a worker process, with ``threads`` torch threads."""
    import torch

    torch.set_num_threads(threads)
    return run_chunk(spec, k, first, n)


def _run_chunk(spec: TrialSpec, k: int, first: int, n: int) -> tuple[list[dict], dict]:
    import_plugins(spec.plugins, spec.policies)
    profile = get_profile(spec.profile)
    sc = profile.scenario(spec.scenario)
    agent = make(spec.agent, sc, seed=spec.seed, **{**profile.agent_kwargs(spec.scenario), **dict(spec.agent_kwargs)})
    # the truth reaches the agent only if it declares that it reads it (GT, the first-window GT warm-up);
    # the paper's protocol: full-length episodes, contact recorded (min_distance) but not the end
    noise = spec_noise(spec.observation_noise)
    env = BayesInverseVectorEnv(num_envs=n, scenario=sc, oracle=agent.oracle_use is not None, terminate_on_contact=False,
                                observation_noise=noise, **profile.env_kwargs())
    t0 = time.perf_counter()
    x0, theta, modes = spec.episodes(sc, first, n)
    # noisy: each trial's noise from its own stream, whatever its batch-mates and chunking
    seed = [spec.noise_seed(t) for t in range(first, first + n)] if env.sim.noisy else spec.trial_seed(first)
    obs, info = env.reset(seed=seed, options={"x0": x0, "theta": theta, "modes": modes})
    agent.reset(obs, info, seeds=[spec.agent_seed(t) for t in range(first, first + n)])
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
        for key in ("belief_centers", "belief_weights", "estimates", "prior_sample"):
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


# ---------------------------------------------------------------------------------------------
# the run folder's lock

_held: dict[str, list] = {}  # resolved folder -> [open lock file, depth] (this process)
_held_guard = threading.Lock()


@contextlib.contextmanager
def run_folder_lock(folder: Path):
    """Hold the exclusive lock of run folder ``folder`` (``folder/.lock``) for the ``with`` block.

    Non-blocking: raises ``RunFolderInUse`` naming the holder's pid if another process holds it.
    Re-entrant within a process (``run_study`` holds it around the ``run_trials`` calls)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = str(folder.resolve())
    with _held_guard:  # the flock is non-blocking: holding the guard while taking it cannot deadlock
        if key in _held:
            _held[key][1] += 1
        else:
            f = open(folder / LOCK_FILE, "a+")
            if fcntl is not None:
                try:
                    fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    f.seek(0)
                    pid = f.read().strip() or "unknown"
                    f.close()
                    raise RunFolderInUse(f"run folder {folder} is in use by another process (pid {pid})") from None
            f.seek(0)
            f.truncate()
            f.write(f"{os.getpid()}\n")
            f.flush()
            _held[key] = [f, 1]
    try:
        yield
    finally:
        with _held_guard:
            entry = _held[key]
            entry[1] -= 1
            release = entry[1] == 0
            if release:
                del _held[key]
        if release:
            f = entry[0]
            with contextlib.suppress(OSError):
                f.seek(0)
                f.truncate()
            f.close()  # closing releases the flock


# ---------------------------------------------------------------------------------------------
# chunk files

def _chunk_paths(agent_dir: Path, k: int) -> tuple[Path, Path]:
    return agent_dir / f"chunk_{k}.npz", agent_dir / f"chunk_{k}.jsonl"


def _parse_lines(text: str) -> tuple[list[dict], int]:
    """The records of a JSON-lines text and the number of unreadable lines."""
    recs, bad = [], 0
    for line in text.splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            bad += 1
            continue
        if isinstance(rec, dict) and "trial" in rec:
            recs.append(rec)
        else:
            bad += 1
    return recs, bad


def _legacy_records(agent_dir: Path) -> list[dict]:
    """Records of the old layout (``records.jsonl``, appended per chunk); unreadable lines are skipped."""
    path = agent_dir / LEGACY_RECORDS
    if not path.exists():
        return []
    return _parse_lines(path.read_text(errors="replace"))[0]


def _chunk_records_ok(recs: list[dict], spec: TrialSpec, k: int, first: int, n: int) -> bool:
    if len(recs) != n:
        return False
    return (sorted(r.get("trial") for r in recs) == list(range(first, first + n))
            and all(r.get("chunk") == k and r.get("agent") == spec.agent and r.get("scenario") == spec.scenario for r in recs))


def _npz_ok(path: Path, first: int, n: int) -> bool:
    if not path.exists():
        return False
    try:
        with np.load(path) as z:
            arrays = {name: z[name] for name in z.files}  # reads (and CRC-checks) every member
    except Exception:
        return False
    trials = arrays.get("trials")
    return trials is not None and np.array_equal(trials, np.arange(first, first + n))


def verified_chunks(agent_dir: Path, spec: TrialSpec) -> dict[int, list[dict]]:
    """The records (in trial order) of each chunk of ``spec`` whose trajectories and every
    trial's record are present and readable; other chunks are left out."""
    agent_dir = Path(agent_dir)
    legacy = None
    done = {}
    for k, first, n in spec.chunks:
        npz, jsonl = _chunk_paths(agent_dir, k)
        if not _npz_ok(npz, first, n):
            continue
        if jsonl.exists():
            try:
                recs, bad = _parse_lines(jsonl.read_text())
            except (OSError, UnicodeDecodeError):
                continue
            if bad:
                continue
        else:  # a folder of the old layout
            if legacy is None:
                legacy = {}
                for r in _legacy_records(agent_dir):
                    legacy.setdefault(r.get("chunk"), {})[r["trial"]] = r  # the last copy of a trial
            recs = list(legacy.get(k, {}).values())
        if _chunk_records_ok(recs, spec, k, first, n):
            done[k] = sorted(recs, key=lambda r: r["trial"])
    return done


def completed_chunks(agent_dir: Path, spec: TrialSpec) -> set[int]:
    """The chunks of ``spec`` whose trajectories and every trial's record are present and readable."""
    return set(verified_chunks(agent_dir, spec))


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _atomic_write(path: Path, write) -> None:
    """``write(file)`` into a temporary file beside ``path``, then rename it onto ``path``."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    _fsync_dir(path.parent)


def _write(agent_dir: Path, k: int, records: list[dict], arrays: dict) -> None:
    npz, jsonl = _chunk_paths(agent_dir, k)
    jsonl.unlink(missing_ok=True)  # a stale record file must never pair with new trajectories
    _atomic_write(npz, lambda f: np.savez_compressed(f, **arrays))
    text = "".join(json.dumps(rec) + "\n" for rec in records).encode()
    _atomic_write(jsonl, lambda f: f.write(text))


def _remove_temporaries(agent_dir: Path) -> None:
    for p in agent_dir.glob(".chunk_*.tmp"):
        with contextlib.suppress(OSError):
            p.unlink()


BACKENDS = ("local", "processes", "ray")


def run_trials(spec: TrialSpec, out_dir: Path, backend: str = "local", progress: bool = True,
               workers: int | None = None) -> list[dict]:
    """Run (or resume) ``spec`` into ``out_dir/<agent>/``; returns its records, one per trial in order.

    ``workers``: processes of the ``processes`` backend (default: one per core).
    Holds the lock of ``out_dir`` (``RunFolderInUse`` if another process holds it)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "processes":
        from .process_backend import check_workers

        workers = check_workers(workers)
    out_dir = Path(out_dir)
    with run_folder_lock(out_dir):
        agent_dir = out_dir / spec.agent
        agent_dir.mkdir(parents=True, exist_ok=True)
        _remove_temporaries(agent_dir)
        done = completed_chunks(agent_dir, spec)
        todo = [c for c in spec.chunks if c[0] not in done]
        bar = None
        if progress and todo and backend != "ray":
            from tqdm import tqdm

            bar = tqdm(total=sum(c[2] for c in todo), desc=f"{spec.agent}", unit="trial")
        try:
            if backend == "local":
                finished = ((k, *run_chunk(spec, k, first, n)) for k, first, n in todo)
            elif backend == "processes":
                from .process_backend import run_chunks_in_processes

                finished = run_chunks_in_processes(run_chunk_task, spec, todo, workers)
            else:
                from .ray_backend import run_chunks_on_ray

                finished = run_chunks_on_ray(run_chunk_task, spec, todo)
            for k, records, arrays in finished:
                _write(agent_dir, k, records, arrays)
                if bar is not None:
                    bar.update(len(records))
        finally:
            if bar is not None:
                bar.close()
        done = verified_chunks(agent_dir, spec)
    missing = [k for k, _, _ in spec.chunks if k not in done]
    if missing:  # pragma: no cover - a bug or another writer, not a state a run leaves
        raise RuntimeError(f"{agent_dir}: chunks {missing[:10]} incomplete after the run")
    return [r for k, _, _ in spec.chunks for r in done[k]]


def load_records(agent_dir: Path) -> list[dict]:
    """The records of an agent's folder, each trial once, in trial order.

    Reads the chunk record files (``chunk_<k>.jsonl``) and, for folders of the old layout,
    ``records.jsonl`` (a chunk file wins over it). Unreadable lines of a chunk file are skipped
    with a warning (resume the run to redo that chunk)."""
    agent_dir = Path(agent_dir)
    by_trial = {r["trial"]: r for r in _legacy_records(agent_dir)}  # a trial written twice keeps its last copy
    files = sorted(agent_dir.glob("chunk_*.jsonl"), key=lambda p: int(p.stem.split("_")[1]))
    for f in files:
        recs, bad = _parse_lines(f.read_text(errors="replace"))
        if bad:
            warnings.warn(f"{f}: skipped {bad} unreadable record line(s); resume the run to redo this chunk", stacklevel=2)
        by_trial.update((r["trial"], r) for r in recs)
    return [by_trial[t] for t in sorted(by_trial)]


def load_arrays(agent_dir: Path) -> dict:
    """The trajectory arrays of all chunks of an agent, concatenated in trial order."""
    files = sorted(Path(agent_dir).glob("chunk_*.npz"), key=lambda p: int(p.stem.split("_")[1]))
    parts = [dict(np.load(f)) for f in files]
    if not parts:
        return {}
    keys = set.intersection(*(set(p) for p in parts))
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}
