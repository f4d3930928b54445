"""Figures of ``vapf-eval --plot``: the 3-D trajectories with the cylinders, E(t), the pair
distances and the heading / pitch angles per follower (like the paper's Figure 2)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_trace"]


def plot_trace(trace, path: str | Path, *, title: str = "") -> Path:
    """Write one PNG of :class:`train.eval.Trace` ``trace`` to ``path`` and return the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vapf_env.render import cylinder_surface

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t = trace.time
    n = trace.pos.shape[1]
    fig = plt.figure(figsize=(14, 8), dpi=90)
    gs = fig.add_gridspec(2, 4)
    ax = fig.add_subplot(gs[:, :2], projection="3d")
    for centre, radius, height in trace.obstacles:
        x, y, z = cylinder_surface(centre[0], radius, height)
        ax.plot_surface(x, y, z, color="grey", alpha=0.35, linewidth=0)
        if np.linalg.norm(centre[-1] - centre[0]) > 1e-6:  # a moving obstacle: its track and end pose
            ax.plot(centre[:, 0], centre[:, 1], centre[:, 2], color="grey", lw=0.8, ls=":")
            x, y, z = cylinder_surface(centre[-1], radius, height)
            ax.plot_surface(x, y, z, color="dimgrey", alpha=0.2, linewidth=0)
    colours = plt.cm.tab10(np.arange(n) % 10)
    for i in range(n):
        ax.plot(trace.pos[:, i, 0], trace.pos[:, i, 1], trace.pos[:, i, 2], lw=1.2, color=colours[i],
                label=f"follower {i}" if n <= 6 else None)
        ax.scatter(*trace.pos[0, i], color=colours[i], s=12)
    ax.plot(trace.leader[:, 0], trace.leader[:, 1], trace.leader[:, 2], "k--", lw=1, label="leader")
    ax.plot(trace.target[:, 0], trace.target[:, 1], trace.target[:, 2], "r:", lw=1.2, label="target")
    pts = np.concatenate([trace.pos.reshape(-1, 3), trace.target])
    lo, hi = pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0
    span = (hi - lo)[:2].max()
    mid = (hi + lo) / 2
    ax.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
    ax.set_ylim(mid[1] - span / 2, mid[1] + span / 2)
    ax.set_zlim(0, max(hi[2], 3.0))
    ax.set_box_aspect((1, 1, max(hi[2], 3.0) / span))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title("trajectories")

    ax = fig.add_subplot(gs[0, 2])
    ax.plot(t, trace.error, "k")
    ax.axhline(0.2, color="r", ls=":", lw=0.8, label="ε_f")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("E(t) [m]")
    ax.set_title("formation error")
    ax.legend(fontsize=7)

    ax = fig.add_subplot(gs[0, 3])
    iu, ju = np.triu_indices(n, k=1)
    for k in range(trace.pairs.shape[1]):
        ax.plot(t, trace.pairs[:, k], lw=0.8, label=f"{iu[k]}-{ju[k]}" if n <= 4 else None)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [m]")
    ax.set_title("pair distances")
    if n <= 4:
        ax.legend(fontsize=7)

    ax = fig.add_subplot(gs[1, 2])
    for i in range(n):
        ax.plot(t, np.degrees(np.unwrap(trace.beta[:, i])), lw=0.8, color=colours[i])
    ax.set_xlabel("t [s]")
    ax.set_ylabel("heading β [deg]")
    ax.set_title("heading")

    ax = fig.add_subplot(gs[1, 3])
    for i in range(n):
        ax.plot(t, np.degrees(trace.alpha[:, i]), lw=0.8, color=colours[i])
    ax.set_xlabel("t [s]")
    ax.set_ylabel("pitch α [deg]")
    ax.set_title("flight-path (pitch) angle")

    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
