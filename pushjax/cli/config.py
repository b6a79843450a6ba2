"""Subcommand group ``config``: ``config show`` prints the effective settings."""

from __future__ import annotations

import json

from pushjax import config as config_lib
from pushjax.cli.common import load_settings
from pushjax.settings import Settings


def _config_show(args) -> int:
    settings = load_settings(args)
    if args.doc:
        effective = dict(_flatten(config_lib.to_dict(settings)))
        for name, _, allowed, doc in config_lib.describe(Settings):
            print(f"{name} = {json.dumps(effective[name])}  # {allowed}{'; ' + doc if doc else ''}")
    else:
        print(json.dumps(config_lib.to_dict(settings), indent=2))
    return 0


def _flatten(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def register(sub, common) -> None:
    cfg = sub.add_parser("config", help="configuration")
    cfg_sub = cfg.add_subparsers(dest="config_command", required=True)
    show = cfg_sub.add_parser("show", parents=[common], help="print the effective config as JSON")
    show.add_argument("--doc", action="store_true", help="one line per field with its allowed range")
    show.set_defaults(handler=_config_show)
