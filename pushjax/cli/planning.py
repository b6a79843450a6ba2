"""Subcommands of the planning layer: ``stable``, ``primitives`` and ``plan``."""

from __future__ import annotations

import dataclasses
import json

from pushjax import mechanics
from pushjax.cli.common import load_settings
from pushjax.outputs import check_out_file
from pushjax.planning import mprim, occupancy
from pushjax.planning.planner import check_start_goal, extent_around, planner_from_settings
from pushjax.planning.plot import plot_plan
from pushjax.planning.primitives import PushGeometry, generate


def _stable(args) -> int:
    scene = load_settings(args).scene
    mu = scene.friction_block_bumper if args.mu_pusher is None else args.mu_pusher
    side = scene.block_side if args.side is None else args.side
    d = scene.car.rear_to_origin + scene.bumper_offset if args.axle_to_face is None else args.axle_to_face
    wb = scene.car.wheelbase if args.wheelbase is None else args.wheelbase
    bumper = args.bumper_length
    mechanics.check_push_geometry(mu, side, d, wb, args.offset, bumper, c=args.c)
    out = mechanics.stable_push_set(
        mu, side, d, wb, c=args.c, offset=args.offset, bumper_length=float("inf") if bumper is None else bumper
    )
    report = {
        "inputs": {
            "mu_pusher": mu,
            "side_m": side,
            "axle_to_face_m": d,
            "wheelbase_m": wb,
            "offset_m": args.offset,
            "bumper_length_m": bumper,
        },
        "c_m": float(out["c"]),
    }
    for name in ("ellipsoid", "stable"):
        r = out[name]
        report[name] = {
            "feasible": bool(r["feasible"]),
            "r_min_m": float(r["r_min"]),
            "delta_min_rad": float(r["delta_min"]),
            "delta_max_rad": float(r["delta_max"]),
            "kappa_min_per_m": float(r["kappa_min"]),
            "kappa_max_per_m": float(r["kappa_max"]),
        }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"c = {report['c_m']:.6f} m")
        for name in ("ellipsoid", "stable"):
            r = report[name]
            print(
                f"{name:9s}: R_min = {r['r_min_m']:.4f} m, steering in [{r['delta_min_rad']:.4f}, "
                f"{r['delta_max_rad']:.4f}] rad" + ("" if r["feasible"] else "  (no stable push)")
            )
    return 0


def _settings_with(args):
    settings = load_settings(args)
    changes = {}
    if getattr(args, "reconfiguration", False):
        changes["reconfiguration"] = True
    if changes:
        settings = dataclasses.replace(settings, planner=dataclasses.replace(settings.planner, **changes))
    return settings


def _primitives(args) -> int:
    settings = _settings_with(args)
    geom = PushGeometry.from_settings(settings)
    prims = generate(settings.planner, geom)
    path = mprim.write(args.out, prims)
    print(
        f"wrote {len(prims.primitives)} primitives ({prims.num_headings} headings, "
        f"{prims.resolution} m cells, |kappa| <= {geom.kappa_max:.4f} 1/m) to {path}"
    )
    return 0


def _plan(args) -> int:
    check_start_goal(args.start, args.goal)  # before the map is sized from them
    if args.plot:
        check_out_file(args.plot, "--plot")
    settings = _settings_with(args)
    prims = mprim.read(args.mprim) if args.mprim else None
    if args.map:
        grid = occupancy.load_yaml(args.map)
        extent = None
    else:
        grid = None
        res = settings.planner.resolution if prims is None else prims.resolution
        extent = extent_around(args.start[:2], args.goal, res)
    planner = planner_from_settings(settings, grid=grid, prims=prims, footprint=args.footprint, extent=extent)
    planner.plan(args.start, args.goal, args.spacing)  # compiles; the timed plan below reuses it
    result = planner.plan(args.start, args.goal, args.spacing)
    plot = None
    if args.plot:
        plot = str(plot_plan(planner, result, args.plot, start=args.start, goal=args.goal))
    if args.json:
        out = result.to_json()
        out["start"], out["goal"] = list(args.start), list(args.goal)
        if plot:
            out["plot"] = plot
        print(json.dumps(out))
    elif result.found:
        print(
            f"found: cost {result.cost:.4f} m, {len(result.moves)} primitives "
            f"({result.reconfigurations} reconfigurations), {len(result.block_path)} path points, "
            f"goal error {100 * result.goal_error:.2f} cm, planned in {1000 * result.plan_time_s:.1f} ms"
        )
    else:
        print(result.message)
    return 0 if result.found else 1


def register(sub, common) -> None:
    p = sub.add_parser("stable", parents=[common], help="stable push set: c, turning radius, steering limits")
    p.add_argument("--mu-pusher", type=float, default=None, help="bumper-block friction (default: scene)")
    p.add_argument("--side", type=float, default=None, help="block side, m (default: scene)")
    p.add_argument(
        "--axle-to-face",
        type=float,
        default=None,
        help="rear axle to bumper face, m (default: scene rear_to_origin + bumper_offset)",
    )
    p.add_argument("--wheelbase", type=float, default=None, help="m (default: scene)")
    p.add_argument("--offset", type=float, default=0.0, help="block centre left of the car axis, m")
    p.add_argument("--bumper-length", type=float, default=None, help="m (default: covers the block face)")
    p.add_argument("--c", type=float, default=None, help="limit-surface size, m (default: uniform square)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_stable)

    p = sub.add_parser("primitives", parents=[common], help="write the stable motion primitives as .mprim")
    p.add_argument("--out", required=True, metavar="FILE.mprim")
    p.add_argument("--reconfiguration", action="store_true", help="add re-approach primitives")
    p.set_defaults(handler=_primitives)

    p = sub.add_parser("plan", parents=[common], help="plan a block path on an x-y-theta lattice")
    p.add_argument(
        "--start",
        type=float,
        nargs=3,
        required=True,
        metavar=("X", "Y", "TH"),
        help="block start pose: m, m, push heading rad",
    )
    p.add_argument("--goal", type=float, nargs=2, required=True, metavar=("X", "Y"), help="block goal, m")
    p.add_argument("--mprim", metavar="FILE", default=None, help="SBPL primitives (default: generate)")
    p.add_argument("--map", metavar="YAML", default=None, help="map_server map (default: empty)")
    p.add_argument(
        "--footprint",
        choices=("car+block", "point"),
        default=None,
        help="inflate by the car and block outline, or not (default: planner.footprint)",
    )
    p.add_argument("--spacing", type=float, default=None, help="output path spacing, m")
    p.add_argument("--reconfiguration", action="store_true", help="allow re-approaching another face")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", metavar="FILE.png", default=None)
    p.set_defaults(handler=_plan)
