"""The training CLI: numbers are checked before anything is written; the paths printed are real."""
import json
from pathlib import Path

import pytest
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.datasets import generate_dataset
from bayes_inverse.inference.training.train import main


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    data, _ = generate_dataset(make_scenario("highway"), episodes=1, seed=0, progress=False)
    return data.save(tmp_path_factory.mktemp("data") / "tiny.npz")


@pytest.mark.parametrize("args", [
    ["--epochs", "0"], ["--epochs", "-2"], ["--epochs", "1.5"], ["--batch-size", "0"], ["--lr", "0"], ["--lr", "-0.001"],
    ["--lr", "nan"], ["--lr", "inf"], ["--lr-final", "-1"], ["--val-windows", "0"], ["--seed", "-1"], ["--latent-dim", "-1"],
    ["--prediction-horizon", "-1"], ["--likelihood-variance", "-0.5"],
])
def test_bad_numbers_exit_before_anything_is_written(tmp_path, capsys, tiny_dataset, args):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        main(["--dataset", str(tiny_dataset), "--out", str(out), "--quiet", *args])
    assert e.value.code == 2
    assert f"argument {args[0]}" in capsys.readouterr().err
    assert not out.exists()


def test_out_that_is_a_file_is_refused(tmp_path, capsys, tiny_dataset):
    f = tmp_path / "taken"
    f.write_text("")
    with pytest.raises(SystemExit):
        main(["--dataset", str(tiny_dataset), "--out", str(f), "--quiet"])
    assert "argument --out" in capsys.readouterr().err


def test_one_epoch_reports_the_run_folder_written(tmp_path, monkeypatch, capsys, tiny_dataset):
    monkeypatch.chdir(tmp_path)
    main(["--dataset", str(tiny_dataset), "--out", "rel/run", "--epochs", "1", "--batch-size", "32", "--val-windows", "4",
          "--latent-dim", "1", "--quiet"])
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    run = Path(report["run"])
    assert run.is_absolute() and run == (tmp_path / "rel" / "run").resolve()
    assert Path(report["model"]).is_file() and Path(report["model"]).parent == run
    assert report["epochs"] == 1
