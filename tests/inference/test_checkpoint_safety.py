"""Loading a checkpoint runs no code from it, and a corrupted shipped checkpoint is refused."""
import json
import pathlib
import shutil

import pytest
import torch
from bayes_inverse.envs.scenarios import SCENARIOS
from bayes_inverse.inference import load_model, load_pretrained, save_model
from bayes_inverse.inference.checkpoints import SHIPPED, file_sha256, load_checkpoint
from bayes_inverse.inference.training.train import TrainConfig, train

torch.set_num_threads(1)


class Touch:
    """Unpickling this object creates ``marker``: a stand-in for arbitrary code."""

    def __init__(self, marker):
        self.marker = pathlib.Path(marker)

    def __reduce__(self):
        return pathlib.Path.touch, (self.marker,)


def malicious_copy(model_path, out, marker):
    """A working model file with a code-running object added to its ``extra``."""
    ck = torch.load(model_path, weights_only=True)
    ck["extra"]["note"] = Touch(marker)
    torch.save(ck, out)
    return out


def test_load_model_refuses_code_in_the_pickle(tmp_path, highway_vae):
    good = save_model(highway_vae, tmp_path / "good" / "m.pt")
    marker = tmp_path / "pwned"
    bad = malicious_copy(good, tmp_path / "bad.pt", marker)
    with pytest.raises(ValueError, match="not a plain-tensor checkpoint") as e:
        load_model(bad)
    assert str(bad) in str(e.value)
    assert not marker.exists()
    # a description with a matching checksum beside it does not make the file loadable
    info = json.loads(good.with_suffix(".json").read_text())
    (tmp_path / "bad.json").write_text(json.dumps({**info, "sha256": file_sha256(bad)}))
    with pytest.raises(ValueError, match="not a plain-tensor checkpoint"):
        load_model(bad)
    assert not marker.exists()


def test_training_resume_refuses_code_in_the_pickle(tmp_path, highway_vae, highway_data):
    marker = tmp_path / "pwned"
    bad = tmp_path / "run" / "checkpoint.pt"
    bad.parent.mkdir()
    torch.save({"model": highway_vae.state_dict(), "history": [Touch(marker)], "epoch": 1}, bad)
    with pytest.raises(ValueError, match="not a plain-tensor checkpoint"):
        load_checkpoint(bad)
    assert not marker.exists()
    data = highway_data.save(tmp_path / "h.npz")
    with pytest.raises(ValueError, match="not a plain-tensor checkpoint"):
        train(TrainConfig(str(data), epochs=1, val_windows=8), tmp_path / "run", resume=bad, progress=False)
    assert not marker.exists()


def test_corrupted_shipped_checkpoint_is_refused(tmp_path):
    pt = shutil.copy(SHIPPED / "highway.pt", tmp_path / "highway.pt")
    shutil.copy(SHIPPED / "highway.json", tmp_path / "highway.json")
    load_model(pt)  # the intact copy loads
    raw = bytearray(pathlib.Path(pt).read_bytes())
    mid = len(raw) // 2
    raw[mid : mid + 200] = bytes(b ^ 0xFF for b in raw[mid : mid + 200])
    pathlib.Path(pt).write_bytes(bytes(raw))
    expected = file_sha256(SHIPPED / "highway.pt")
    with pytest.raises(ValueError, match=f"checksum mismatch.*expected {expected} got {file_sha256(pt)}"):
        load_model(pt)


def test_round_trip_is_plain_data_with_its_checksum(tmp_path, highway_vae, highway_data):
    path = save_model(highway_vae, tmp_path / "m.pt", extra={"history": [{"epoch": 1, "val_loss": 0.5}]})
    info = json.loads(path.with_suffix(".json").read_text())
    assert info["sha256"] == file_sha256(path)
    assert info["final_epoch"] == {"epoch": 1, "val_loss": 0.5}
    torch.load(path, weights_only=True)
    back = load_model(path)
    w = torch.as_tensor(highway_data.windows[:3])
    torch.testing.assert_close(back.encode(w)[0], highway_vae.encode(w)[0], atol=0, rtol=0)
    with pytest.raises(TypeError):
        save_model(highway_vae, tmp_path / "n.pt", extra={"bad": Touch(tmp_path / "x")})


@pytest.mark.parametrize("name", sorted(p.stem for p in SHIPPED.glob("*.pt")))
def test_shipped_checkpoints_load_and_match_their_checksums(name):
    info = json.loads((SHIPPED / f"{name}.json").read_text())
    assert info["sha256"] == file_sha256(SHIPPED / f"{name}.pt")
    model = load_pretrained(name)
    assert name == model.scenario.name or name.startswith(model.scenario.name + "_")  # variants: <scenario>_<what>


def test_every_scenario_ships_a_checkpoint():
    assert set(SCENARIOS) <= {p.stem for p in SHIPPED.glob("*.pt")}
