"""LSTM pushing model (thesis section 4.2.2): relative-pose history + current control -> next pose.

At each row ``t`` the network reads the encoded relative pose ``p_t`` (3 -> 50 -> 50 -> 100) and the
encoded control ``u_t`` (2 -> 50 -> 50 -> 100), updates an LSTM (200 units), and chained heads
predict the normalised change of the relative pose: x from ``h``, y from ``(h, x)``, theta from
``(h, x, y)``. ``p_{t+1} = p_t + delta`` (angle wrapped).

``params = {"norm": dataset statistics (see :func:`pushjax.models.common.dataset_stats`),
"net": the Flax parameters}``.

``init`` runs the LSTM over the valid history rows before the current one (padding rows keep the
state unchanged, so a short history equals a fresh start); the carry then holds the LSTM state, the
current relative pose and the car. ``step`` feeds ``(current pose, control)`` and predicts the next
pose, so ``init`` + ``H`` steps is exactly the teacher-forced sequence of training when the rollout
is fed the true poses.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from pushjax.config import ConfigError, Validated, param
from pushjax.models import common
from pushjax.models.base import MAX_HISTORY, History, PushModel


@dataclasses.dataclass(frozen=True)
class LSTMConfig(Validated):
    """Architecture of the LSTM model (defaults: the original network, REFERENCE section 3)."""

    pose_features: tuple[int, ...] = param((50, 50, 100), doc="pose encoder widths (input 3)")
    control_features: tuple[int, ...] = param((50, 50, 100), doc="control encoder widths (input 2)")
    hidden: int = param(200, lo=1, hi=4096, doc="LSTM units")
    head_features: tuple[int, ...] = param((64,), doc="hidden widths of each chained head")
    history: int = param(100, lo=1, hi=MAX_HISTORY, doc="history rows read (thesis: 500); also the training window")

    def _check(self):
        for name in ("pose_features", "control_features", "head_features"):
            if any(f < 1 for f in getattr(self, name)):
                raise ConfigError(f"LSTMConfig.{name}={getattr(self, name)} must hold positive widths")


class LSTMCell(nn.Module):
    """Standard LSTM cell with one fused gate matrix: ``z = [x, h] W + b``, gates (i, f, g, o).

    The forget gate gets a constant +1 (the usual initialisation trick, kept at inference too).
    state = (c (..., H), h (..., H)).
    """

    hidden: int

    @nn.compact
    def __call__(self, state, x):
        c, h = state
        z = nn.Dense(4 * self.hidden, name="gates")(jnp.concatenate([x, h], -1))
        i, f, g, o = jnp.split(z, 4, axis=-1)
        c = jax.nn.sigmoid(f + 1.0) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return (c, h)


class LSTMNet(nn.Module):
    """One step: ``(state, pose_n (..., 3), control_n (..., 2)) -> (state, delta_n (..., 3))``."""

    cfg: LSTMConfig

    @nn.compact
    def __call__(self, state, pose_n, ctrl_n):
        x = jnp.concatenate([common.MLP(self.cfg.pose_features, name="pose_enc")(pose_n),
                             common.MLP(self.cfg.control_features, name="ctrl_enc")(ctrl_n)], -1)
        state = LSTMCell(self.cfg.hidden, name="cell")(state, x)
        return state, common.ChainedHeads(self.cfg.head_features, name="heads")(state[1])


class LSTMCarry(struct.PyTreeNode):
    c: jax.Array          # (hidden,)
    h: jax.Array          # (hidden,)
    block_rel: jax.Array  # (3,) current block pose in the car frame
    car: jax.Array        # (3,)


@dataclasses.dataclass(frozen=True)
class LSTMModel(PushModel):
    config: LSTMConfig = LSTMConfig()
    name: str = "lstm"

    def __post_init__(self):
        object.__setattr__(self, "history_size", self.config.history)

    @property
    def net(self) -> LSTMNet:
        return LSTMNet(self.config)

    def zero_state(self):
        z = jnp.zeros((self.config.hidden,), jnp.float32)
        return (z, z)

    def init_params(self, key, stats=None):
        """Fresh parameters; ``stats`` from :func:`common.dataset_stats` (identity if None)."""
        net = self.net.init(key, self.zero_state(), jnp.zeros(3), jnp.zeros(2))["params"]
        return {"norm": stats if stats is not None else common.identity_stats(), "net": net}

    def _cell(self, params, state, pose, control):
        s = params["norm"]
        return self.net.apply({"params": params["net"]}, state, common.norm_pose(s, pose), common.norm_ctrl(s, control))

    def init(self, params, history: History) -> LSTMCarry:
        n = history.block_rel.shape[0]
        valid = jnp.arange(n - 1) >= n - history.length

        def body(state, row):
            pose, control, ok = row
            new, _ = self._cell(params, state, pose, control)
            return jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, state), None

        (c, h), _ = jax.lax.scan(body, self.zero_state(), (history.block_rel[:-1], history.control[:-1], valid))
        return LSTMCarry(c=c, h=h, block_rel=history.current, car=jnp.asarray(history.car, jnp.float32))

    def step(self, params, carry: LSTMCarry, car_pose, control):
        (c, h), delta_n = self._cell(params, (carry.c, carry.h), carry.block_rel, control)
        rel = common.apply_delta(carry.block_rel, common.denorm_delta(params["norm"], delta_n))
        car = self.move_car(jnp.asarray(car_pose, jnp.float32), control)
        return LSTMCarry(c=c, h=h, block_rel=rel, car=car), rel

    def sequence_deltas(self, params, block_rel, control):
        """Teacher forcing: normalised predicted deltas ``(W, 3)`` from true ``block_rel (W, 3)`` and
        ``control (W, 2)`` (row t's prediction has seen rows 0..t), from a zero state."""

        def body(state, row):
            return self._cell(params, state, *row)

        _, deltas = jax.lax.scan(body, self.zero_state(), (block_rel, control))
        return deltas
