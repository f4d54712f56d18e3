"""The empirical-Bayes fit's command line (``inference/empirical_prior_cli.py``, run as
``python -m bayes_inverse.inference.empirical_bayes``): a fit writes a model whose prior is the
record's, its kept candidates refit to the same prior without solving, and bad combinations are
refused before anything is written."""
import json
import subprocess
import sys

import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.empirical_bayes.empirical_prior_cli import main
from bayes_inverse.inference.latent_prior import shared_mixture_log_density


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    data, _ = generate_dataset(make_scenario("highway"), episodes=2, seed=0, progress=False)
    return data.save(tmp_path_factory.mktemp("data") / "tiny.npz")


def test_a_fit_writes_its_prior_and_its_candidates_refit_to_it(tmp_path, capsys, tiny_dataset):
    common = ["--dataset", str(tiny_dataset), "--components", "2", "--likelihood-variance", "0.1", "--threads", "1"]
    out = tmp_path / "fit.pt"
    main([*common, "--windows", "6", "--candidates", "8", "--rounds", "1", "--iterations", "30", "--adapt-stages", "2",
          "--adapt-method", "gauss_newton", "--newton-differences", "forward",
          "--save-candidates", str(tmp_path / "cands"), "--out", str(out), "--seed", "3"])
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    record = json.loads(out.with_suffix(".fit.json").read_text())
    assert printed["model"] == str(out) and printed["prior"] == record["prior"]
    assert record["rounds"][0]["windows"] == 6 and record["rounds"][0]["candidates"] == 8
    assert (record["config"]["adapt_method"], record["config"]["newton_differences"]) == ("gauss_newton", "forward")
    assert record["rounds"][0]["newton_solves"] == 6 * 2  # h + 1 = 2 rollouts per window, one later stage
    model = load_model(out)
    torch.testing.assert_close(model.prior_log_weights.exp().double(), torch.tensor(record["prior"]["weights"], dtype=torch.float64))
    refit = tmp_path / "refit.pt"
    main([*common, "--iterations", "30", "--from-candidates", str(tmp_path / "cands" / "round0.npz"), "--out", str(refit)])
    again = json.loads(refit.with_suffix(".fit.json").read_text())["prior"]
    for key in ("weights", "means", "stds"):  # EM from the same start on the same candidates
        torch.testing.assert_close(torch.tensor(again[key]), torch.tensor(record["prior"][key]), rtol=1e-5, atol=1e-6)
    tied = tmp_path / "tied.pt"  # one human: the prior factored over the players is the joint one
    main([*common, "--iterations", "30", "--from-candidates", str(tmp_path / "cands" / "round0.npz"),
          "--prior-factors", "players", "--out", str(tied)])
    rec = json.loads(tied.with_suffix(".fit.json").read_text())
    assert rec["factors"] == [[0]]
    grid = torch.linspace(-3, 3, 31, dtype=torch.float64)[:, None]
    density = lambda p: shared_mixture_log_density(grid, torch.tensor(p["weights"], dtype=torch.float64).log(),  # noqa: E731
                                                   torch.tensor(p["means"], dtype=torch.float64), torch.tensor(p["stds"], dtype=torch.float64))
    torch.testing.assert_close(density(rec["prior"]), density(record["prior"]), atol=1e-5, rtol=0)
    with pytest.raises(SystemExit, match="--init-prior and --shard do not apply"):
        main([*common, "--from-candidates", str(tmp_path / "cands" / "round0.npz"), "--shard", "0", "2",
              "--out", str(tmp_path / "never.pt")])
    assert not (tmp_path / "never.pt").exists()


def test_the_module_runs_as_the_command():
    r = subprocess.run([sys.executable, "-m", "bayes_inverse.inference.empirical_bayes", "--help"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "--newton-differences" in r.stdout and "--prior-factors" in r.stdout, r.stderr
