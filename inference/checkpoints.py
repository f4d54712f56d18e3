"""Saving and loading trained VAEs, and the checkpoints shipped with the package.

A model file (``.pt``) holds the weights, the normalization statistics, the ``VAEConfig``
and the scenario's ``config()`` and observation layout; a ``.json`` beside it repeats the
configuration for people and records the ``sha256`` of the ``.pt``. Loading checks the scenario
and the observation layout and refuses a mismatch with a ``ValueError``.

Files are only plain data: tensors and JSON-like values (dicts, lists, strings, numbers), read
with ``torch.load(weights_only=True)``, so loading a file never runs code from it. A file that
needs more, or whose ``sha256`` differs from the one in the ``.json`` beside it, is refused with
a ``ValueError``.

Shipped checkpoints (``checkpoints/<scenario>.pt``) were trained with the commands in the
README; ``load_pretrained("intersection")`` returns one.
"""
from __future__ import annotations

import hashlib
import json
import pickle
import re
from pathlib import Path

import torch
from bayes_inverse.envs.scenarios import make_scenario
from bayes_inverse.envs.scenarios.base import Scenario

from .vae import StructuredVAE, VAEConfig

FORMAT_VERSION = 1
SHIPPED = Path(__file__).parent / "checkpoints"


def observation_layout(scenario: Scenario) -> dict:
    return {"window": scenario.window, "features": [c.name for c in scenario.observed], "hidden": list(scenario.hidden_keys)}


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_checkpoint(path: str | Path) -> dict:
    """The dict saved in ``path``, read without running code from the file.

    When the ``.json`` beside the file records a ``sha256``, the file must match it. Raises
    ``ValueError`` on a checksum mismatch or a file that is not a plain-tensor checkpoint.
    """
    path = Path(path)
    side = path.with_suffix(".json")
    if side.exists():
        try:
            info = json.loads(side.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{side}: unreadable checkpoint description ({e})") from e
        expected = info.get("sha256") if isinstance(info, dict) else None
        if expected is not None:
            actual = file_sha256(path)
            if actual != expected:
                raise ValueError(f"{path}: checksum mismatch with {side.name}: expected {expected} got {actual}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        why = re.search(r"WeightsUnpickler error: (.*?)(?:\. |$)", str(e), re.M)
        detail = f" ({why.group(1)})" if why else ""
        raise ValueError(f"{path} is not a plain-tensor checkpoint: it holds objects other than tensors and plain "
                         f"data, refused without loading{detail}") from e
    if not isinstance(ck, dict):
        raise ValueError(f"{path} is not a plain-tensor checkpoint (holds a {type(ck).__name__}, not a dict)")
    return ck


def save_model(model: StructuredVAE, path: str | Path, extra: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sc = model.scenario
    meta = {"format_version": FORMAT_VERSION, "vae": model.config.to_dict(), "scenario": sc.config(),
            "observation": observation_layout(sc)}
    plain = json.loads(json.dumps({**meta, "extra": extra or {}}))  # TypeError on anything but JSON-like data
    torch.save({"state_dict": model.state_dict(), **plain}, path)
    info = {**meta, "sha256": file_sha256(path)}
    if extra and "history" in extra and extra["history"]:
        info["final_epoch"] = extra["history"][-1]
    if extra and "train" in extra:
        info["train"] = extra["train"]
    path.with_suffix(".json").write_text(json.dumps(info, indent=2))
    return path


def load_model(path: str | Path, scenario: Scenario | None = None) -> StructuredVAE:
    """Load a VAE; with ``scenario`` given, refuse a model trained for another one."""
    ck = load_checkpoint(path)
    if ck.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: model format {ck.get('format_version')}, this version reads {FORMAT_VERSION}")
    if scenario is None:
        scenario = make_scenario(ck["scenario"]["scenario"])
    scenario.check_config(ck["scenario"], what=f"model {path}")
    if ck["observation"] != observation_layout(scenario):
        raise ValueError(f"model {path} expects observations {ck['observation']}, scenario {scenario.name!r} "
                         f"provides {observation_layout(scenario)}")
    model = StructuredVAE(scenario, VAEConfig.from_dict(ck["vae"]))
    model.load_state_dict(ck["state_dict"])
    model.eval()
    return model


def shipped_sha256(name: str) -> str | None:
    """The recorded ``sha256`` of the shipped checkpoint ``name`` (the one ``load_pretrained``
    checks the file against), ``None`` where none is shipped under that name."""
    side = (SHIPPED / f"{name}.pt").with_suffix(".json")
    return json.loads(side.read_text()).get("sha256") if side.exists() else None


def load_pretrained(name: str, scenario: Scenario | None = None) -> StructuredVAE:
    """The shipped checkpoint of scenario ``name``."""
    path = SHIPPED / f"{name}.pt"
    if not path.exists():
        available = sorted(p.stem for p in SHIPPED.glob("*.pt"))
        raise FileNotFoundError(f"no shipped checkpoint for {name!r}; available: {available}")
    return load_model(path, scenario)
