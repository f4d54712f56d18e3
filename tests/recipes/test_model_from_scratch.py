"""``recipes/closed_loop_model_from_scratch.sh``, the closed-loop model from a dataset alone, on a
tiny highway dataset: every stage runs, each round scores every training episode once, the
model's prior is the last round's pooled fit and its encoder that prior's sleep phase; a resumed
run skips what is done and ends with the model of one uninterrupted run."""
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

SCRIPT = Path(__file__).resolve().parents[2] / "recipes" / "closed_loop_model_from_scratch.sh"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    data, _ = generate_dataset(make_scenario("highway"), episodes=8, train_episodes=8, seed=0, progress=False)
    return data.save(tmp_path_factory.mktemp("data") / "tiny.npz")


def run_script(dataset, out, **settings):
    env = {**os.environ, "PY": sys.executable, "START_EPISODES": "2", "CANDIDATES": "6", "PROPOSAL_SIMULATIONS": "24",
           "SIMULATIONS": "24", "SLEEP_EPISODES": "2", "SEED": "5", **settings}
    return subprocess.run(["bash", str(SCRIPT), str(dataset), str(out)], cwd=SCRIPT.parents[1], env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def two_rounds(tmp_path_factory, dataset):
    out = tmp_path_factory.mktemp("two_rounds") / "run"
    r = run_script(dataset, out)  # ROUNDS defaults to 2
    assert r.returncode == 0, r.stdout + r.stderr + "".join(p.read_text() for p in out.glob("*.log"))
    return out


def stages(out):
    return [line.split()[0] for line in (out / "timings.txt").read_text().splitlines()]


@pytest.mark.slow  # a run of the recipe (make test-all)
def test_the_script_makes_a_closed_loop_model_from_every_training_episode(two_rounds):
    out = two_rounds
    assert stages(out) == ["round0", "proposal_encoder", "round1", "encoder1", "round2", "encoder2"]
    assert json.loads((out / "round0" / "prior.fit.json").read_text())["episodes"] == 4  # START_EPISODES per shard
    for r in (1, 2):  # every training episode, four per shard
        fit = json.loads((out / f"round{r}" / "prior.fit.json").read_text())
        assert fit["episodes"] == 8 and fit["duplicate_units_dropped"] == 0
    round1 = json.loads((out / "round1_s0" / "prior.fit.json").read_text())
    assert round1["init_prior"] == str(out / "round0" / "prior.pt") and round1["proposal_model"] == str(out / "proposal" / "model.pt")
    round2 = json.loads((out / "round2_s1" / "prior.fit.json").read_text())  # from round 1's prior, proposed by its encoder
    assert round2["init_prior"] == str(out / "round1" / "prior.pt") and round2["proposal_model"] == str(out / "encoder1" / "model.pt")
    assert (out / "prior.fit.json").read_bytes() == (out / "round2" / "prior.fit.json").read_bytes()
    fit = json.loads((out / "prior.fit.json").read_text())
    model = load_model(out / "model.pt")
    assert model.config.prediction == "closed_loop" and len(model.prior_log_weights) == 2
    torch.testing.assert_close(model.prior_log_weights.exp().double(), torch.tensor(fit["prior"]["weights"], dtype=torch.float64))
    torch.testing.assert_close(model.prior_means.double(), torch.tensor(fit["prior"]["means"], dtype=torch.float64))
    trained = load_model(out / "encoder2" / "model.pt")
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), trained.state_dict().values()))
    record = json.loads((out / "encoder2" / "record.json").read_text())  # the sleep phase on 2 simulated episodes
    assert record["sleep"]["episodes"]["episodes"] == 2 and record["init"] == str(out / "round2" / "prior.pt")


@pytest.mark.slow  # a run of the recipe (make test-all)
def test_a_resumed_run_skips_the_finished_stages_and_ends_where_one_run_does(tmp_path, dataset, two_rounds):
    out = tmp_path / "run"
    r = run_script(dataset, out, ROUNDS="1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert stages(out) == ["round0", "proposal_encoder", "round1", "encoder1"]
    first = {p: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.name != "timings.txt"}
    seconds = int((out / "timings.txt").read_text().splitlines()[-1].split()[1])
    r = run_script(dataset, out, ROUNDS="2", RESUME="1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert stages(out) == ["round0", "proposal_encoder", "round1", "encoder1", "round2", "encoder2"]
    assert int((out / "timings.txt").read_text().splitlines()[-2].split()[1]) >= seconds  # the clock goes on
    changed = [p for p, b in first.items() if p.read_bytes() != b and p.name not in ("model.pt", "prior.pt", "prior.json", "prior.fit.json")]
    assert not changed  # round 0, its encoder, round 1 and its encoder were not rerun
    resumed, contiguous = load_model(out / "model.pt"), load_model(two_rounds / "model.pt")
    assert all(torch.equal(a, b) for a, b in zip(resumed.state_dict().values(), contiguous.state_dict().values()))


@pytest.mark.slow  # a run of the recipe (make test-all)
def test_the_scripts_window_simulations_encoder_and_a_round_1_of_fewer_episodes(tmp_path, dataset):
    out = tmp_path / "run"
    r = run_script(dataset, out, SLEEP_EPISODES="0", ROUNDS="1", FIRST_EPISODES="3")
    assert r.returncode == 0, r.stdout + r.stderr + "".join(p.read_text() for p in out.glob("*.log"))
    for i in (0, 1):  # 3 of each shard's 4 training episodes
        assert json.loads((out / f"round1_s{i}" / "prior.fit.json").read_text())["config"]["windows"] == 3
    assert json.loads((out / "round1" / "prior.fit.json").read_text())["episodes"] == 6
    record = json.loads((out / "encoder1" / "record.json").read_text())
    assert "episodes" not in record["sleep"] and len(record["sleep"]["from_simulations"]) == 2
    assert (out / "model.pt").read_bytes() == (out / "encoder1" / "model.pt").read_bytes()


@pytest.mark.slow  # a run of the recipe (make test-all)
def test_a_resume_without_the_last_rounds_files_stops_with_a_clear_error(tmp_path, dataset):
    out = tmp_path / "run"
    r = run_script(dataset, out, ROUNDS="1")
    assert r.returncode == 0, r.stdout + r.stderr
    (out / "round1" / "prior.pt").unlink()  # e.g. a folder of the script's one-round layout
    r = run_script(dataset, out, ROUNDS="2", RESUME="1")
    assert r.returncode == 2 and f"no {out / 'round1' / 'prior.pt'}, which round 2 starts from" in r.stderr


def test_rounds_and_episodes_must_be_whole_numbers(tmp_path, dataset):
    r = run_script(dataset, tmp_path / "run", ROUNDS="0")
    assert r.returncode == 2 and "ROUNDS must be a whole number >= 1, got '0'" in r.stderr
    r = run_script(dataset, tmp_path / "run", FIRST_EPISODES="half")
    assert r.returncode == 2 and "FIRST_EPISODES must be 'all' or a whole number >= 1, got 'half'" in r.stderr


def test_a_failed_worker_stops_the_script_before_the_next_stage(tmp_path, dataset):
    out = tmp_path / "run"
    r = run_script(dataset, out, CANDIDATES="0")  # each round-0 worker refuses 0 candidates
    assert r.returncode != 0 and "a worker failed" in r.stderr
    assert "candidates" in (out / "round0_s0.log").read_text()
    assert (out / "timings.txt").read_text() == "" and not (out / "round0").exists()
