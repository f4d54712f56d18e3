"""Monte Carlo evaluation of robot agents: the paper's planning study, tables and figures.

    python evaluate.py --quick                        # 24 trials per agent, a few minutes
    python evaluate.py --trials 1500                  # the paper's study (six agents)
    python evaluate.py --agents GT B-PinE --trials 200 --out runs/mine
    python evaluate.py --resume runs/<folder>         # finish an interrupted run
    python evaluate.py --profile original --quick     # the original code's evaluation settings
    python evaluate.py --trials 1500 --backend processes   # the study on every core of this machine
    python evaluate.py --backend ray --ray-address auto --trials 1500   # on an existing Ray cluster

All trials of an agent run in lockstep through the native vector environment, in chunks
whose files are written atomically as they finish (``evaluation/harness.py``); trial ``i`` has
the same initial state and human goal under every agent. The run folder
(``runs/<scenario>__<agents>__<seed>__[<profile>__]<time>/``, printed at the start) holds ``config.json``
(plugins included), one folder per agent with ``chunk_<k>.jsonl`` (records) and
``chunk_<k>.npz`` (trajectories), ``summary.md`` / ``summary.csv`` (settings S1-S3,
collision rates with the paper's beside them, costs relative to GT, minimum distances) and
``figures/``. Agents are looked up in the registry (``bayes_inverse.agents``), so an agent
registered by a plugin module (``--plugin my_module``, found in the current directory too)
can be evaluated the same way, and a learned policy file from its own path
(``--policy NAME=PATH``: the ``policy.pt`` / ``policy.json`` that ``recipes/train_ppo.py``
writes, evaluated as agent ``NAME``; stored in ``config.json``). Every agent is made and acts
once on a first observation before the run folder exists (``study.preflight``): an agent that
cannot run on the scenario fails there.

``--profile`` picks the evaluation profile (``default``: the project's own evaluation;
``original``: the evaluation script of the paper's public code, see the README section
"Evaluation profiles"); it is stored in ``config.json``.

``--compile`` runs every game solve with the solver's compiled kernels (``torch.compile``,
``SolverOptions.compile``; a C++ compiler is needed): the same results to rounding, faster per
step at the study's batch sizes by the factor in ``docs/benchmarks.md``, after a compile of a few
seconds to a minute per game in each process. It is stored in ``config.json``.

``--observation-noise STD [STD ...]`` gives the robot noisy observations of the humans (one
standard deviation for every observed feature, or one per observed feature, in the scenario's
units; ``envs/noise.py``), each trial's noise from a stream of its own, so a trial sees the same
noise under every agent and whatever the chunking. It is stored in ``config.json``.

``--backend processes`` runs the chunks in worker processes on this machine (``--workers N``,
default one per core), one torch thread each, and writes the records a local run writes; the
number of workers is not part of the stored configuration.

``--backend ray`` spreads the chunks over Ray workers (extra ``ray``), one torch thread each;
without ``--ray-address`` Ray starts a local cluster, with it (``auto``, ``ray://host:10001``,
...) the run joins that one (``ray.init(address=...)``). The address is not part of the stored
configuration: a run can be resumed on another cluster.

``--resume`` verifies every chunk and reruns the incomplete ones; flags given with it must
agree with the stored configuration. A run folder is locked while a run uses it. Ctrl-C, or
SIGTERM (a job scheduler's stop), ends a run with the command that resumes it (exit code 130);
the chunks finished so far are kept.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import signal
import sys
import time
from pathlib import Path

import torch
from bayes_inverse.agents import PAPER_AGENTS, available
from bayes_inverse.envs import SCENARIOS
from bayes_inverse.evaluation.profiles import PROFILES

from bayes_inverse.cli import non_negative_int, positive_int

from .harness import BACKENDS, RunFolderInUse, canonical_noise, import_plugins, split_policy
from .study import EvalConfig, RunFolderMismatch, check_config, config_from_json, run_study

QUICK_TRIALS = 24
FULL_TRIALS, MAX_CHUNK = EvalConfig.trials, EvalConfig.chunk_size  # declared once, in EvalConfig




def _parser() -> argparse.ArgumentParser:
    # every default is None so that --resume can tell the flags given from the ones not given
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default=None, choices=sorted(SCENARIOS), help="default: intersection")
    ap.add_argument("--agents", nargs="+", default=None, help=f"agents (default: {' '.join(PAPER_AGENTS)}); 'all' for every registered one")
    ap.add_argument("--trials", type=positive_int, default=None, help=f"trials per agent (default: {FULL_TRIALS}, {QUICK_TRIALS} with --quick)")
    ap.add_argument("--seed", type=non_negative_int, default=None, help="default: 0")
    ap.add_argument("--chunk-size", type=positive_int, default=None, help=f"trials run in lockstep (default: min(trials, {MAX_CHUNK}))")
    ap.add_argument("--backend", default=None, choices=list(BACKENDS),
                    help="default: local (chunks one after the other); processes: worker processes on this machine")
    ap.add_argument("--workers", type=positive_int, default=None,
                    help="with --backend processes: worker processes (default: one per core)")
    ap.add_argument("--ray-address", default=None, help="with --backend ray: the address of an existing Ray cluster")
    ap.add_argument("--profile", default=None, choices=sorted(PROFILES),
                    help="evaluation profile (default: default; 'original': the original code's evaluation settings)")
    ap.add_argument("--compile", action="store_true", default=None,
                    help="run the game solves with the solver's compiled kernels (SolverOptions.compile; needs a C++ compiler)")
    ap.add_argument("--observation-noise", type=float, nargs="+", default=None, metavar="STD",
                    help="the robot's observation noise: one standard deviation for every observed feature of the "
                         "humans, or one per observed feature (scenario units; default: exact observations)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--resume", default=None, help="a run folder to finish (its config.json is reused)")
    ap.add_argument("--quick", action="store_true", help=f"{QUICK_TRIALS} trials per agent: the README's quick run")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--plugin", action="append", default=[], help="module to import first (registers agents); found in the current directory too")
    ap.add_argument("--policy", action="append", default=[], metavar="NAME=PATH",
                    help="evaluate the learned policy file PATH (.pt with its .json) as agent NAME (added to --agents)")
    ap.add_argument("--quiet", action="store_true")
    return ap


def _import_plugins(ap: argparse.ArgumentParser, plugins) -> None:
    if plugins and os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())  # `python evaluate.py` puts the script's folder there, not the cwd
    for mod in plugins:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name is None or not (mod == e.name or mod.startswith(e.name + ".")):
                raise  # the plugin exists but imports something missing: its traceback says what
            ap.error(f"--plugin {mod}: no module named {mod!r} (looked in the current directory and on sys.path)")


def _policies(ap: argparse.ArgumentParser, entries) -> tuple[str, ...]:
    """``--policy`` entries as ``NAME=ABSOLUTE_PATH``, registered as agents."""
    out = []
    for entry in entries:
        try:
            name, path = split_policy(entry)
            resolved = f"{name}={Path(path).with_suffix('.pt').resolve()}"
            import_plugins((), (resolved,))
        except ValueError as e:
            ap.error(f"--policy {entry}: {e}")
        out.append(resolved)
    return tuple(out)


def _agents(ap: argparse.ArgumentParser, names, policies=()) -> tuple[str, ...]:
    extra = tuple(split_policy(p)[0] for p in policies)
    if names is None:
        return tuple(dict.fromkeys(PAPER_AGENTS + extra))
    if names != ["all"]:
        names = list(names) + [n for n in extra if n not in names]
    agents = tuple(available()) if names == ["all"] else tuple(dict.fromkeys(names))
    unknown = [a for a in agents if a not in available()]
    if unknown:
        ap.error(f"--agents: unknown agent(s) {' '.join(unknown)}; registered agents: {' '.join(available())}")
    return agents


def _resume_config(ap: argparse.ArgumentParser, args) -> tuple[EvalConfig, Path]:
    out = Path(args.resume)
    cfg_path = out / "config.json"
    if not cfg_path.is_file():
        ap.error(f"--resume {out}: not a run folder (no config.json)")
    try:
        stored = json.loads(cfg_path.read_text())
        if "plugins" not in stored:  # a run started before plugins were stored: take the ones given
            stored["plugins"] = list(args.plugin)
        _import_plugins(ap, stored["plugins"])
        _policies(ap, stored.get("policies", []))
        cfg = config_from_json(stored)
    except (ValueError, TypeError) as e:
        ap.error(f"--resume {out}: unreadable config.json ({e})")

    def fmt(v):
        return (" ".join(str(x) for x in v) or "(none)") if isinstance(v, (tuple, list)) else str(v)

    given = {
        "--out": (args.out, str(out)) if args.out is not None and Path(args.out).resolve() != out.resolve() else None,
        "--scenario": (args.scenario, cfg.scenario),
        "--agents": (_agents(ap, args.agents, cfg.policies) if args.agents is not None else None, cfg.agents),
        "--trials": (args.trials if args.trials is not None else (QUICK_TRIALS if args.quick else None), cfg.trials),
        "--seed": (args.seed, cfg.seed),
        "--chunk-size": (args.chunk_size, cfg.chunk_size),
        "--backend": (args.backend, cfg.backend),
        "--no-figures": (False if args.no_figures else None, cfg.figures),
        "--plugin": (tuple(args.plugin) if args.plugin else None, cfg.plugins),
        "--policy": (_policies(ap, args.policy) if args.policy else None, cfg.policies),
        "--profile": (args.profile, cfg.profile),
        "--compile": (args.compile, cfg.compile),
        "--observation-noise": (canonical_noise(args.observation_noise) if args.observation_noise else None, cfg.observation_noise),
    }
    for flag, pair in given.items():
        if pair is None or pair[0] is None:
            continue
        value, stored_value = pair
        if flag == "--no-figures":
            if stored_value:
                ap.error(f"--no-figures conflicts with the run in {out}: it was started with figures")
            continue
        if value != stored_value:
            name = "--trials (--quick)" if flag == "--trials" and args.trials is None else flag
            ap.error(f"{name} {fmt(value)} conflicts with the run in {out}, started with {flag} {fmt(stored_value)} "
                     f"(leave the flag out to resume it, or start a new run with --out)")
    return cfg, out


def main(argv=None) -> None:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.resume:
        cfg, out = _resume_config(ap, args)
    else:
        _import_plugins(ap, args.plugin)
        policies = _policies(ap, args.policy)
        agents = _agents(ap, args.agents, policies)
        trials = args.trials if args.trials is not None else (QUICK_TRIALS if args.quick else FULL_TRIALS)
        chunk = args.chunk_size if args.chunk_size is not None else min(trials, MAX_CHUNK)
        d = {f.name: f.default for f in dataclasses.fields(EvalConfig)}  # the defaults are declared once, there
        seed = d["seed"] if args.seed is None else args.seed
        given = {k: getattr(args, k) if getattr(args, k) is not None else d[k] for k in ("scenario", "backend", "profile")}
        cfg = EvalConfig(given["scenario"], agents, trials, seed, chunk, given["backend"], not args.no_figures,
                         tuple(args.plugin), given["profile"], bool(args.compile), policies,
                         canonical_noise(args.observation_noise))
        out = Path(args.out) if args.out else Path("runs") / (
            f"{cfg.scenario}__{'-'.join(a.lower() for a in agents) if len(agents) <= 2 else 'agents'}__{cfg.seed}__"
            f"{'' if cfg.profile == 'default' else cfg.profile + '__'}{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        check_config(cfg)  # before the run folder is made
    except ValueError as e:
        ap.error(str(e))
    if not args.resume and (out / "config.json").is_file():
        try:
            same = config_from_json(json.loads((out / "config.json").read_text())) == cfg
        except (ValueError, TypeError):
            same = False
        if not same:
            ap.error(f"--out {out} holds a run with another configuration; resume it with --resume {out} or choose a new --out")
    if args.workers is not None and cfg.backend != "processes":
        ap.error("argument --workers: needs --backend processes")
    if args.ray_address is not None:
        if cfg.backend != "ray":
            ap.error("argument --ray-address: needs --backend ray")
        from .ray_backend import connect

        try:
            connect(args.ray_address)
        except ImportError as e:
            ap.error(str(e))
    print(f"run folder: {out}", flush=True)
    torch.manual_seed(cfg.seed)
    t = time.perf_counter()
    previous = signal.signal(signal.SIGTERM, _interrupt)  # a scheduler's stop behaves as Ctrl-C
    try:
        result = run_study(cfg, out, progress=not args.quiet, workers=args.workers)
    except KeyboardInterrupt:
        print(f"interrupted; resume with: python evaluate.py --resume {out}", file=sys.stderr, flush=True)
        raise SystemExit(130) from None
    except (RunFolderInUse, RunFolderMismatch) as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr, flush=True)
        raise SystemExit(1) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
    print((out / "summary.md").read_text())
    print(json.dumps({"run": str(out), "seconds": time.perf_counter() - t, "collision_threshold": result["collision_threshold"],
                      "settings": result.get("settings_counts")}))


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


if __name__ == "__main__":
    main()
