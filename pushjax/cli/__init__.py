"""The ``pushjax`` command line. Each feature module registers its own subcommands.

One module of this package per command group: :mod:`~pushjax.cli.config` (``config show``),
:mod:`~pushjax.cli.sim` (``scene``, ``generate``, ``plot-data``), :mod:`~pushjax.cli.planning`
(``stable``, ``primitives``, ``plan``), :mod:`~pushjax.cli.models` (``train``, ``evaluate``) and
:mod:`~pushjax.cli.run` (``run``, ``demo``); :mod:`~pushjax.cli.common` holds what they share. The
CLI is the top layer: no library module imports it.

A command module exposes ``register(subparsers, common)``, where ``common`` is a parent parser holding
``--config FILE.json`` and ``--set field.sub=value``; its handlers receive the parsed args and return
an exit code. Config errors and bad input print one line naming the field and exit with code 2.
"""

from __future__ import annotations

import argparse
import sys

from pushjax import config as config_lib
from pushjax import outputs
from pushjax.cli import config as config_command
from pushjax.cli import models, planning, run, sim
from pushjax.cli.common import use_compilation_cache

# Modules that add subcommands, in the order they appear in --help.
COMMAND_MODULES = (config_command, sim, planning, models, run)


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", metavar="FILE.json", help="load a config file (see `pushjax config show`)")
    common.add_argument(
        "--set",
        metavar="FIELD=VALUE",
        action="append",
        default=[],
        help="override one config field, e.g. --set scene.block_mass=0.9 (repeatable)",
    )
    parser = argparse.ArgumentParser(prog="pushjax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for module in COMMAND_MODULES:
        module.register(sub, common)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    use_compilation_cache()
    try:
        return int(args.handler(args) or 0)
    except (config_lib.ConfigError, ValueError, OSError) as e:  # OSError: a path missing, refused...
        kind = "config error" if isinstance(e, config_lib.ConfigError) else "error"
        print(f"pushjax: {kind}: {e}", file=sys.stderr)
        outputs.remove_created_if_empty()
        return 2
    finally:
        outputs.forget_created()  # a later main() in this process removes only what it made
