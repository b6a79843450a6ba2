"""Pushing dynamics models behind one interface (see :mod:`pushjax.models.base`)."""

from pushjax.models.base import MAX_HISTORY, History, MarkovCarry, PushModel, block_world
from pushjax.models.stable import StableModel

__all__ = ["MAX_HISTORY", "History", "MarkovCarry", "PushModel", "StableModel", "block_world"]
