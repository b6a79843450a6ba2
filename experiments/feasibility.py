"""Which cells of a robustness grid are mechanically feasible: the stable push set against each path.

A mechanics argument for issue 26's "possibly infeasible" cells (a low block-bumper friction with a
displaced start). On an arc of rear-axle curvature kappa the block, glued to the bumper a distance
``D`` ahead of the axle and ``e`` left of the car's axis, moves on a circle of radius
``rho = sqrt((1/kappa - e)^2 + D^2)``. The reference asks the block for a curvature ``kappa_p(s)`` along
its length, so the car must drive ``kappa(s) = 1 / (e + sign * sqrt(1/kappa_p^2 - D^2))``. The block
stays fixed on the bumper (quasi-statically) iff that lies in the stable push set
(:func:`pushjax.mechanics.stable_push_set`: the ellipsoidal limit surface, and the conservative
Lynch-Mason bound that holds for any pressure), which shrinks as the friction falls and as the block
sits off the bumper's centre. The slip angle the path demands at the block, ``atan(D kappa)``,
compares with the friction cone's half-angle ``atan(mu)``.

A cell whose demand stays inside the ellipsoid set everywhere is feasible with the block held still
on the bumper: a failure there is the controller's. A cell outside it on part of the path is not
thereby infeasible (the block may slide along the bumper and be steered back), and the report gives
the share of the path and the worst demand over the limit, to read beside the grid's success.

    python -m experiments.feasibility --paths thesis --out results/feasibility

Prints a table per path and writes ``feasibility.json`` (and ``.md``) under ``--out``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from experiments import _common, grid
from pushjax import config as config_lib
from pushjax import mechanics
from pushjax.settings import Settings

FRICTIONS = (0.3, 0.55, 0.8)  # block-bumper friction levels of the issue-26 grid
OFFSETS = (-0.05, -0.025, 0.0, 0.025, 0.05)  # block offsets on the bumper (m), left positive
SPACING = 0.02  # m between resampled path points
SMOOTH = 0.15  # m: the heading's rate taken over this length (the bumper's scale, not the polyline's)


def path_curvature(points: np.ndarray, spacing: float = SPACING, smooth: float = SMOOTH) -> np.ndarray:
    """Signed curvature (1/m, left positive) ``(M,)`` of the block path ``points (N, 2 or 3)`` every
    ``spacing`` m of its length: the rate of its heading along the arc, over ``smooth`` m centred on
    each point. The heading is the third column where given (a plan's block heading: its positions
    kink by millimetres where the lattice's primitives join, its heading does not), else the
    tangent of each segment, taken at the segment's middle."""
    pts = np.asarray(points, float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1))])
    if pts.shape[1] >= 3:
        at, heading = s, np.unwrap(pts[:, 2])
    else:
        d = np.diff(pts[:, :2], axis=0)
        at, heading = 0.5 * (s[1:] + s[:-1]), np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    u = np.arange(0.0, s[-1] + 0.5 * spacing, spacing)
    theta = np.interp(u, at, heading)
    w = max(1, int(round(0.5 * smooth / spacing)))
    if len(u) < 2 * w + 1:
        return np.zeros(len(u))
    k = (theta[2 * w :] - theta[: -2 * w]) / (u[2 * w :] - u[: -2 * w])
    return np.concatenate([np.full(w, k[0]), k, np.full(w, k[-1])])


def axle_curvature(kappa_path: np.ndarray, reach: float, offset: float) -> np.ndarray:
    """Rear-axle curvature (1/m) that carries a block ``reach`` m ahead of the axle and ``offset`` m
    left of the car's axis on a circle of curvature ``kappa_path``; inf (no car arc does) where the
    block's circle is tighter than ``reach``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return _axle_curvature(np.asarray(kappa_path, float), reach, offset)


def _axle_curvature(k: np.ndarray, reach: float, offset: float) -> np.ndarray:
    mag = np.abs(k)
    inv = np.where(mag > 1e-9, 1.0 / np.maximum(mag, 1e-9), np.inf)
    ok = inv > reach
    lateral = np.sqrt(np.where(ok, inv**2 - reach**2, 0.0))  # |axle radius - sign * offset|
    sign = np.sign(k)
    radius = np.where(mag > 1e-9, sign * lateral + offset, np.inf)  # signed rear-axle radius
    out = np.where(mag > 1e-9, 1.0 / np.where(radius == 0, 1e-12, radius), 0.0)
    return np.where(ok, out, np.sign(k) * np.inf)


def cell(kappa_axle: np.ndarray, limits: dict, spacing: float = SPACING) -> dict:
    """Share of the path (and metres) outside one stable set's curvature interval, and the worst
    demand over the limit (1: at the edge; > 1 outside)."""
    lo, hi, feasible = float(limits["kappa_min"]), float(limits["kappa_max"]), bool(limits["feasible"])
    if not feasible:
        return {
            "feasible_set": False,
            "outside_share": 1.0,
            "outside_m": len(kappa_axle) * spacing,
            "worst_ratio": None,
        }
    ratio = np.where(kappa_axle >= 0, kappa_axle / max(hi, 1e-12), kappa_axle / min(lo, -1e-12))
    outside = ratio > 1.0 + 1e-9
    return {
        "feasible_set": True,
        "outside_share": float(outside.mean()) if len(ratio) else 0.0,
        "outside_m": float(outside.sum() * spacing),
        "worst_ratio": float(np.max(ratio)) if len(ratio) else 0.0,
    }


def analyse(paths: dict[str, np.ndarray], settings, frictions=FRICTIONS, offsets=OFFSETS) -> dict:
    """Per path, per (friction, offset): both stable sets' verdicts and the demanded slip angles."""
    scene, car = settings.scene, settings.scene.car
    axle_to_face = car.rear_to_origin + scene.bumper_offset
    reach = axle_to_face + 0.5 * scene.block_side
    out = {"reach_m": reach, "paths": {}}
    for label, pts in paths.items():
        kp = path_curvature(pts)
        rows = []
        for mu in frictions:
            for e in offsets:
                sets = mechanics.stable_push_set(
                    mu, scene.block_side, axle_to_face, car.wheelbase, offset=e, bumper_length=scene.bumper_length
                )
                ka = axle_curvature(kp, reach, e)
                slip = np.degrees(np.arctan(reach * np.abs(ka[np.isfinite(ka)]))) if np.isfinite(ka).any() else [0.0]
                rows.append(
                    {
                        "friction_block_bumper": mu,
                        "offset": e,
                        "cone_deg": float(np.degrees(np.arctan(mu))),
                        "max_slip_deg": float(np.max(slip)) if np.isfinite(ka).all() else float("inf"),
                        "max_path_curvature": float(np.max(np.abs(kp))) if len(kp) else 0.0,
                        "ellipsoid": cell(ka, sets["ellipsoid"]),
                        "stable": cell(ka, sets["stable"]),
                    }
                )
        out["paths"][label] = rows
    return out


def verdict(c: dict) -> str:
    if not c["feasible_set"]:
        return "no stable push"
    if c["outside_share"] == 0.0:
        return f"holds ({c['worst_ratio']:.2f})"
    return f"slides on {100 * c['outside_share']:.0f}% ({c['worst_ratio']:.2f})"


def markdown(result: dict) -> str:
    lines = [
        "# Stable push set against the paths' demand",
        "",
        f"Block centre {result['reach_m']:.3f} m ahead of the rear axle. Each cell: the ellipsoid set "
        "(the Lynch-Mason bound for any pressure): 'holds' = the demanded rear-axle curvature stays inside "
        "everywhere, else the share of the path outside; in brackets the worst demand / limit.",
        "",
    ]
    for label, rows in result["paths"].items():
        lines += [f"## {label} (max path curvature {rows[0]['max_path_curvature']:.2f} 1/m)", ""]
        lines += ["| mu_b | offset cm | cone deg | slip deg | ellipsoid | any pressure |", "|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(
                f"| {r['friction_block_bumper']:g} | {100 * r['offset']:+.1f} | {r['cone_deg']:.1f} | "
                f"{r['max_slip_deg']:.1f} | {verdict(r['ellipsoid'])} | {verdict(r['stable'])} |"
            )
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--paths", default="thesis", help="as experiments.robustness --paths")
    p.add_argument("--frictions", default=",".join(map(str, FRICTIONS)), help="block-bumper frictions")
    p.add_argument("--offsets", default=",".join(map(str, OFFSETS)), help="block offsets on the bumper (m)")
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--out", default="results/feasibility")
    args = p.parse_args(argv)
    try:
        frictions = [float(v) for v in args.frictions.split(",")]
        offsets = [float(v) for v in args.offsets.split(",")]
    except ValueError as e:
        raise SystemExit(f"--frictions / --offsets: comma lists of numbers ({e})") from None
    if not all(0.0 < m for m in frictions):
        raise SystemExit(f"--frictions {args.frictions}: every friction must be > 0")
    settings = config_lib.override(Settings(), args.set)
    result = analyse(grid.resolve_paths(args.paths, settings), settings, frictions, offsets)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(result)
    (out / "feasibility.md").write_text(text)
    _common.write_json(out, "feasibility", result, quiet=True)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
