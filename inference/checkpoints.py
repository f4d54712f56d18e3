"""Saving and loading trained VAEs, and the checkpoints shipped with the package.

A model file (``.pt``) holds the weights, the normalization statistics, the ``VAEConfig``
and the scenario's ``config()`` and observation layout; a ``.json`` beside it repeats the
configuration for people. Loading checks the scenario and the observation layout and refuses
a mismatch with a ``ValueError``.

Shipped checkpoints (``checkpoints/<scenario>.pt``) were trained with the commands in the
README; ``load_pretrained("intersection")`` returns one.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
from bayes_inverse.envs.scenarios import make_scenario
from bayes_inverse.envs.scenarios.base import Scenario

from .vae import StructuredVAE, VAEConfig

FORMAT_VERSION = 1
SHIPPED = Path(__file__).parent / "checkpoints"


def observation_layout(scenario: Scenario) -> dict:
    return {"window": scenario.window, "features": [c.name for c in scenario.observed], "hidden": list(scenario.hidden_keys)}


def save_model(model: StructuredVAE, path: str | Path, extra: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sc = model.scenario
    meta = {"format_version": FORMAT_VERSION, "vae": model.config.to_dict(), "scenario": sc.config(),
            "observation": observation_layout(sc)}
    torch.save({"state_dict": model.state_dict(), **meta, "extra": extra or {}}, path)
    info = dict(meta)
    if extra and "history" in extra and extra["history"]:
        info["final_epoch"] = extra["history"][-1]
    if extra and "train" in extra:
        info["train"] = extra["train"]
    path.with_suffix(".json").write_text(json.dumps(info, indent=2))
    return path


def load_model(path: str | Path, scenario: Scenario | None = None) -> StructuredVAE:
    """Load a VAE; with ``scenario`` given, refuse a model trained for another one."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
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


def load_pretrained(name: str, scenario: Scenario | None = None) -> StructuredVAE:
    """The shipped checkpoint of scenario ``name``."""
    path = SHIPPED / f"{name}.pt"
    if not path.exists():
        available = sorted(p.stem for p in SHIPPED.glob("*.pt"))
        raise FileNotFoundError(f"no shipped checkpoint for {name!r}; available: {available}")
    return load_model(path, scenario)
