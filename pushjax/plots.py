"""Plots shared by commands (matplotlib, no screen needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pushjax.sim.policies import POLICIES
from pushjax.sim.scene import SceneConfig


def _pyplot():
    import matplotlib  # on first use: it takes about a second to import, and most commands draw nothing

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after use("Agg"): draws without a screen

    return plt


def save_figure(fig, path, dpi: int = 110, tight: bool = True) -> Path:
    """Writes ``fig`` to ``path`` (creating its folder; a name without a suffix gets ``.png``, as
    matplotlib would add it), closes it and returns the path written."""
    path = Path(path)
    if not path.suffix:
        path = path.with_name(path.name + ".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, **({"bbox_inches": "tight"} if tight else {}))
    _pyplot().close(fig)
    return path


def plot_trajectories(trajs, path: str | Path, title: str = "pushing trajectories", max_count: int = 12) -> Path:
    """Block (solid) and car (dashed) paths of up to ``max_count`` trajectories, to a PNG."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, t in enumerate(trajs[:max_count]):
        c = colors[i % len(colors)]
        ax.plot(
            t.block_pose[:, 0],
            t.block_pose[:, 1],
            "-",
            color=c,
            lw=1.5,
            label=f"#{t.index} {POLICIES[t.policy]} ({t.path_length:.1f} m)",
        )
        ax.plot(t.car_pose[:, 0], t.car_pose[:, 1], "--", color=c, lw=0.8, alpha=0.7)
        ax.plot(*t.block_pose[0, :2], "o", color=c, ms=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title + "  (solid: block, dashed: car)")
    ax.grid(alpha=0.3)
    if len(trajs):
        ax.legend(fontsize=7, loc="best")
    return save_figure(fig, path, dpi=120)


def plot_slide_vs_steer(
    panels,
    path: str | Path,
    limits: dict | None = None,
    slide_limit: float | None = None,
    title: str = "sliding along the bumper against steering",
) -> Path:
    """Thesis Figs. 5.4/5.5: the block's slide along the bumper (cm) against the steering angle (rad).

    ``panels``: ``{title: [(label, steer (T,), slide (T,) m), ...]}``, one subplot each; points are
    coloured by the sign and size of the steering (right turns pink, left turns violet, as in the
    thesis) and the first run of a panel is drawn as points, later runs as thin lines. ``limits``:
    ``{name: (delta_min, delta_max)}`` stable-push steering limits (rad, vertical lines), or
    ``{name: (slides (M,) m, delta_min (M,), delta_max (M,))}`` for limits that depend on the block's
    offset (curves). ``slide_limit`` m: where the block leaves the bumper (horizontal lines).
    """
    plt = _pyplot()
    n = max(1, len(panels))
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.4 * rows), squeeze=False)
    styles = ["--", ":", "-.", (0, (5, 1))]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    flat = [a for row in axes for a in row]
    for k in range(len(panels), len(flat)):
        flat[k].axis("off")
    sc = None
    for ax, (name, runs) in zip(flat, panels.items()):
        for j, (label, steer, slide) in enumerate(runs):
            steer, slide = np.asarray(steer, float), 100.0 * np.asarray(slide, float)
            if j == 0:
                sc = ax.scatter(steer, slide, c=steer, cmap="cool", s=6, vmin=-0.4, vmax=0.4, label=label, zorder=3)
            else:
                ax.plot(steer, slide, "-", lw=0.7, alpha=0.8, color=colors[j % len(colors)], label=label)
        for k, (lname, lim) in enumerate((limits or {}).items()):
            st = styles[k % len(styles)]
            if len(lim) == 2:
                for v in lim:
                    ax.axvline(float(v), color="k", ls=st, lw=1, label=f"{lname} limit" if v == lim[0] else None)
            else:
                s, lo, hi = (np.asarray(x, float) for x in lim)
                ax.plot(lo, 100 * s, color="k", ls=st, lw=1, label=f"{lname} limit")
                ax.plot(hi, 100 * s, color="k", ls=st, lw=1)
        if slide_limit is not None:
            for v in (-slide_limit, slide_limit):
                ax.axhline(100 * v, color="r", ls=":", lw=1, label="bumper end" if v > 0 else None)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("steering (rad, + = left)")
        ax.set_ylabel("slide along the bumper (cm, + = car's left)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="best")
    if sc is not None:
        fig.colorbar(sc, ax=flat, shrink=0.8, label="steering (rad)")
    fig.suptitle(title)
    return save_figure(fig, path)


def plot_block_predictions(panels, path: str | Path, title: str = "multi-step block predictions") -> Path:
    """Thesis Fig. 5.2: predicted against recorded block paths over held-out trajectories.

    ``panels``: ``{title: {"recorded": (T, 2), model name: (T, 2), ...}}`` world xy in m, one subplot
    per trajectory; the recorded path is black, each model a coloured dashed line.
    """
    plt = _pyplot()
    n = max(1, len(panels))
    cols = min(n, 2)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 5 * rows), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (name, paths) in enumerate(panels.items()):
        ax = axes[k // cols][k % cols]
        j = 0
        for label, xy in paths.items():
            xy = np.asarray(xy, float)
            if label == "recorded":
                ax.plot(xy[:, 0], xy[:, 1], "k-", lw=2, label="recorded")
                ax.plot(*xy[0], "ko", ms=4)
            else:
                ax.plot(xy[:, 0], xy[:, 1], "--", lw=1.3, color=colors[j % len(colors)], label=label)
                j += 1
        ax.set_title(name, fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.suptitle(title)
    return save_figure(fig, path)


def plot_heatmaps(panels, path: str | Path, title: str = "success rate per cell", mark: float | None = 0.8) -> Path:
    """Success rates (0-1) of a grid of conditions as heat maps, the value written in each cell.

    ``panels``: rows of panels, each a dict with ``values (R, C)`` (NaN: no loops), ``counts`` and
    ``successes (R, C)`` (written under the rate), ``row_labels``, ``col_labels``, ``ylabel``,
    ``xlabel`` and ``title``. Cells below ``mark`` get a thick black outline and bold text. One
    colour scale (red 0 to green 1) for every panel.
    """
    plt = _pyplot()
    rows, cols = len(panels), max(len(r) for r in panels)
    fig, axes = plt.subplots(
        rows, cols, figsize=(3.6 * cols + 1, 3.0 * rows + 0.6), squeeze=False, layout="constrained"
    )
    image = None
    for i, row in enumerate(panels):
        for j in range(cols):
            ax = axes[i][j]
            if j >= len(row):
                ax.axis("off")
                continue
            p = row[j]
            values = np.asarray(p["values"], float)
            image = ax.imshow(values, cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
            for r, c in np.ndindex(values.shape):
                if not np.isfinite(values[r, c]):
                    ax.text(c, r, "-", ha="center", va="center", fontsize=7, color="0.4")
                    continue
                low = mark is not None and values[r, c] < mark
                ax.text(
                    c,
                    r,
                    f"{100 * values[r, c]:.0f}%\n{int(p['successes'][r][c])}/{int(p['counts'][r][c])}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    fontweight="bold" if low else "normal",
                )
                if low:
                    ax.add_patch(plt.Rectangle((c - 0.5, r - 0.5), 1, 1, fill=False, ec="k", lw=2.2))
            ax.set_xticks(range(values.shape[1]), p["col_labels"], fontsize=7)
            ax.set_yticks(range(values.shape[0]), p["row_labels"], fontsize=7)
            ax.set_xlabel(p["xlabel"], fontsize=8)
            ax.set_ylabel(p["ylabel"], fontsize=8)
            ax.set_title(p["title"], fontsize=8)
    if image is not None:
        fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.6, label="success rate")
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, path, tight=False)


def _box(center_pose, forward: float, back: float, half_width: float):
    """Corners (5, 2) of a rectangle reaching ``forward`` m ahead and ``back`` m behind the pose."""
    x, y, th = center_pose
    local = np.array(
        [
            [forward, -half_width],
            [forward, half_width],
            [-back, half_width],
            [-back, -half_width],
            [forward, -half_width],
        ]
    )
    c, s = np.cos(th), np.sin(th)
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def animate_push(
    log: dict, path, out: str | Path, scene=None, dt: float = 0.02, frames: int = 120, fps: int = 20
) -> Path:
    """Top-down animation (GIF) of a closed-loop log: the car with its bumper, the block, their traces
    and the reference. Needs only matplotlib and Pillow (no OpenGL), so it works on headless machines.

    log: ``car (T, 3)``, ``block (T, 3)`` world poses; path: ``(N, 2|3)`` m; ``frames`` evenly spaced
    snapshots, played at ``fps``.
    """
    from matplotlib import animation  # matplotlib on use, as in _pyplot

    scene = scene or SceneConfig()
    plt = _pyplot()
    car, block, path = np.asarray(log["car"]), np.asarray(log["block"]), np.asarray(path)
    idx = np.unique(np.linspace(0, len(car) - 1, min(frames, len(car))).astype(int))
    fig, ax = plt.subplots(figsize=(6, 6))
    pts = np.concatenate([path[:, :2], car[:, :2], block[:, :2]])
    lo, hi = pts.min(0) - 0.5, pts.max(0) + 0.5
    span = max(hi - lo) / 2
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - span, mid[0] + span)
    ax.set_ylim(mid[1] - span, mid[1] + span)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.plot(path[:, 0], path[:, 1], "k--", lw=1, label="reference")
    (block_trace,) = ax.plot([], [], color="tab:orange", lw=1.5, label="block")
    (car_trace,) = ax.plot([], [], color="tab:blue", lw=1, label="car")
    (body,) = ax.plot([], [], color="tab:blue", lw=2)
    (bumper,) = ax.plot([], [], color="k", lw=3)
    (cube,) = ax.plot([], [], color="tab:orange", lw=2)
    stamp = ax.text(0.02, 0.96, "", transform=ax.transAxes, fontsize=9, va="top")
    ax.legend(loc="lower right", fontsize=8)
    length_back = scene.car.rear_to_origin + 0.05
    half_w = 0.5 * scene.car.track + 0.03
    b_half = 0.5 * scene.bumper_length

    def draw(k):
        i = idx[k]
        block_trace.set_data(block[: i + 1, 0], block[: i + 1, 1])
        car_trace.set_data(car[: i + 1, 0], car[: i + 1, 1])
        body.set_data(*_box(car[i], scene.bumper_offset - 0.02, length_back, half_w).T)
        face = _box(car[i], scene.bumper_offset, 0.0, b_half)[:2]
        bumper.set_data(face[:, 0], face[:, 1])
        h = 0.5 * scene.block_side
        cube.set_data(*_box(block[i], h, h, h).T)
        stamp.set_text(f"t = {i * dt:.1f} s")
        return block_trace, car_trace, body, bumper, cube, stamp

    anim = animation.FuncAnimation(fig, draw, frames=len(idx), blit=True)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    anim.save(out, writer=animation.PillowWriter(fps=fps))
    plt.close(fig)
    return out
