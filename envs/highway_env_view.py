"""Frames of ``BayesInverse/Highway-v0`` drawn by highway-env's own graphics (pygame).

``HighwayEnvRenderer`` has the interface of ``rendering.EpisodeRenderer`` (``draw``, ``clear``,
``close``) and is what ``renderer="highway-env"`` selects in the highway environments::

    env = gym.make("BayesInverse/Highway-v0", render_mode="rgb_array", renderer="highway-env")

The 1-D highway becomes one straight highway-env lane; each player is a highway-env vehicle
at its position (meters along the lane) and speed, the robot in highway-env's ego colour and
the human in its traffic colour, the view centred between them (highway-env's default
600 x 150 pixels, 5.5 pixels per meter). Overlays (beliefs, predictions) are drawn by the
matplotlib renderer only. Needs the ``highway`` extra.
"""
from __future__ import annotations

import os

import numpy as np

from .scenarios.base import Scenario

LANE_START, LANE_LENGTH = -1_000.0, 100_000.0  #: [m]: the lane covers any episode's positions


class HighwayEnvRenderer:
    """Draws frames of one highway episode with highway-env's road and vehicle graphics."""

    def __init__(self, scenario: Scenario, interactive: bool = False, size_px: tuple[int, int] = (600, 150)):
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        try:
            import pygame
            from highway_env.road.graphics import WorldSurface
            from highway_env.road.road import Road, RoadNetwork
            from highway_env.vehicle.graphics import VehicleGraphics
            from highway_env.vehicle.kinematics import Vehicle
        except ImportError as e:  # pragma: no cover - depends on the installation
            raise ImportError("renderer='highway-env' needs highway-env: "
                              "pip install 'bayes-inverse-games[highway]'") from e
        if scenario.state_dim != 2 * scenario.num_players:
            raise ValueError(f"renderer='highway-env' draws 1-D scenarios (position, speed per player); "
                             f"{scenario.name!r} has state dimension {scenario.state_dim}")
        self._pygame = pygame
        self.scenario = scenario
        self.interactive = interactive
        self.size = tuple(int(s) for s in size_px)
        network = RoadNetwork.straight_road_network(lanes=1, start=LANE_START, length=LANE_LENGTH,
                                                    speed_limit=None)
        self.road = Road(network=network, np_random=np.random.default_rng(0), record_history=False)
        lane = network.get_lane(("0", "1", 0))
        self._lane = lane
        self.vehicles = [Vehicle(self.road, lane.position(-LANE_START, 0.0), lane.heading_at(0.0), 0.0)
                         for _ in range(scenario.num_players)]
        for i, v in enumerate(self.vehicles):
            v.color = VehicleGraphics.EGO_COLOR if i == scenario.robot else VehicleGraphics.BLUE
        self.road.vehicles.extend(self.vehicles)
        self.screen = None
        if interactive:
            pygame.display.init()
            pygame.display.set_caption(f"{scenario.env_name or scenario.name} (highway-env graphics)")
            self.screen = pygame.display.set_mode(self.size)
        self.surface = WorldSurface(self.size, 0, pygame.Surface(self.size))

    def clear(self) -> None:
        self.surface.fill((0, 0, 0))

    def close(self) -> None:
        if self.screen is not None:
            self._pygame.display.quit()
            self.screen = None

    def draw(self, states: np.ndarray, theta: np.ndarray, overlays: dict | None = None) -> np.ndarray:
        """Frame ``(H, W, 3)`` uint8 of the last state of ``states (t+1, n)`` (``theta`` unused)."""
        from highway_env.road.graphics import RoadGraphics

        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != self.scenario.state_dim:
            raise ValueError(f"states must have shape (t+1, {self.scenario.state_dim}), got {states.shape}")
        x = states[-1]
        for i, v in enumerate(self.vehicles):
            v.position = self._lane.position(float(x[2 * i]) - LANE_START, 0.0)
            v.speed = float(x[2 * i + 1])
        centre = np.mean([v.position for v in self.vehicles], axis=0)
        self.surface.move_display_window_to(centre)
        RoadGraphics.display(self.road, self.surface)
        RoadGraphics.display_traffic(self.road, self.surface, offscreen=self.screen is None)
        if self.screen is not None:
            self.screen.blit(self.surface, (0, 0))
            self._pygame.display.flip()
        return np.moveaxis(self._pygame.surfarray.array3d(self.surface), 0, 1).copy()
