"""Plugins and learned policies: one plugin for every scenario, checked before a run folder
exists; a policy file evaluated from its own path; SIGTERM ends a run as Ctrl-C does."""
import json
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from bayes_inverse.agents import make, register_policy, unregister
from bayes_inverse.agents.learned import POLICIES
from bayes_inverse.envs.scenarios import make_scenario
from bayes_inverse.evaluation import study
from bayes_inverse.evaluation.harness import load_records

ROOT = Path(__file__).resolve().parents[2]


def _name(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


def test_one_plugin_serves_every_scenario_through_make():
    name, seen = _name("coast-any"), []

    def policy_for(scenario):
        seen.append(scenario.name)
        m = scenario.game.dynamics.subsystems[scenario.robot].control_dim
        return lambda obs: np.zeros(m)

    register_policy(name, make=policy_for)
    try:
        for sc_name, m in (("intersection", 2), ("highway", 1)):
            agent = make(name, make_scenario(sc_name))
            assert agent.act(np.zeros((3, 5)), {}).shape == (3, m)
        assert seen == ["intersection", "highway"]
    finally:
        unregister(name)
    with pytest.raises(ValueError, match="exactly one of policy= and make="):
        register_policy(name)
    with pytest.raises(ValueError, match="exactly one"):
        register_policy(name, lambda obs: 0, make=lambda sc: None)


def test_an_agent_that_cannot_run_on_the_scenario_fails_before_the_run_folder(tmp_path):
    """A plugin written for the intersection (two controls) asked to drive the highway."""
    name = _name("intersection-only")
    register_policy(name, lambda obs: np.zeros(2))
    try:
        cfg = study.EvalConfig("highway", (name,), trials=2, chunk_size=2, figures=False)
        with pytest.raises(ValueError, match=rf"agent '{name}' cannot run on scenario 'highway'.*expected \(1,\)"):
            study.run_study(cfg, tmp_path / "run", progress=False)
        assert not (tmp_path / "run").exists()
        # the shipped PPO has no merge policy: said before any folder, too
        with pytest.raises(ValueError, match=r"agent 'PPO' cannot run on scenario 'merge'.*no policy file"):
            study.check_config(study.EvalConfig("merge", ("PPO",), trials=2))
    finally:
        unregister(name)


def _copy_shipped_policy(dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for ext in (".pt", ".json"):
        shutil.copy(POLICIES / f"ppo_intersection{ext}", dst / f"mine{ext}")
    return dst / "mine.pt"


def test_a_policy_file_is_evaluated_from_its_own_path(cli, tmp_path, capsys):
    path = _copy_shipped_policy(tmp_path / "trained")
    name = _name("mine")
    run = tmp_path / "run"
    cli.main(["--agents", "GT", "PPO", "--policy", f"{name}={path}", "--trials", "2", "--chunk-size", "2", "--no-figures",
              "--quiet", "--out", str(run)])
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["agents"] == ["GT", "PPO", name] and cfg["policies"] == [f"{name}={path.resolve()}"]
    mine = load_records(run / name)
    assert len(mine) == 2
    # the same network as the shipped PPO: the same trials
    strip = lambda rs: [(r["trial"], r["robot_cost"], r["min_distance"]) for r in rs]  # noqa: E731
    assert strip(mine) == strip(load_records(run / "PPO"))
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        cli.main(["--agents", "GT", "--policy", "no-equals-sign", "--out", str(tmp_path / "bad")])
    assert e.value.code == 2 and "NAME=PATH" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["--agents", "GT", "--policy", f"other={tmp_path / 'missing.pt'}", "--out", str(tmp_path / "bad")])
    assert "no policy file" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_sigterm_ends_a_run_like_ctrl_c_and_it_resumes(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "evaluate.py"), "--scenario", "highway", "--agents", "GT", "--trials", "20",
           "--chunk-size", "2", "--no-figures", "--quiet", "--out", str(run)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (run / "GT" / "chunk_0.jsonl").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert f"interrupted; resume with: python evaluate.py --resume {run}" in err and "Traceback" not in err
    kept = len(load_records(run / "GT"))
    assert 2 <= kept < 20
    done = subprocess.run([sys.executable, str(ROOT / "evaluate.py"), "--resume", str(run), "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert len(load_records(run / "GT")) == 20
