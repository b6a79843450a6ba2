"""Pushing dynamics models behind one interface (see :mod:`pushjax.models.base`)."""

from pushjax.models.base import MAX_HISTORY, History, MarkovCarry, PushModel, block_world
from pushjax.models.stable import StableModel

__all__ = ["MAX_HISTORY", "History", "MarkovCarry", "PushModel", "StableModel", "block_world"]

from pushjax.models import checkpoint
from pushjax.models.baselines import ConstantVelocityModel
from pushjax.models.factory import NAMES, ModelConfig, build
from pushjax.models.gp import GPConfig, GPModel
from pushjax.models.lstm import LSTMConfig, LSTMModel
from pushjax.models.transformer import TransformerConfig, TransformerModel

__all__ += [
    "ConstantVelocityModel",
    "GPConfig",
    "GPModel",
    "LSTMConfig",
    "LSTMModel",
    "ModelConfig",
    "NAMES",
    "TransformerConfig",
    "TransformerModel",
    "build",
    "checkpoint",
]
