"""Plots shared by commands (matplotlib, no screen needed)."""

from __future__ import annotations

from pathlib import Path



def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectories(trajs, path: str | Path, title: str = "pushing trajectories", max_count: int = 12) -> Path:
    """Block (solid) and car (dashed) paths of up to ``max_count`` trajectories, to a PNG."""
    from pushjax.sim.policies import POLICIES

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, t in enumerate(trajs[:max_count]):
        c = colors[i % len(colors)]
        ax.plot(t.block_pose[:, 0], t.block_pose[:, 1], "-", color=c, lw=1.5,
                label=f"#{t.index} {POLICIES[t.policy]} ({t.path_length:.1f} m)")
        ax.plot(t.car_pose[:, 0], t.car_pose[:, 1], "--", color=c, lw=0.8, alpha=0.7)
        ax.plot(*t.block_pose[0, :2], "o", color=c, ms=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title + "  (solid: block, dashed: car)")
    ax.grid(alpha=0.3)
    if len(trajs):
        ax.legend(fontsize=7, loc="best")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
