"""What the command modules share: the effective settings of parsed args, the compilation cache."""

from __future__ import annotations

import os
from pathlib import Path

import jax

from pushjax import config as config_lib
from pushjax.settings import Settings


def load_settings(args, base=None):
    """The effective :class:`pushjax.settings.Settings` for parsed ``args``: ``base`` (default
    ``Settings()``), then the config file, then --set."""
    return config_lib.load(Settings, getattr(args, "config", None), getattr(args, "set", None) or (), base=base)


def use_compilation_cache() -> str | None:
    """Turns on JAX's persistent compilation cache for command-line runs, so a repeated ``pushjax``
    command skips its compiles (a plan or a controller step compiles for seconds on a CPU).

    An explicit ``JAX_COMPILATION_CACHE_DIR`` (the Makefile sets one) wins; ``PUSHJAX_NO_CACHE=1``
    turns it off; otherwise ``$XDG_CACHE_HOME/pushjax/jax`` (default ``~/.cache/pushjax/jax``).
    Returns the directory in use, or None.
    """
    if os.environ.get("PUSHJAX_NO_CACHE"):
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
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
