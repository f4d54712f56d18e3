"""``recipes/closed_loop_eb_round.sh``, one more round of a closed-loop empirical-Bayes chain, on
a tiny highway dataset: every stage runs, the round scores every training episode once from the
given prior and proposal, the sleep phase makes every shard, and the model carries the refit's
prior and the encoder trained on all the shards."""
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

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "recipes" / "closed_loop_eb_round.sh"
HIGHWAY = {"MODEL_FLAGS": "--components 2 --likelihood-variance 0.1 --prediction closed_loop",
           "ROUND_FLAGS": "--episode-windows 5 --noisy-windows --widen 3 --proposal-widen 2.0",
           "CANDIDATES": "6", "SLEEP_SHARDS": "3", "SHARD_SIMULATIONS": "8", "POSTERIOR_COMPONENTS": "2",
           "EPOCHS": "2", "SEED": "3", "ENCODER_THREADS": "1"}


@pytest.fixture(scope="module")
def start(tmp_path_factory):
    """A dataset of 8 training episodes and an earlier round's model: a quick fit from the box
    (its untrained encoder serves as the proposal)."""
    d = tmp_path_factory.mktemp("round")
    data, _ = generate_dataset(make_scenario("highway"), episodes=8, train_episodes=8, seed=0, progress=False)
    dataset = data.save(d / "tiny.npz")
    prior = d / "prior0.pt"
    subprocess.run([sys.executable, "-m", "bayes_inverse.inference.empirical_bayes", "--dataset", str(dataset),
                    *HIGHWAY["MODEL_FLAGS"].split(), "--windows", "2", "--candidates", "6", "--rounds", "1",
                    "--episode-windows", "5", "--threads", "1", "--out", str(prior)],
                   cwd=ROOT, check=True, capture_output=True, timeout=300)
    return dataset, prior


def run_round(start, out, **settings):
    dataset, prior = start
    env = {**os.environ, "PY": sys.executable, **HIGHWAY, **settings}
    return subprocess.run(["bash", str(SCRIPT), str(dataset), str(prior), str(prior), str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.slow  # a run of the recipe (make test-all)
def test_a_round_refits_the_prior_on_every_episode_and_trains_its_encoder_on_every_shard(tmp_path, start):
    out = tmp_path / "r"
    r = run_round(start, out)
    assert r.returncode == 0, r.stdout + r.stderr + "".join(p.read_text() for p in out.glob("*.log"))
    stages = [line.split()[0] for line in (out / "timings.txt").read_text().splitlines()]
    assert stages == ["round", "refit", "sleep", "encoder"]
    shard = json.loads((out / "round_s0.fit.json").read_text())
    assert shard["init_prior"] == str(start[1]) and shard["proposal_model"] == str(start[1]) and shard["rounds"][0]["episodes"] == 4
    fit = json.loads((out / "prior.fit.json").read_text())
    assert fit["episodes"] == 8 and fit["duplicate_units_dropped"] == 0  # every training episode, once
    sleep = json.loads((out / "encoder" / "record.json").read_text())["sleep"]
    assert sleep["from_simulations"] == [str(out / f"sims_s{s}.npz") for s in (1, 2, 3)] and sleep["simulations"] == 24
    model, trained = load_model(out / "model.pt"), load_model(out / "encoder" / "model.pt")
    torch.testing.assert_close(model.prior_log_weights.exp().double(), torch.tensor(fit["prior"]["weights"], dtype=torch.float64))
    torch.testing.assert_close(model.prior_means.double(), torch.tensor(fit["prior"]["means"], dtype=torch.float64))
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), trained.state_dict().values()))


def test_missing_inputs_and_failed_workers_stop_the_round(tmp_path, start):
    dataset, prior = start
    r = subprocess.run(["bash", str(SCRIPT), str(dataset), str(tmp_path / "none.pt"), str(prior), str(tmp_path / "a")],
                       cwd=ROOT, env={**os.environ, "PY": sys.executable}, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no such file" in r.stderr and not (tmp_path / "a").exists()
    out = tmp_path / "b"
    r = run_round(start, out, CANDIDATES="0")  # each shard refuses 0 candidates
    assert r.returncode != 0 and "a worker failed" in r.stderr
    assert "candidates" in (out / "round_s0.log").read_text()
    assert (out / "timings.txt").read_text() == "" and not (out / "prior.pt").exists()
