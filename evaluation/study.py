"""The evaluation study: run agents over trials, then the tables and figures (``evaluate.py``'s core)."""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from bayes_inverse.agents import PAPER_AGENTS, available, oracle_use
from bayes_inverse.envs import SCENARIOS
from bayes_inverse.envs.noise import noise_std
from bayes_inverse.evaluation.profiles import PROFILES, get_profile

from . import analysis, figures, tables
from .harness import (
    BACKENDS,
    TrialSpec,
    canonical_noise,
    import_plugins,
    load_arrays,
    run_folder_lock,
    run_trials,
    spec_noise,
)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Evaluation settings.

    Attributes:
        scenario: scenario name (a key of ``SCENARIOS``).
        agents: registered agent names (GT is added when settings or costs need it).
        trials: trials per agent.
        seed: seeds every chunk of trials (see ``harness``).
        chunk_size: trials run in lockstep per chunk (and resumed per chunk).
        backend: ``local`` (chunks one after the other), ``processes`` (worker processes on this
            machine, one torch thread each) or ``ray``.
        figures: write the figures.
        plugins: modules imported before the agents are looked up (they register agents);
            stored in ``config.json`` so that a resumed run imports them again.
        profile: the evaluation profile (``envs/scenarios/profiles.py``: ``default``, the
            project's own evaluation; ``original``, the original code's evaluation script;
            ``bounded-vae``, the default one with the bounded intersection VAE),
            which configures the scenario, the environment and the agents.
        policies: learned policy files evaluated as agents, ``"NAME=PATH"`` entries (PATH
            absolute; ``evaluate.py --policy``), registered before the agents are looked up.
        compile: every game solve runs the solver's compiled kernels (``SolverOptions.compile``,
            ``solver.compiled_solves``): same results to rounding, a compile (or a trace, with
            inductor's disk cache warm) per game in each process; at chunks of 64 trials it was
            measured slower, not faster (``docs/benchmarks.md``).
        observation_noise: the robot's observation noise, a standard deviation per observed
            feature of the scenario (in its units) or one for all (``()``: exact observations;
            ``envs/noise.py``), each trial's noise from a stream of its own (``harness``).
    """

    scenario: str = "intersection"
    agents: tuple[str, ...] = PAPER_AGENTS
    trials: int = 1500
    seed: int = 0
    chunk_size: int = 250
    backend: str = "local"
    figures: bool = True
    plugins: tuple[str, ...] = ()
    profile: str = "default"
    compile: bool = False
    policies: tuple[str, ...] = ()
    observation_noise: tuple[float, ...] = ()


def check_config(cfg: EvalConfig) -> None:
    """Raise ``ValueError`` for a configuration that cannot run (imports ``cfg.plugins`` and
    registers ``cfg.policies`` first), or with an agent that cannot act in its scenario
    (``preflight``)."""
    if cfg.scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {cfg.scenario!r}; scenarios are {sorted(SCENARIOS)}")
    for name, lo in (("trials", 1), ("chunk_size", 1), ("seed", 0)):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    if not isinstance(cfg.compile, bool):
        raise ValueError(f"compile must be a bool, got {cfg.compile!r}")
    if cfg.backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {cfg.backend!r}")
    if not cfg.agents:
        raise ValueError("no agents to evaluate")
    if cfg.profile not in PROFILES:
        raise ValueError(f"unknown profile {cfg.profile!r}; profiles are {sorted(PROFILES)}")
    PROFILES[cfg.profile].check_scenario(cfg.scenario)
    if canonical_noise(cfg.observation_noise) != tuple(cfg.observation_noise):
        raise ValueError(f"observation_noise must be a tuple of numbers, () for none, got {cfg.observation_noise!r}")
    if cfg.observation_noise:
        noise_std(PROFILES[cfg.profile].scenario(cfg.scenario), spec_noise(cfg.observation_noise))
    import_plugins(cfg.plugins, cfg.policies)
    unknown = [a for a in cfg.agents if a not in available()]
    if unknown:
        raise ValueError(f"unknown agents {unknown}; registered agents: {available()}")
    preflight(cfg)


def preflight(cfg: EvalConfig) -> None:
    """Make every agent of ``cfg`` for its scenario (under its profile) and let it act once on a
    first observation: ``ValueError`` naming the agent if it cannot be made, fails, or returns
    actions of the wrong shape or not finite. Run before a run folder exists, so that a plugin
    or policy made for another scenario fails here and not partway through a run."""
    from bayes_inverse.agents import make
    from bayes_inverse.agents.registry import factory
    from bayes_inverse.envs.vector_env import BayesInverseVectorEnv

    profile = get_profile(cfg.profile)
    sc = profile.scenario(cfg.scenario)
    for name in dict.fromkeys(("GT",) + tuple(cfg.agents)):
        key = (name, cfg.scenario, cfg.profile, cfg.seed, factory(name))
        if key in _PREFLIGHTED:  # checked already in this process (the CLI checks, then run_study)
            continue
        try:
            agent = make(name, sc, seed=cfg.seed, **profile.agent_kwargs(cfg.scenario))
            env = BayesInverseVectorEnv(num_envs=1, scenario=sc, oracle=agent.oracle_use is not None,
                                        terminate_on_contact=False, observation_noise=spec_noise(cfg.observation_noise),
                                        **profile.env_kwargs())
            obs, info = env.reset(seed=cfg.seed)
            agent.reset(obs, info, seeds=[cfg.seed])
            a = np.asarray(agent.act(obs, info))
        except Exception as e:  # what the agent raised, said before the run starts
            raise ValueError(f"agent {name!r} cannot run on scenario {cfg.scenario!r} (profile {cfg.profile!r}): "
                             f"{type(e).__name__}: {e}") from e
        shape = env.action_space.shape
        if a.shape != shape or not np.isfinite(a.astype(np.float64)).all():
            raise ValueError(f"agent {name!r} on scenario {cfg.scenario!r}: its first action has shape {a.shape} "
                             f"(expected {shape}) or is not finite: {a.tolist()}")
        _PREFLIGHTED.add(key)


_PREFLIGHTED: set = set()


def config_from_json(d: dict) -> EvalConfig:
    """The ``EvalConfig`` of a ``config.json``."""
    fields = {f.name for f in dataclasses.fields(EvalConfig)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(f"unknown configuration entries {unknown}")
    d = dict(d)
    for key in ("agents", "plugins", "policies", "observation_noise"):
        if key in d:
            d[key] = tuple(d[key])
    return EvalConfig(**d)


class RunFolderMismatch(ValueError):
    """A run folder holds a run of another configuration or model than the one asked for."""


def agents_model(cfg: EvalConfig) -> dict:
    """The shipped VAE checkpoint the configuration's agents load: ``{"checkpoint": name,
    "sha256": ...}`` (``sha256`` ``None`` where none is shipped under that name). A run folder
    keeps it in ``model.json``, so that a run is not resumed with another model."""
    from bayes_inverse.inference.checkpoints import shipped_sha256

    profile = get_profile(cfg.profile)
    name = profile.model_name(profile.scenario(cfg.scenario))
    return {"checkpoint": name, "sha256": shipped_sha256(name)}


def run_study(cfg: EvalConfig, out: Path, progress: bool = True, workers: int | None = None) -> dict:
    """Run (or resume) the study ``cfg`` into the run folder ``out`` (``workers``: processes of
    the ``processes`` backend, default one per core; not part of the stored configuration).

    The configuration is checked before ``out`` is created; ``out/config.json`` holds it, and a
    folder holding another configuration is refused. The folder is locked for the whole run
    (``harness.RunFolderInUse`` if another process runs into it). ``out/model.json`` records the
    shipped checkpoint the agents load (``agents_model``, whether or not an agent of the run
    loads it); a folder whose run loaded another one is refused too, and so is a folder with
    trials but no ``model.json`` (``RunFolderMismatch``, a ``ValueError``)."""
    check_config(cfg)
    out = Path(out)
    with run_folder_lock(out):
        return _run_study(cfg, out, progress, workers)


def _run_study(cfg: EvalConfig, out: Path, progress: bool, workers: int | None = None) -> dict:
    cfg_path = out / "config.json"
    if cfg_path.exists():
        stored = json.loads(cfg_path.read_text())
        # entries added to EvalConfig after the run was started take this run's values
        stored = {**{k: v for k, v in _jsonable(cfg).items() if k not in stored}, **stored}
        if stored != _jsonable(cfg):
            raise RunFolderMismatch(f"{out} holds a run with another configuration ({stored}); use a new --out")
    model = agents_model(cfg)
    model_path = out / "model.json"
    if model_path.exists():
        stored = json.loads(model_path.read_text())
        if stored != model:
            raise RunFolderMismatch(f"{out} holds a run whose agents loaded the model {stored}, where this "
                                    f"configuration's load {model} (a shipped checkpoint or the profile changed); "
                                    f"use a new --out")
    elif any(out.glob("*/chunk_*.jsonl")):
        raise RunFolderMismatch(
            f"{out} holds trials of a run that did not record the model its agents loaded (no model.json: started "
            f"before run folders recorded it), and this configuration's load {model}. If that is the model the run "
            f"used, write {json.dumps(model)} to {model_path} and resume; otherwise use a new --out")
    for path, value in ((cfg_path, _jsonable(cfg)), (model_path, model)):
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(value, indent=2))
        tmp.replace(path)
    agents = list(dict.fromkeys(("GT",) + tuple(cfg.agents)))
    scenario = get_profile(cfg.profile).scenario(cfg.scenario)
    records, timing = {}, {}
    for agent in agents:
        spec = TrialSpec(cfg.scenario, agent, cfg.trials, cfg.seed, cfg.chunk_size, plugins=tuple(cfg.plugins),
                         profile=cfg.profile, compile=cfg.compile, policies=tuple(cfg.policies),
                         observation_noise=tuple(cfg.observation_noise))
        t = time.perf_counter()
        records[agent] = run_trials(spec, out, backend=cfg.backend, progress=progress, workers=workers)
        timing[agent] = time.perf_counter() - t
    gt_arrays = load_arrays(out / "GT")
    threshold, thr = None, None
    settings = scenario.trial_settings(gt_arrays["states"], gt_arrays["modes"])
    if settings is not None:  # the paper's study: settings and its collision threshold
        thr = analysis.collision_threshold(records["GT"])
        threshold = thr["threshold"]
    contact = analysis.contact_radius(scenario)
    settle = analysis.settle_times(scenario, {a: load_arrays(out / a) for a in agents if a != "GT"})
    by_n = analysis.threshold_vs_trials(records["GT"], records) if thr is not None else None
    summary = analysis.summarize(records, settings, threshold, contact=contact, settle=settle)
    curves = (analysis.collision_curves(records, settings, analysis.curve_thresholds(records, threshold, contact, 101))
              if settings is not None else None)
    oracle = {a: oracle_use(a) for a in agents}
    tables.write_tables(out, summary, threshold, cfg.scenario, thr, contact=contact, threshold_vs_n=by_n, curves=curves,
                        oracle=oracle)
    result = {"summary": summary, "collision_threshold": threshold, "seconds_this_session": timing}
    if thr is not None:
        result["collision_threshold_detail"] = thr
        result["threshold_vs_gt_trials"] = by_n
    if contact is not None:
        result["contact_radius"] = contact
    if settings is not None:
        result["settings_counts"] = {s: int((settings == s).sum()) for s in sorted(set(settings.tolist()))}
    if cfg.figures:
        result["figures"] = write_figures(cfg, scenario, out, records, settings, threshold, contact, by_n)
    (out / "result.json").write_text(json.dumps(tables.json_safe(result), indent=2))
    return result


def write_figures(cfg: EvalConfig, scenario, out: Path, records: dict, settings, threshold=None, contact=None,
                  threshold_vs_n=None) -> list[str]:
    """The study's figures: box plots, collision curves, the threshold against the number of GT
    trials, and the scenario's own (``scenario.study_figures``, made by ``FIGURES``)."""
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    made = [str(figures.boxplots(records, settings, fig_dir / "boxplots.png", threshold, contact)),
            str(figures.collision_curves(records, settings, fig_dir / "collision_curves.png", threshold, contact))]
    if threshold_vs_n:
        made.append(str(figures.threshold_vs_trials(threshold_vs_n, fig_dir / "threshold_vs_gt_trials.png")))
    for name in scenario.study_figures:
        made += FIGURES[name](cfg, scenario, out, fig_dir, settings)
    return made


def _example_trial(settings) -> int:
    s1 = np.nonzero(settings == "S1")[0] if settings is not None else []
    return int(s1[0]) if len(s1) else 0


def _qualitative(cfg, scenario, out, fig_dir, settings) -> list[str]:
    """B-PinE's and R-MLE's trajectories in one trial (the first S1 trial)."""
    runs = {a: load_arrays(out / a) for a in ("B-PinE", "R-MLE") if (out / a).exists()}
    if not runs:
        return []
    return [str(figures.qualitative(scenario, runs, _example_trial(settings), fig_dir / "qualitative.png"))]


def _mle_landscape(cfg, scenario, out, fig_dir, settings) -> list[str]:
    """R-MLE's loss landscape and estimates in the trial of ``_qualitative``."""
    if not (out / "R-MLE").exists():
        return []
    from bayes_inverse.inference import load_pretrained

    profile = get_profile(cfg.profile)
    horizon = profile.mle_prediction_horizon
    if horizon is None:
        horizon = load_pretrained(profile.model_name(scenario), profile.model_scenario(scenario)).config.prediction_horizon
    return [str(figures.mle_landscape(scenario, load_arrays(out / "R-MLE"), _example_trial(settings),
                                      fig_dir / "mle_landscape.png", horizon=horizon))]


def _highway_study(cfg, scenario, out, fig_dir, settings) -> list[str]:
    """The paper's highway inference study: the learned prior and posteriors against the truth
    (of the model the profile's agents load)."""
    from bayes_inverse.envs.datasets import generate_dataset
    from bayes_inverse.inference import load_pretrained

    profile = get_profile(cfg.profile)
    try:
        hw = load_pretrained(profile.model_name(scenario), profile.model_scenario(scenario))
    except FileNotFoundError:
        return []
    data, _ = generate_dataset(hw.scenario, episodes=60, train_episodes=30, seed=cfg.seed + 7, progress=False)
    return [str(figures.highway_study(hw, data, fig_dir / "highway_study.png", cfg.seed))]


def _belief_evolution(cfg, scenario, out, fig_dir, settings) -> list[str]:
    """The 4-player belief over one episode (the paper's figure)."""
    from bayes_inverse.envs import BatchedSimulation
    from bayes_inverse.inference import load_pretrained

    try:
        m4 = load_pretrained(cfg.scenario)
    except FileNotFoundError:
        return []
    sim = BatchedSimulation(m4.scenario, 1, external=())
    sim.reset(np.random.default_rng(cfg.seed), modes=np.array([5]))
    while not sim.done:
        sim.step({})
    rate = figures.belief_evolution(m4, sim.states[0].numpy(), sim.theta[0].numpy(), fig_dir / "belief_evolution_4p.png")
    (fig_dir / "belief_evolution_4p.json").write_text(json.dumps(rate))
    return [str(fig_dir / "belief_evolution_4p.png")]


#: the scenario-specific figures a study can make, by the names scenarios list in ``study_figures``
FIGURES = {"qualitative": _qualitative, "mle_landscape": _mle_landscape, "highway_study": _highway_study,
           "belief_evolution": _belief_evolution}


def _jsonable(cfg: EvalConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d["agents"] = list(cfg.agents)
    d["plugins"] = list(cfg.plugins)
    d["policies"] = list(cfg.policies)
    d["observation_noise"] = list(cfg.observation_noise)
    if not d["observation_noise"]:  # a run with exact observations keeps the config.json it had
        del d["observation_noise"]
    return d
