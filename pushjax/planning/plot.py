"""Picture of a plan: the map, its inflated obstacles, the primitives used and the paths."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pushjax.plots import _pyplot, save_figure


def plot_plan(planner, result, path, start=None, goal=None) -> Path:
    """Writes a PNG of ``result`` (a :class:`PlanResult`) on ``planner``'s map; returns the path."""
    plt = _pyplot()
    grid = planner.grid
    x0, x1, y0, y1 = grid.extent
    fig, ax = plt.subplots(figsize=(7, 7 * (y1 - y0) / max(x1 - x0, 1e-9) + 0.5))
    ax.imshow(
        planner.blocked.all(axis=0), origin="lower", extent=(x0, x1, y0, y1), cmap="Blues", alpha=0.25, vmin=0, vmax=1
    )
    ax.imshow(
        np.ma.masked_where(~grid.occupied, grid.occupied),
        origin="lower",
        extent=(x0, x1, y0, y1),
        cmap="gray_r",
        vmin=0,
        vmax=1,
    )
    if result.found:
        for k, (cx, cy, _) in result.moves:
            p = planner.prims.primitives[k]
            if p.is_reconfiguration:
                ax.plot(cx, cy, "o", ms=9, mfc="none", mec="tab:purple")
            else:
                ax.plot(p.poses[:, 0] + cx, p.poses[:, 1] + cy, "-", lw=3, alpha=0.35)
        ax.plot(result.block_path[:, 0], result.block_path[:, 1], "k-", lw=1.2, label="block reference")
        ax.plot(result.car_path[:, 0], result.car_path[:, 1], "--", color="tab:red", lw=1, label="car origin")
    if start is not None:
        ax.plot(start[0], start[1], "g^", ms=9, label="start")
    if goal is not None:
        ax.plot(goal[0], goal[1], "r*", ms=12, label="goal")
    ax.set(
        xlim=(x0, x1),
        ylim=(y0, y1),
        xlabel="x (m)",
        ylabel="y (m)",
        aspect="equal",
        title=(f"cost {result.cost:.3f} m, {len(result.moves)} primitives" if result.found else result.message),
    )
    ax.legend(loc="best", fontsize=8)
    return save_figure(fig, path)
