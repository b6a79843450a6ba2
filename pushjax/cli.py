"""The ``pushjax`` command line. Each feature module registers its own subcommands.

A feature module exposes ``register(subparsers, common)``, where ``common`` is a parent parser holding
``--config FILE.json`` and ``--set field.sub=value``; its handlers receive the parsed args and return
an exit code. Config errors and bad input print one line naming the field and exit with code 2.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

from pushjax import config as config_lib, outputs

# Modules that add subcommands, in the order they appear in --help.
COMMAND_MODULES = (
    "pushjax.sim.commands",
    "pushjax.planning.commands",
    "pushjax.models.commands",
    "pushjax.commands",
)


def load_settings(args, base=None):
    """The effective :class:`pushjax.settings.Settings` for parsed ``args``: ``base`` (default
    ``Settings()``), then the config file, then --set."""
    from pushjax.settings import Settings

    return config_lib.load(Settings, getattr(args, "config", None), getattr(args, "set", None) or (), base=base)


def _config_show(args) -> int:
    settings = load_settings(args)
    if args.doc:
        from pushjax.settings import Settings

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


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", metavar="FILE.json", help="load a config file (see `pushjax config show`)")
    common.add_argument("--set", metavar="FIELD=VALUE", action="append", default=[],
                        help="override one config field, e.g. --set scene.block_mass=0.9 (repeatable)")
    parser = argparse.ArgumentParser(prog="pushjax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    cfg = sub.add_parser("config", help="configuration")
    cfg_sub = cfg.add_subparsers(dest="config_command", required=True)
    show = cfg_sub.add_parser("show", parents=[common], help="print the effective config as JSON")
    show.add_argument("--doc", action="store_true", help="one line per field with its allowed range")
    show.set_defaults(handler=_config_show)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub, common)
    return parser


def use_compilation_cache() -> str | None:
    """Turns on JAX's persistent compilation cache for command-line runs, so a repeated ``pushjax``
    command skips its compiles (a plan or a controller step compiles for seconds on a CPU).

    An explicit ``JAX_COMPILATION_CACHE_DIR`` (the Makefile sets one) wins; ``PUSHJAX_NO_CACHE=1``
    turns it off; otherwise ``$XDG_CACHE_HOME/pushjax/jax`` (default ``~/.cache/pushjax/jax``).
    Returns the directory in use, or None.
    """
    import os
    from pathlib import Path

    if os.environ.get("PUSHJAX_NO_CACHE"):
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    import jax

    if jax.config.jax_compilation_cache_dir:  # set by the caller's own code
        return jax.config.jax_compilation_cache_dir
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "pushjax" / "jax"
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: run without the cache
        return None
    jax.config.update("jax_compilation_cache_dir", str(root))
    # A command compiles many programs of a fraction of a second each: keep those too (default: >= 1 s).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    return str(root)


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


if __name__ == "__main__":
    sys.exit(main())
