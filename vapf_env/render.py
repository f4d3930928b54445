"""Matplotlib rendering, imported lazily and kept out of the core."""

from __future__ import annotations

import numpy as np

__all__ = ["render_frame", "cylinder_surface", "Trail", "positions"]


def positions(state, lane: int = 0) -> np.ndarray:
    """Followers, leader and target of ``lane`` ``(N + 2, 3)`` [m]: one row of a trail."""
    return np.concatenate([state.pos[lane], state.leader_pos[lane][None], state.target_pos[lane][None]], axis=0)


class Trail:
    """What an adapter draws: the trail of lane 0 ``(T, N + 2, 3)`` and one reused figure.

    ``mode`` is the adapter's ``render_mode`` (None, ``"rgb_array"`` or ``"human"``); with None
    nothing is recorded and :meth:`frame` returns None.
    """

    def __init__(self, mode: str | None):
        if mode is not None:
            from .extras import require_extra

            require_extra("matplotlib", "plot", f"render_mode={mode!r}")
        self.mode = mode
        self.points: list[np.ndarray] = []
        self.figure = None

    def reset(self, state) -> None:
        self.points = [positions(state)] if self.mode is not None else []

    def append(self, state) -> None:
        if self.mode is not None:
            self.points.append(positions(state))

    def frame(self, state):
        """``(H, W, 3)`` uint8 for ``"rgb_array"``; draws (and returns None) for ``"human"``."""
        if self.mode is None or not self.points:
            return None
        frame, self.figure = render_frame(state, np.array(self.points), figure=self.figure, show=self.mode == "human")
        return frame if self.mode == "rgb_array" else None

    def close(self) -> None:
        if self.figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self.figure)
            self.figure = None


def cylinder_surface(center, radius, height, n: int = 24):
    """Mesh (X, Y, Z) of an upright cylinder's side for ``plot_surface``."""
    theta = np.linspace(0, 2 * np.pi, n)
    z = np.linspace(center[2] - height / 2, center[2] + height / 2, 2)
    th, zz = np.meshgrid(theta, z)
    return center[0] + radius * np.cos(th), center[1] + radius * np.sin(th), zz


def render_frame(state, trail: np.ndarray, *, lane: int = 0, figure=None, show: bool = False,
                 size=(640, 480)):
    """Draw lane ``lane`` of ``state`` with the trail ``(T, N + 2, 3)`` (followers, leader,
    target). Returns (frame ``(H, W, 3)`` uint8, figure)."""
    import matplotlib

    if not show:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if figure is None:
        figure = plt.figure(figsize=(size[0] / 100, size[1] / 100), dpi=100)
    figure.clf()
    ax = figure.add_subplot(projection="3d")
    n = state.num_followers
    for j in np.nonzero(state.obstacle_active[lane])[0]:
        x, y, z = cylinder_surface(state.obstacle_center[lane, j], state.obstacle_radius[lane, j],
                                   state.obstacle_height[lane, j])
        ax.plot_surface(x, y, z, color="grey", alpha=0.35, linewidth=0)
    for i in range(n):
        ax.plot(trail[:, i, 0], trail[:, i, 1], trail[:, i, 2], lw=1)
    ax.plot(trail[:, n, 0], trail[:, n, 1], trail[:, n, 2], "k--", lw=1, label="leader")
    ax.plot(trail[:, n + 1, 0], trail[:, n + 1, 1], trail[:, n + 1, 2], "r:", lw=1, label="target")
    p = state.pos[lane]
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], c="tab:blue", s=20)
    ax.scatter(*state.leader_pos[lane], c="k", marker="x", s=30)
    ax.scatter(*state.target_pos[lane], c="r", marker="*", s=60)
    pts = trail.reshape(-1, 3)
    lo, hi = pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0
    span = (hi - lo).max()
    mid = (hi + lo) / 2
    ax.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
    ax.set_ylim(mid[1] - span / 2, mid[1] + span / 2)
    ax.set_zlim(0, max(hi[2], 3.0))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(f"t = {state.time[lane]:.2f} s")
    figure.canvas.draw()
    frame = np.asarray(figure.canvas.buffer_rgba())[..., :3].copy()
    if show:
        plt.pause(0.001)
    return frame, figure
