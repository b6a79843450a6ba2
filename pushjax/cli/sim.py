"""Subcommands of the simulator layer: ``scene``, ``generate`` and ``plot-data``."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import mujoco  # loaded by pushjax.settings (the simulator's config) already

from pushjax import data as data_lib
from pushjax.cli.common import load_settings
from pushjax.outputs import check_out_file
from pushjax.plots import plot_trajectories
from pushjax.settings import Settings
from pushjax.sim.generate import generate
from pushjax.sim.scene import PRESETS, build_mjcf, preset


def _scene(args) -> int:
    # --config and --set apply on top of the preset, every value they name kept.
    base = None if args.preset is None else Settings(scene=preset(args.preset))
    xml = build_mjcf(load_settings(args, base=base).scene)
    mujoco.MjModel.from_xml_string(xml)  # refuse to write a file MuJoCo cannot load
    if args.out is None:
        sys.stdout.write(xml + "\n")
    else:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(xml)
        print(f"wrote {out}")
    return 0


def _generate(args) -> int:
    settings = load_settings(args)
    data = settings.data
    if args.trajectories is not None:
        data = dataclasses.replace(data, trajectories=args.trajectories)
    if args.seed is not None:
        data = dataclasses.replace(data, seed=args.seed)
    settings = dataclasses.replace(settings, data=data)
    stray = [
        flag
        for flag, value in (
            ("--coordinator", args.coordinator),
            ("--num-processes", args.num_processes),
            ("--process-id", args.process_id),
        )
        if value is not None
    ]
    if stray and not args.distributed:  # else every host would write every shard on its own
        raise ValueError(f"{', '.join(stray)} need --distributed")
    if args.distributed:
        # Explicit flags, or what the cluster (SLURM, Open MPI, ...) tells jax when they are omitted.
        jax.distributed.initialize(
            coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id
        )
    if args.plot:
        check_out_file(args.plot, "--plot")  # before the work: a bad --plot must not cost the dataset
    summary = generate(args.out, settings, progress=not args.quiet)
    if args.plot:
        summary["plot"] = str(plot_trajectories(data_lib.load(args.out).trajectories, args.plot))
    if summary["test"] == 0:  # said now, not first by `pushjax evaluate`
        print(
            f"pushjax generate: warning: the test split is empty ({summary['trajectories']} trajectories at "
            f"data.test_fraction={settings.data.test_fraction}); evaluation needs at least one",
            file=sys.stderr,
        )
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        p = summary["block_path_m"]
        print(
            f"{summary['trajectories']} trajectories ({summary['train']} train / {summary['test']} test) "
            f"in {summary['shards']} shards at {summary['out']}; {summary['control_steps']} control steps; "
            f"block paths {p['min']:.2f}-{p['max']:.2f} m (mean {p['mean']:.2f}); "
            f"{summary['shards_written']} shards written in {summary['wall_s']:.1f} s"
        )
    return 0


def _plot_data(args) -> int:
    if args.count < 1:
        raise ValueError(f"--count {args.count}: plot at least one trajectory")
    ds = data_lib.load(args.data)
    print(f"wrote {plot_trajectories(ds.trajectories, args.out, max_count=args.count)}")
    return 0


def register(sub, common) -> None:
    p = sub.add_parser("scene", parents=[common], help="write the MJCF of the pushing scene")
    p.add_argument("--preset", choices=PRESETS, default=None)
    p.add_argument("--out", metavar="FILE.xml", default=None, help="default: print to stdout")
    p.set_defaults(handler=_scene)

    p = sub.add_parser("generate", parents=[common], help="generate a pushing dataset with MJX")
    p.add_argument("--trajectories", type=int, default=None, help="default: data.trajectories (536)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--seed", type=int, default=None, help="default: data.seed (0)")
    p.add_argument("--plot", metavar="FILE.png", default=None, help="also plot the first trajectories")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--distributed",
        action="store_true",
        help="one of several processes (hosts) writing one dataset: jax.distributed.initialize",
    )
    p.add_argument("--coordinator", metavar="HOST:PORT", default=None, help="with --distributed: process 0's address")
    p.add_argument("--num-processes", type=int, default=None, help="with --distributed")
    p.add_argument("--process-id", type=int, default=None, help="with --distributed")
    p.set_defaults(handler=_generate)

    p = sub.add_parser("plot-data", parents=[common], help="plot trajectories of a dataset")
    p.add_argument("data", metavar="DIR")
    p.add_argument("--out", required=True, metavar="FILE.png")
    p.add_argument("--count", type=int, default=12)
    p.set_defaults(handler=_plot_data)
