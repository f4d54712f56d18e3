"""Pieces shared by the Gymnasium, vector and PettingZoo shells of the simulation core:
spaces, the info record, reset options, and rendering of one episode."""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from .core import BatchedSimulation
from .observation import ObservationLayout

RESET_OPTIONS = ("x0", "theta", "modes")


def robot_spaces(scenario, player: int | None = None, observation_noise=None) -> tuple[spaces.Box, spaces.Box]:
    """Observation and action spaces of one player (default: the robot); with
    ``observation_noise``, the noisy entries' bounds widened (``ObservationLayout.bounds``)."""
    p = scenario.robot if player is None else player
    layout = ObservationLayout.of(scenario, p)
    dyn = scenario.game.dynamics.subsystems[p]
    lo, hi = layout.bounds(scenario, observation_noise)
    obs = spaces.Box(lo, hi, dtype=np.float64)
    act = spaces.Box(np.array(dyn.control_lower, dtype=np.float32), np.array(dyn.control_upper, dtype=np.float32), dtype=np.float32)
    return obs, act


#: the entries of the oracle channel (``info["oracle"]`` of an environment made with ``oracle=True``)
ORACLE_KEYS = ("true_parameters", "hidden_parameters", "mode", "mode_name")


def episode_info(sim: BatchedSimulation, i: int, converged=None, iterations=None, oracle: bool = False) -> dict[str, Any]:
    """The info of episode ``i``: diagnostics that reveal no hidden parameter (the robot's own
    known parameters, distances, the humans' solver status, clipped actions) and, with
    ``oracle``, the truth under ``info["oracle"]`` (``ORACLE_KEYS``)."""
    sc = sim.scenario
    r = sc.robot
    info = {
        "t": int(sim.times[i]),
        "known_parameters": sc.known_parameters(sim.theta[i].cpu().numpy()),
        "min_distance": float(sim.min_distance[i, r].min()),
        "min_pair_distance": sim.min_distance[i].cpu().numpy().copy(),
        "human_fallbacks": int(sim.fallbacks[i]),
        "clipped_actions": int(sim.clipped[i]),
        "contact": bool(sim.in_contact[i]),
        "contact_steps": int(sim.contact_steps[i]),
    }
    if converged is not None:
        info["human_solver_converged"] = bool(converged[i])
        info["human_solver_iterations"] = int(iterations[i])
    if oracle:
        info["oracle"] = {
            "true_parameters": sim.theta[i].cpu().numpy().copy(),
            "hidden_parameters": sc.hidden(sim.theta[i]).cpu().numpy().copy(),
            "mode": int(sim.modes[i]),
            "mode_name": sc.mode_names[int(sim.modes[i])],
        }
    return info


def observe(sim: BatchedSimulation, layout: ObservationLayout, space: spaces.Box) -> np.ndarray:
    """``(B, dim)`` observations of ``layout``'s player (``sim.observation``), noisy ones clipped
    to ``space``'s bounds."""
    clip = (space.low, space.high) if sim.noisy else None
    return layout.build(*sim.observation(layout.player), sim.theta, clip=clip)


def episode_ends(sim: BatchedSimulation, terminate_on_contact: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(terminated, truncated)`` ``(B,)`` of the step just taken: terminated on contact (with
    ``terminate_on_contact``), else truncated at the scenario's episode length."""
    terminated = sim.in_contact.cpu().numpy() & bool(terminate_on_contact)
    return terminated, sim.truncated.cpu().numpy() & ~terminated


def episode_success(sim: BatchedSimulation) -> np.ndarray | None:
    """Whether each episode ``(B,)`` succeeds as it stands, where the scenario has a goal (else
    ``None``): the robot within ``goal_tolerance`` of its goal, with no step in contact."""
    reached = sim.scenario.goal_reached(sim.state, sim.theta)
    if reached is None:
        return None
    return (reached & (sim.contact_steps == 0)).cpu().numpy()


def add_success(info: dict, sim: BatchedSimulation, i: int) -> dict:
    """``info["is_success"]`` of episode ``i`` at its end, where the scenario has a goal
    (stable-baselines3's convention; ``episode_success``)."""
    success = episode_success(sim)
    if success is not None:
        info["is_success"] = bool(success[i])
    return info


def reset_options(options: dict | None, single: bool, strict: bool = True) -> dict:
    """``x0``, ``theta``, ``modes`` from reset options (a batch axis added for single episodes:
    there ``modes`` may be ``0`` or ``[0]``).

    ``modes`` fixes the prior mode the parameters are drawn from; ``theta`` without ``modes``
    is labelled with its own mode (``BatchedSimulation.reset`` checks both and raises
    ``ValueError`` for labels outside ``0..len(mode_names) - 1``). Unknown keys raise
    ``ValueError`` (``strict``) or are returned under ``"unknown"``. ``options`` must be a
    mapping or ``None``: anything else (a number, a string, a list of pairs) is a
    ``ValueError`` naming its type."""
    if options is not None and not isinstance(options, Mapping):
        raise ValueError(f"reset options must be a dict (or None), got {type(options).__name__}: {options!r}")
    options = dict(options or {})
    unknown = sorted(set(options) - set(RESET_OPTIONS))
    if unknown and strict:
        raise ValueError(f"unknown reset options {unknown}; accepted: {', '.join(RESET_OPTIONS)}")
    out = {}
    for k in RESET_OPTIONS:
        v = options.get(k)
        if v is None:
            out[k] = None
        elif k == "modes":
            out[k] = np.atleast_1d(np.asarray(v)) if single else np.asarray(v)
        else:
            out[k] = np.asarray(v)[None] if single else np.asarray(v)
    out["unknown"] = unknown
    return out


def check_reset_bounds(scenario, opts: dict) -> None:
    """``ValueError`` unless a reset's ``x0`` lies within ``scenario.state_box()`` (what the
    scenario's own episodes reach) and its ``theta`` within ``scenario.parameter_box()``: the
    observation space is bounded by them."""
    for key, (lo, hi) in (("x0", scenario.state_box()), ("theta", scenario.parameter_box())):
        v = opts.get(key)
        if v is None:
            continue
        v = np.asarray(v, dtype=np.float64)
        if v.shape[-1:] != lo.shape:
            continue  # the simulation's own shape check says what was expected
        rows = v.reshape(-1, lo.size)
        bad = (rows < lo - 1e-9) | (rows > hi + 1e-9)
        if bad.any():
            i, j = (int(k) for k in np.argwhere(bad)[0])
            what = "the states the scenario's episodes reach" if key == "x0" else "the prior's range"
            raise ValueError(f"reset option {key}: entry {j} = {float(rows[i, j])!r} is outside [{lo[j]:.6g}, {hi[j]:.6g}] "
                             f"({what}, which bounds the observation space)")


class EpisodeRendering:
    """``render()`` / ``close()`` of a shell over a one-episode simulation ``self.sim``."""

    _renderer = None
    renderer = "matplotlib"  #: which of ``scenario.renderers`` draws the frames

    def render(self):
        if self.render_mode is None:
            return None
        if self._renderer is None:
            self._renderer = self.scenario.make_renderer(self.renderer, interactive=self.render_mode == "human")
        frame = self._renderer.draw(self.sim.states[0, : self.sim.t + 1].cpu().numpy(), self.sim.theta[0].cpu().numpy())
        return frame if self.render_mode == "rgb_array" else None

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
