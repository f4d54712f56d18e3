"""Rendering of episodes: top-down frames, belief and prediction overlays, GIF/MP4 export.

Matplotlib draws everything (imported here, when rendering is asked for; install the
``render`` extra). Intersections: both roads with lane markings, vehicles as oriented boxes
with their trails, goals (the robot's known goal, the humans' true goals dimmed). The highway:
one lane, vehicles at their positions, speeds annotated; the view follows the vehicles.

Overlays (``draw(..., overlays=...)``): ``belief`` — samples of the hidden parameters
``(S, h)`` (goal samples for the intersections are drawn as points, the highway's desired
speed as a histogram inset) with optional ``belief_weights``; ``predictions`` — a list of
predicted trajectories ``(T+1, 2)`` (intersection) drawn as lines, with optional
``prediction_weights`` setting their opacity.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the scenarios draw themselves through this module (Scenario.renderer)
    from .scenarios.base import Scenario

COLORS = {"robot": "#d62728", "human": "#2ca02c"}


def _matplotlib():
    try:
        import matplotlib
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the installation
        raise ImportError("rendering needs matplotlib: pip install 'bayes-inverse-games[render]'") from e
    return matplotlib, plt


class EpisodeRenderer:
    """Draws frames of one episode of ``scenario``; ``interactive`` shows them in a window."""

    def __init__(self, scenario: Scenario, interactive: bool = False, size_px: int = 480):
        mpl, plt = _matplotlib()
        self.scenario = scenario
        self.interactive = interactive
        if not interactive:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.fig = Figure(figsize=(size_px / 100, size_px / 100), dpi=100)
            FigureCanvasAgg(self.fig)
        else:
            self.fig = plt.figure(figsize=(size_px / 100, size_px / 100), dpi=100)
        self.ax = self.fig.add_axes((0, 0, 1, 1))

    def clear(self) -> None:
        self.ax.cla()

    def close(self) -> None:
        if self.interactive:
            _, plt = _matplotlib()
            plt.close(self.fig)

    def draw(self, states: np.ndarray, theta: np.ndarray, overlays: dict | None = None) -> np.ndarray:
        """Frame ``(H, W, 3)`` uint8 of the episode so far: ``states (t+1, n)``, true ``theta (p,)``."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != self.scenario.state_dim:
            raise ValueError(f"states must have shape (t+1, {self.scenario.state_dim}), got {states.shape}")
        self.ax.cla()
        self.scenario.draw(self.ax, states, np.asarray(theta), overlays or {})
        self.fig.canvas.draw()
        frame = np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()
        if self.interactive:
            _, plt = _matplotlib()
            plt.pause(0.001)
        return frame


def _vehicle_color(scenario, i: int) -> str:
    return COLORS["robot"] if i == scenario.robot else COLORS["human"]


def draw_intersection(ax, scenario, states, theta, overlays):
    """Roads, vehicles with trails, goals and overlays of an intersection scenario."""
    from matplotlib.patches import Polygon, Rectangle

    g = scenario.settings.game.geometry
    half, L, r = g.road_width / 2, g.road_length / 2, g.vehicle_radius
    ax.set_facecolor("#c9d9b8")
    ax.add_patch(Rectangle((-half, -L), 2 * half, 2 * L, color="#6b6b6b", zorder=0))
    ax.add_patch(Rectangle((-L, -half), 2 * L, 2 * half, color="#6b6b6b", zorder=0))
    for a, b in (((0, -L), (0, -half)), ((0, half), (0, L)), ((-L, 0), (-half, 0)), ((half, 0), (L, 0))):
        ax.plot([a[0], b[0]], [a[1], b[1]], color="white", ls=(0, (6, 6)), lw=1, zorder=1)
    n_players = scenario.num_players
    P = scenario.positions(states)  # (t+1, N, 2)
    for i in range(n_players):
        col = _vehicle_color(scenario, i)
        ax.plot(P[:, i, 0], P[:, i, 1], color=col, lw=1.5, alpha=0.6, zorder=2)
        x = states[-1, scenario.state_slice(i)]
        px, py, th = x[0], x[1], x[3]
        c, s = math.cos(th), math.sin(th)
        length, width = 2.2 * r, 1.2 * r
        corners = [(px + c * dx - s * dy, py + s * dx + c * dy) for dx, dy in
                   ((length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2), (length / 2, -width / 2))]
        ax.add_patch(Polygon(corners, closed=True, color=col, zorder=4))
        ax.text(px, py + 2.4 * r, f"{scenario.player_names[i]} {x[2]:+.2f}", color="white", ha="center",
                va="bottom", fontsize=7, zorder=7)  # the player and its speed [units/s]
        goal = scenario.param(theta, f"{scenario.player_names[i]}.goal")
        ax.plot(*goal, marker="x" if i == scenario.robot else "*", color=col, ms=9, alpha=1.0 if i == scenario.robot else 0.5, zorder=3)
    belief = overlays.get("belief")
    if belief is not None:
        b = np.asarray(belief).reshape(len(belief), -1, 2)
        w = overlays.get("belief_weights")
        sizes = 6 if w is None else 4 + 60 * np.asarray(w) / max(np.max(w), 1e-9)
        for k in range(b.shape[1]):
            ax.scatter(b[:, k, 0], b[:, k, 1], s=sizes, color="#1f77b4", alpha=0.35, lw=0, zorder=5)
    preds = overlays.get("predictions") or []
    pw = overlays.get("prediction_weights")
    for j, tr in enumerate(preds):
        tr = np.asarray(tr)
        alpha = 0.8 if pw is None else 0.2 + 0.8 * float(pw[j])
        ax.plot(tr[:, 0], tr[:, 1], color="#ff7f0e", lw=1.2, alpha=alpha, zorder=6)
    ax.set_xlim(-L - 0.1, L + 0.1)
    ax.set_ylim(-L - 0.1, L + 0.1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    mode = scenario.mode_names[int(scenario.mode_of(np.asarray(theta, dtype=np.float64)[None])[0])]
    ax.text(-L + 0.05, L - 0.12, f"t = {len(states) - 1}   true goals: {mode}   x: robot goal, *: human goal (hidden)",
            color="white", fontsize=7, zorder=7)


def draw_highway(ax, scenario, states, theta, overlays):
    """The lane, vehicles with their speeds and the belief histogram of the highway scenario."""
    from matplotlib.patches import Rectangle

    P = scenario.positions(states)[..., 0]  # (t+1, N)
    lo, hi = P[-1].min() - 25.0, P[-1].max() + 25.0
    ax.set_facecolor("#c9d9b8")
    ax.add_patch(Rectangle((lo, -2.0), hi - lo, 4.0, color="#6b6b6b", zorder=0))
    for y in (-2.0, 2.0):
        ax.plot([lo, hi], [y, y], color="white", lw=2, zorder=1)
    for i in range(scenario.num_players):
        col = _vehicle_color(scenario, i)
        p, v = P[-1, i], states[-1, scenario.state_slice(i)][1]
        ax.add_patch(Rectangle((p - 2.25, -0.9), 4.5, 1.8, color=col, zorder=3))
        ax.text(p, 1.2, f"{scenario.player_names[i]} {v:.1f} m/s", ha="center", fontsize=8, zorder=4)
    ax.set_xlim(lo, hi)
    ax.set_ylim(-10, 10)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.text(lo + 1, 8, f"t = {len(states) - 1}   true desired speed {scenario.param(theta, 'human.v_des')[0]:.1f} m/s", fontsize=8, zorder=4)
    belief = overlays.get("belief")
    if belief is not None:
        inset = ax.inset_axes((0.05, 0.05, 0.35, 0.3))
        inset.hist(np.asarray(belief).reshape(-1), bins=30, range=(0, scenario.settings.max_speed), color="#1f77b4",
                   weights=overlays.get("belief_weights"))
        inset.axvline(scenario.param(theta, "human.v_des")[0], color=COLORS["human"])
        inset.set_yticks([])
        inset.tick_params(labelsize=6)


def render_episode(scenario: Scenario, states: np.ndarray, theta: np.ndarray, overlays: list[dict] | None = None,
                   size_px: int = 480) -> list[np.ndarray]:
    """Frames of every step of a finished episode ``states (steps+1, n)``."""
    r = EpisodeRenderer(scenario, size_px=size_px)
    return [r.draw(states[: t + 1], theta, None if overlays is None else overlays[t]) for t in range(len(states))]


def save_animation(frames: list[np.ndarray], path: str, fps: int = 10) -> str:
    """Write frames to ``path``: ``.gif`` (Pillow) or ``.mp4`` (needs ffmpeg on PATH)."""
    if not frames:
        raise ValueError("save_animation needs at least one frame")
    if path.endswith(".gif"):
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        return path
    if path.endswith(".mp4"):
        import shutil
        import subprocess

        if shutil.which("ffmpeg") is None:
            raise RuntimeError("writing .mp4 needs ffmpeg on PATH; write a .gif instead or install ffmpeg")
        h, w, _ = frames[0].shape
        cmd = ["ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", str(fps),
               "-i", "-", "-pix_fmt", "yuv420p", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", path]
        subprocess.run(cmd, input=b"".join(np.ascontiguousarray(f).tobytes() for f in frames), check=True)
        return path
    raise ValueError(f"unsupported animation format for {path!r}: use .gif or .mp4")
