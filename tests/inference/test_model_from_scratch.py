"""``examples/closed_loop_model_from_scratch.sh``, the closed-loop model from a dataset alone, on a
tiny highway dataset: every stage runs, round 1 scores every training episode once, the
model's prior is the pooled fit's and its encoder is the sleep phase's."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.inference.checkpoints import load_model

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "closed_loop_model_from_scratch.sh"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    data, _ = generate_dataset(make_scenario("highway"), episodes=8, train_episodes=8, seed=0, progress=False)
    return data.save(tmp_path_factory.mktemp("data") / "tiny.npz")


def run_script(dataset, out, **settings):
    env = {**os.environ, "PY": sys.executable, "START_EPISODES": "2", "CANDIDATES": "6", "PROPOSAL_SIMULATIONS": "24",
           "SIMULATIONS": "24", "SLEEP_EPISODES": "2", "SEED": "5", **settings}
    return subprocess.run(["bash", str(SCRIPT), str(dataset), str(out)], cwd=SCRIPT.parents[1], env=env,
                          capture_output=True, text=True, timeout=600)


def test_the_script_makes_a_closed_loop_model_from_every_training_episode(tmp_path, dataset):
    out = tmp_path / "run"
    r = run_script(dataset, out)
    assert r.returncode == 0, r.stdout + r.stderr + "".join(p.read_text() for p in out.glob("*.log"))
    stages = [line.split()[0] for line in (out / "timings.txt").read_text().splitlines()]
    assert stages == ["round0", "proposal_encoder", "round1", "encoder"]
    fit = json.loads((out / "prior.fit.json").read_text())
    assert fit["episodes"] == 8 and fit["duplicate_units_dropped"] == 0  # round 1: every training episode, four per shard
    assert json.loads((out / "round0" / "prior.fit.json").read_text())["episodes"] == 4  # START_EPISODES per shard
    round1 = json.loads((out / "round1_s0" / "prior.fit.json").read_text())
    assert round1["proposal_model"] and round1["init_prior"]
    model = load_model(out / "model.pt")
    assert model.config.prediction == "closed_loop" and len(model.prior_log_weights) == 2
    torch.testing.assert_close(model.prior_log_weights.exp().double(), torch.tensor(fit["prior"]["weights"], dtype=torch.float64))
    torch.testing.assert_close(model.prior_means.double(), torch.tensor(fit["prior"]["means"], dtype=torch.float64))
    trained = load_model(out / "encoder" / "model.pt")
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), trained.state_dict().values()))
    record = json.loads((out / "encoder" / "record.json").read_text())  # the sleep phase on 2 simulated episodes
    assert record["sleep"]["episodes"]["episodes"] == 2 and record["init"] == str(out / "prior.pt")


def test_the_scripts_window_simulations_encoder(tmp_path, dataset):
    out = tmp_path / "run"
    r = run_script(dataset, out, SLEEP_EPISODES="0")
    assert r.returncode == 0, r.stdout + r.stderr + "".join(p.read_text() for p in out.glob("*.log"))
    record = json.loads((out / "encoder" / "record.json").read_text())
    assert "episodes" not in record["sleep"] and len(record["sleep"]["from_simulations"]) == 2


def test_a_failed_worker_stops_the_script_before_the_next_stage(tmp_path, dataset):
    out = tmp_path / "run"
    r = run_script(dataset, out, CANDIDATES="0")  # each round-0 worker refuses 0 candidates
    assert r.returncode != 0 and "a worker failed" in r.stderr
    assert "candidates" in (out / "round0_s0.log").read_text()
    assert (out / "timings.txt").read_text() == "" and not (out / "round0").exists()
