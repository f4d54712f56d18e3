"""Run folders lose or duplicate nothing; evaluate.py's flags are checked before anything runs."""
import json
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest
import torch
from bayes_inverse.agents import register_policy, unregister
from bayes_inverse.evaluation import harness, ray_backend, study
from bayes_inverse.evaluation.harness import RunFolderInUse, TrialSpec, load_arrays, load_records, run_trials

COAST = "coast-runs-test"  # a cheap policy: the chunks' cost is the humans' solves


@pytest.fixture(scope="module")
def coast():
    register_policy(COAST, lambda obs: np.zeros(1), overwrite=True)
    yield COAST
    unregister(COAST)


def strip(rs):
    return [{k: v for k, v in r.items() if k != "seconds_per_trial"} for r in rs]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory, coast):
    """An uninterrupted run of 4 trials in 2 chunks, and its records."""
    spec = TrialSpec("highway", coast, trials=4, seed=2, chunk_size=2)
    out = tmp_path_factory.mktemp("full")
    return spec, out, strip(run_trials(spec, out, progress=False))


def copy_run(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_layout_is_one_record_file_and_one_npz_per_chunk(full_run):
    spec, out, full = full_run
    agent_dir = out / spec.agent
    assert sorted(p.name for p in agent_dir.iterdir()) == ["chunk_0.jsonl", "chunk_0.npz", "chunk_1.jsonl", "chunk_1.npz"]
    assert [r["trial"] for r in full] == [0, 1, 2, 3]
    assert strip(load_records(agent_dir)) == full
    assert load_arrays(agent_dir)["trials"].tolist() == [0, 1, 2, 3]


def test_a_cut_between_trajectories_and_records_is_redone(full_run, tmp_path, monkeypatch):
    spec, _, full = full_run
    real = harness._atomic_write

    def cut(path, write):
        if path.name == "chunk_1.jsonl":
            raise KeyboardInterrupt  # the npz of chunk 1 is in place, its records are not
        real(path, write)

    monkeypatch.setattr(harness, "_atomic_write", cut)
    with pytest.raises(KeyboardInterrupt):
        run_trials(spec, tmp_path, progress=False)
    assert (tmp_path / spec.agent / "chunk_1.npz").exists() and not (tmp_path / spec.agent / "chunk_1.jsonl").exists()
    assert harness.completed_chunks(tmp_path / spec.agent, spec) == {0}
    monkeypatch.setattr(harness, "_atomic_write", real)
    assert strip(run_trials(spec, tmp_path, progress=False)) == full
    assert not list((tmp_path / spec.agent).glob(".*.tmp"))


def test_partial_or_corrupt_chunk_files_are_redone_without_duplicates(full_run, tmp_path):
    spec, out, full = full_run
    run = copy_run(out, tmp_path / "run")
    agent_dir = run / spec.agent
    # a half-written last line of chunk 1's records
    text = (agent_dir / "chunk_1.jsonl").read_text()
    (agent_dir / "chunk_1.jsonl").write_text(text[: len(text) - 25])
    # chunk 0's trajectories cut short
    data = (agent_dir / "chunk_0.npz").read_bytes()
    (agent_dir / "chunk_0.npz").write_bytes(data[: len(data) // 2])
    assert harness.completed_chunks(agent_dir, spec) == set()
    with pytest.warns(UserWarning, match="unreadable"):
        load_records(agent_dir)
    assert strip(run_trials(spec, run, progress=False)) == full
    assert len((agent_dir / "chunk_1.jsonl").read_text().splitlines()) == 2
    assert strip(load_records(agent_dir)) == full


def _to_legacy(agent_dir: Path, keep_lines: int | None = None, tail: str = "") -> None:
    """Rewrite a run folder in the old layout (``records.jsonl`` appended per chunk)."""
    lines = []
    for f in sorted(agent_dir.glob("chunk_*.jsonl")):
        lines += f.read_text().splitlines()
        f.unlink()
    if not lines:  # written by the old harness already
        lines = (agent_dir / "records.jsonl").read_text().splitlines()
    lines = lines[:keep_lines] if keep_lines is not None else lines
    (agent_dir / "records.jsonl").write_text("".join(line + "\n" for line in lines) + tail)


def test_old_layout_with_a_chunk_missing_trials_is_resumed_to_every_trial(full_run, tmp_path):
    # the old harness counted a chunk as done once its npz and any one of its records existed
    spec, out, full = full_run
    run = copy_run(out, tmp_path / "run")
    _to_legacy(run / spec.agent, keep_lines=3)  # chunk 1 has 1 of its 2 records
    assert strip(run_trials(spec, run, progress=False)) == full
    assert strip(load_records(run / spec.agent)) == full


def test_old_layout_with_a_half_written_last_line_resumes(full_run, tmp_path):
    spec, out, full = full_run
    run = copy_run(out, tmp_path / "run")
    _to_legacy(run / spec.agent, keep_lines=3, tail='{"agent": "' + spec.agent + '", "scen')
    assert len(load_records(run / spec.agent)) == 3  # readable, the partial line left out
    assert strip(run_trials(spec, run, progress=False)) == full


def _hold_lock(folder: Path) -> subprocess.Popen:
    code = ("import sys\nfrom bayes_inverse.evaluation.harness import run_folder_lock\n"
            "with run_folder_lock(sys.argv[1]):\n    print('locked', flush=True)\n    sys.stdin.readline()\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(folder)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_process_on_a_run_folder_is_refused(tmp_path, cli, capsys, coast):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(study._jsonable(study.EvalConfig("highway", (coast,), trials=2, chunk_size=2))))
    proc = _hold_lock(run)
    try:
        with pytest.raises(RunFolderInUse, match=rf"run folder .*run is in use by another process \(pid {proc.pid}\)"):
            run_trials(TrialSpec("highway", coast, trials=2, chunk_size=2), run, progress=False)
        with pytest.raises(SystemExit) as e:
            cli.main(["--resume", str(run), "--quiet"])
        assert e.value.code == 1
        assert f"is in use by another process (pid {proc.pid})" in capsys.readouterr().err
        assert not (run / coast).exists() and not (run / "GT").exists()
    finally:
        proc.stdin.close()
        proc.wait(timeout=60)
    # released: this process may take it now, and re-enter it
    with harness.run_folder_lock(run), harness.run_folder_lock(run):
        pass


def test_run_study_checks_the_configuration_before_making_the_folder(tmp_path):
    for bad in (study.EvalConfig("intersection", ("no-such-agent",)), study.EvalConfig("no-such-scenario", ("GT",)),
                study.EvalConfig("highway", ("GT",), trials=0), study.EvalConfig("highway", ("GT",), chunk_size=-1)):
        with pytest.raises(ValueError):
            study.run_study(bad, tmp_path / "run", progress=False)
        assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("argv", [["--trials", "0"], ["--trials", "-3"], ["--trials", "many"], ["--chunk-size", "0"],
                                  ["--chunk-size", "-1"], ["--seed", "-1"], ["--scenario", "roundabout"],
                                  ["--agents", "GT", "no-such-agent"], ["--backend", "spark"]])
def test_bad_values_are_argparse_errors_before_any_folder(argv, cli, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        cli.main(argv + ["--out", str(tmp_path / "run"), "--quiet"])
    assert e.value.code == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "run").exists() and not (tmp_path / "runs").exists()
    with pytest.raises(SystemExit):  # the default run folder is not made either
        cli.main(argv + ["--quiet"])
    assert list(tmp_path.iterdir()) == []


def test_a_missing_plugin_is_a_clear_error(cli, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", list(sys.path))
    with pytest.raises(SystemExit) as e:
        cli.main(["--plugin", "no_such_plugin_module", "--out", str(tmp_path / "run")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--plugin no_such_plugin_module: no module named 'no_such_plugin_module'" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_a_plugin_in_the_cwd_is_found_stored_and_imported_again_on_resume(cli, tmp_path, monkeypatch, capsys):
    mod, agent = f"plugin_{uuid.uuid4().hex[:8]}", f"plug-coast-{uuid.uuid4().hex[:8]}"
    (tmp_path / f"{mod}.py").write_text(
        f"import numpy as np\nfrom bayes_inverse.agents import register_policy\nregister_policy({agent!r}, lambda obs: np.zeros(1))\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    run = tmp_path / "run"
    try:
        cli.main(["--plugin", mod, "--agents", agent, "--scenario", "highway", "--trials", "2", "--chunk-size", "2",
                  "--no-figures", "--quiet", "--out", str(run)])
        assert capsys.readouterr().out.startswith(f"run folder: {run}\n")
        assert json.loads((run / "config.json").read_text())["plugins"] == [mod]
        # a new process: the plugin's agent is not registered; a chunk's records are lost
        unregister(agent)
        sys.modules.pop(mod)
        (run / agent / "chunk_0.jsonl").unlink()
        cli.main(["--resume", str(run), "--quiet"])
        assert len(load_records(run / agent)) == 2
    finally:
        unregister(agent)
        sys.modules.pop(mod, None)


def _stored(tmp_path, **kw) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    cfg = study.EvalConfig(**{"scenario": "intersection", "agents": ("GT", "B-PinE"), "trials": 24, "seed": 0, "chunk_size": 24, **kw})
    (run / "config.json").write_text(json.dumps(study._jsonable(cfg)))
    return run


@pytest.mark.parametrize(("argv", "words"), [
    (["--trials", "10"], ["--trials 10", "--trials 24"]),
    (["--quick", "--trials", "24", "--scenario", "highway"], ["--scenario highway", "--scenario intersection"]),
    (["--agents", "GT"], ["--agents GT", "--agents GT B-PinE"]),
    (["--seed", "3"], ["--seed 3", "--seed 0"]),
    (["--chunk-size", "5"], ["--chunk-size 5", "--chunk-size 24"]),
    (["--backend", "ray"], ["--backend ray", "--backend local"]),
    (["--plugin", "json"], ["--plugin json", "--plugin (none)"]),
    (["--compile"], ["--compile True", "--compile False"]),
    (["--observation-noise", "0.05"], ["--observation-noise 0.05", "--observation-noise (none)"]),
])
def test_resume_with_a_conflicting_flag_is_an_error(argv, words, cli, tmp_path, capsys):
    run = _stored(tmp_path)
    with pytest.raises(SystemExit) as e:
        cli.main(["--resume", str(run), *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert sorted(p.name for p in run.iterdir()) == ["config.json"]


def test_resume_with_agreeing_flags_runs_the_stored_config_and_ctrl_c_says_how_to_resume(cli, tmp_path, monkeypatch, capsys):
    run = _stored(tmp_path, trials=3, chunk_size=3)
    seen = []

    def interrupted(cfg, out, progress=True, workers=None):
        seen.append(cfg)
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "run_study", interrupted)
    with pytest.raises(SystemExit) as e:
        cli.main(["--resume", str(run), "--trials", "3", "--seed", "0", "--agents", "GT", "B-PinE", "--quiet"])
    assert e.value.code == 130
    assert seen == [study.EvalConfig("intersection", ("GT", "B-PinE"), 3, 0, 3)]
    captured = capsys.readouterr()
    assert captured.out == f"run folder: {run}\n"
    assert captured.err.strip() == f"interrupted; resume with: python evaluate.py --resume {run}"


def test_ctrl_c_inside_a_chunk_leaves_a_resumable_folder(cli, tmp_path, monkeypatch, capsys):
    def interrupted(*a, **k):
        raise KeyboardInterrupt  # e.g. inside the solver

    monkeypatch.setattr(harness, "run_chunk", interrupted)
    run = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        cli.main(["--scenario", "highway", "--agents", "GT", "--trials", "2", "--no-figures", "--quiet", "--out", str(run)])
    assert e.value.code == 130
    err = capsys.readouterr().err
    assert err.strip() == f"interrupted; resume with: python evaluate.py --resume {run}" and "Traceback" not in err
    assert json.loads((run / "config.json").read_text())["trials"] == 2
    with harness.run_folder_lock(run):  # released
        pass


def test_a_ray_task_uses_one_torch_thread(monkeypatch):
    monkeypatch.setattr(harness, "run_chunk", lambda spec, k, first, n: torch.get_num_threads())
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert harness.run_chunk_task(None, 0, 0, 1) == 1
    finally:
        torch.set_num_threads(before)


def test_evaluate_py_and_the_console_script_run_the_packaged_command():
    import importlib.metadata

    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, str(root / "evaluate.py"), "--help"], capture_output=True, text=True, check=True)
    assert "--ray-address" in out.stdout and "--resume" in out.stdout
    scripts = {e.name: e.value for e in importlib.metadata.entry_points(group="console_scripts")}
    assert scripts.get("bayes-inverse-evaluate") == "bayes_inverse.evaluation.command:main"


def test_ray_address_needs_the_ray_backend_and_is_passed_to_ray(cli, tmp_path, monkeypatch, capsys):
    with pytest.raises(SystemExit):
        cli.main(["--ray-address", "auto", "--scenario", "highway", "--agents", "GT", "--trials", "1", "--out", str(tmp_path / "a")])
    assert "needs --backend ray" in capsys.readouterr().err
    seen = []
    monkeypatch.setattr(ray_backend, "connect", lambda address: seen.append(address))
    monkeypatch.setattr(cli, "run_study", lambda cfg, out, progress, workers=None: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(SystemExit):
        cli.main(["--backend", "ray", "--ray-address", "ray://head:10001", "--scenario", "highway", "--agents", "GT",
                  "--trials", "1", "--out", str(tmp_path / "b")])
    assert seen == ["ray://head:10001"]


def test_workers_need_the_process_backend_and_reach_the_study(cli, tmp_path, monkeypatch, capsys):
    with pytest.raises(SystemExit):
        cli.main(["--workers", "2", "--scenario", "highway", "--agents", "GT", "--trials", "1", "--out", str(tmp_path / "a")])
    assert "needs --backend processes" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["--workers", "0", "--backend", "processes", "--scenario", "highway", "--agents", "GT", "--trials", "1",
                  "--out", str(tmp_path / "b")])
    seen = []
    monkeypatch.setattr(cli, "run_study", lambda cfg, out, progress, workers=None: (seen.append((cfg.backend, workers)),
                                                                                      (_ for _ in ()).throw(KeyboardInterrupt())))
    with pytest.raises(SystemExit):
        cli.main(["--backend", "processes", "--workers", "3", "--scenario", "highway", "--agents", "GT", "--trials", "1",
                  "--out", str(tmp_path / "c")])
    assert seen == [("processes", 3)]


def test_an_empty_ray_address_is_refused():
    with pytest.raises(ValueError, match="non-empty"):
        ray_backend.connect("")
