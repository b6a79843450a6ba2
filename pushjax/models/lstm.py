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

from pushjax import car as car_lib
from pushjax.config import ConfigError, Validated, param
from pushjax.models import common, lstm_kernel
from pushjax.models.base import MAX_HISTORY, History, PushModel


@dataclasses.dataclass(frozen=True)
class LSTMConfig(Validated):
    """Architecture of the LSTM model (defaults: the original work's network)."""

    pose_features: tuple[int, ...] = param((50, 50, 100), doc="pose encoder widths (input 3)")
    control_features: tuple[int, ...] = param((50, 50, 100), doc="control encoder widths (input 2)")
    hidden: int = param(200, lo=1, hi=4096, doc="LSTM units")
    head_features: tuple[int, ...] = param((64,), doc="hidden widths of each chained head")
    history: int = param(100, lo=1, hi=MAX_HISTORY, doc="history rows read (thesis: 500); also the training window")

    def _check(self):
        for name in ("pose_features", "control_features", "head_features"):
            if any(f < 1 for f in getattr(self, name)):
                raise ConfigError(f"LSTMConfig.{name}={getattr(self, name)} must hold positive widths")
        for name in ("pose_features", "control_features"):  # the encoders' last width feeds the cell
            if not getattr(self, name):
                raise ConfigError(f"LSTMConfig.{name} must hold at least one layer width")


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
    """One step: ``(state, pose_n (..., 3), control_n (..., 2)) -> (state, delta_n (..., 3))``.

    The reference form of the network (training uses it); :class:`LSTMModel` rolls out the same
    equations with hoisted and fused matrix products (:func:`_fast_cell`), tested equal to this.
    """

    cfg: LSTMConfig

    def setup(self):
        self.pose_enc = common.MLP(self.cfg.pose_features)
        self.ctrl_enc = common.MLP(self.cfg.control_features)
        self.cell = LSTMCell(self.cfg.hidden)
        self.heads = common.ChainedHeads(self.cfg.head_features)

    def __call__(self, state, pose_n, ctrl_n):
        x = jnp.concatenate([self.pose_enc(pose_n), self.ctrl_enc(ctrl_n)], -1)
        state = self.cell(state, x)
        return state, self.heads(state[1])


def _gates(z, c):
    """LSTM state update from the gate pre-activations ``z (..., 4 H)`` (order i, f, g, o)."""
    i, f, g, o = jnp.split(z, 4, axis=-1)
    c = jax.nn.sigmoid(f + 1.0) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
    return c, jax.nn.sigmoid(o) * jnp.tanh(c)


def _unroll(steps: int) -> int:
    """Loop unrolling for ``steps`` sequential cells. On accelerators every loop iteration costs a
    host round trip, so short loops unroll fully and long ones in blocks of 16 (bounded compile
    time); on the CPU an iteration is cheap and unrolling only lengthens compiles."""
    if jax.default_backend() == "cpu":
        return 1
    return max(1, steps) if steps <= 128 else 16


class _FastWeights(struct.PyTreeNode):
    """The LSTM's parameters rearranged for rollouts: the gate matrix split by input rows."""

    norm: dict
    pose_enc: dict
    ctrl_enc: dict
    heads: dict
    w_pose: jax.Array  # (P, 4 H) gate rows of the pose features
    w_ctrl: jax.Array  # (C, 4 H) gate rows of the control features
    hidden: jax.Array  # (H, 4 H) gate rows of the hidden state
    pose_hidden: jax.Array  # (P + H, 4 H) pose and hidden rows together (one product per step)
    bias: jax.Array  # (4 H,)

    @classmethod
    def of(cls, params, cfg: LSTMConfig) -> _FastWeights:
        net = params["net"]
        kernel, bias = net["cell"]["gates"]["kernel"], net["cell"]["gates"]["bias"]
        p, c = cfg.pose_features[-1], cfg.control_features[-1]
        return cls(
            norm=params["norm"],
            pose_enc=net["pose_enc"],
            ctrl_enc=net["ctrl_enc"],
            heads=net["heads"],
            w_pose=kernel[:p],
            w_ctrl=kernel[p : p + c],
            hidden=kernel[p + c :],
            pose_hidden=jnp.concatenate([kernel[:p], kernel[p + c :]], 0),
            bias=bias,
        )

    def control_gates(self, control):
        """``ctrl_features(control) @ W_ctrl + b``: (..., 2) -> (..., 4 H)."""
        return common.mlp_apply(self.ctrl_enc, common.norm_ctrl(self.norm, control)) @ self.w_ctrl + self.bias

    def input_gates(self, pose, control):
        """Gate pre-activations of true inputs, without the hidden-state part: (..., 4 H)."""
        return common.mlp_apply(self.pose_enc, common.norm_pose(self.norm, pose)) @ self.w_pose + self.control_gates(
            control
        )


class LSTMCarry(struct.PyTreeNode):
    c: jax.Array  # (hidden,)
    h: jax.Array  # (hidden,)
    block_rel: jax.Array  # (3,) current block pose in the car frame
    car: jax.Array  # (3,)


@dataclasses.dataclass(frozen=True)
class LSTMModel(PushModel):
    config: LSTMConfig = LSTMConfig()
    name: str = "lstm"
    streams = True  # one cell per control period in place of the whole window (see ``advance``)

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
        # One jitted program: eager flax init dispatches (and compiles) every initialiser op apart.
        net = jax.jit(lambda k: self.net.init(k, self.zero_state(), jnp.zeros(3), jnp.zeros(2)))(key)["params"]
        return {"norm": stats if stats is not None else common.identity_stats(), "net": net}

    def _cell(self, params, state, pose, control):
        s = params["norm"]
        return self.net.apply({"params": params["net"]}, state, common.norm_pose(s, pose), common.norm_ctrl(s, control))

    def init(self, params, history: History) -> LSTMCarry:
        """Encodes the valid history rows before the current one. The encoders and the input half
        of the gate product see true poses and controls, so they run on all rows at once; only
        ``h @ W_h`` is sequential (unrolled: each loop iteration costs a host round trip on a GPU).
        A longer history is cut to the last ``config.history`` rows, the window the model was trained on."""
        rel, ctl = history.block_rel[-self.config.history :], history.control[-self.config.history :]
        n = rel.shape[0]
        valid = jnp.arange(n - 1) >= n - jnp.minimum(history.length, n)
        w = _FastWeights.of(params, self.config)
        pre = w.input_gates(rel[:-1], ctl[:-1])

        def body(state, row):
            z, ok = row
            new = _gates(z + state[1] @ w.hidden, state[0])
            return jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, state), None

        (c, h), _ = jax.lax.scan(body, self.zero_state(), (pre, valid), unroll=_unroll(n - 1))
        return LSTMCarry(
            c=c, h=h, block_rel=jnp.asarray(history.current, jnp.float32), car=jnp.asarray(history.car, jnp.float32)
        )

    def advance(self, params, carry: LSTMCarry, history: History) -> LSTMCarry:
        """Streaming update: one cell on the row before the current one, ``(block_rel[-2],
        control[-2])``, from ``carry``'s LSTM state (the carry of the previous period), instead of the
        whole window. A history of one row restarts from the zero state, as :meth:`init` does. Equal to
        :meth:`init` while fewer rows than the window have been seen; past that the state remembers
        rows that the window has dropped."""
        w = _FastWeights.of(params, self.config)
        pre = w.input_gates(history.block_rel[-2], history.control[-2])
        c, h = _gates(pre + carry.h @ w.hidden, carry.c)
        fresh = history.length < 2
        return LSTMCarry(
            c=jnp.where(fresh, 0.0, c),
            h=jnp.where(fresh, 0.0, h),
            block_rel=jnp.asarray(history.current, jnp.float32),
            car=jnp.asarray(history.car, jnp.float32),
        )

    def fused_params(self, params, precision: str = "bf16", **launch):
        """``params`` plus the weights of the fused rollout kernel (:mod:`pushjax.models.lstm_kernel`):
        :meth:`rollout_batch` then runs the K rollouts as one kernel."""
        base = {k: v for k, v in params.items() if k != "fused"}
        return {**base, "fused": lstm_kernel.prepare(base, self.config, precision, **launch)}

    def rollout_batch(self, params, carry: LSTMCarry, car_pose, controls):
        """(cars (K, H, 3), block_rel (K, H, 3)) of ``controls (K, H, 2)``; one fused kernel when
        ``params`` holds one (:meth:`fused_params`), else the vmapped :meth:`rollout_world`."""
        if "fused" not in params:
            return super().rollout_batch(params, carry, car_pose, controls)
        cars = car_lib.rollout(car_pose, controls, self.dt, self.car_params)
        rels = lstm_kernel.rollout(
            params["fused"], carry.c, carry.h, jnp.asarray(carry.block_rel, jnp.float32), controls
        )
        return cars, rels

    def step(self, params, carry: LSTMCarry, car_pose, control):
        (c, h), delta_n = self._cell(params, (carry.c, carry.h), carry.block_rel, control)
        rel = common.apply_delta(carry.block_rel, common.denorm_delta(params["norm"], delta_n))
        car = self.move_car(jnp.asarray(car_pose, jnp.float32), control)
        return LSTMCarry(c=c, h=h, block_rel=rel, car=car), rel

    def rollout_world(self, params, carry: LSTMCarry, car_pose, controls):
        """(car (H, 3), block_rel (H, 3)), equal to scanning :meth:`step`. The car's arcs need no
        loop; the control encoder and its gate product run on all H steps at once; per step only
        the pose encoder, one fused gate product and one fused head product remain."""
        w = _FastWeights.of(params, self.config)
        cars = car_lib.rollout(car_pose, controls, self.dt, self.car_params)
        ctrl_pre = w.control_gates(controls)

        def body(state, pre):
            c, h, rel = state
            feat = common.mlp_apply(w.pose_enc, common.norm_pose(w.norm, rel))
            c, h = _gates(pre + jnp.concatenate([feat, h], -1) @ w.pose_hidden, c)
            rel = common.apply_delta(rel, common.denorm_delta(w.norm, common.chained_heads_apply(w.heads, h)))
            return (c, h, rel), rel

        start = (carry.c, carry.h, jnp.asarray(carry.block_rel, jnp.float32))
        _, rels = jax.lax.scan(body, start, ctrl_pre, unroll=_unroll(controls.shape[-2]))
        return cars, rels

    def sequence_deltas(self, params, block_rel, control):
        """Teacher forcing: normalised predicted deltas ``(W, 3)`` from true ``block_rel (W, 3)`` and
        ``control (W, 2)`` (row t's prediction has seen rows 0..t), from a zero state."""

        def body(state, row):
            return self._cell(params, state, *row)

        _, deltas = jax.lax.scan(body, self.zero_state(), (block_rel, control))
        return deltas
