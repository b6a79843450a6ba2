"""Causal Transformer pushing model (the thesis' future work): attention over the pose history.

Token ``t`` = encoded relative pose ``p_t`` + encoded control ``u_t`` + a learned position embedding
(position counted from the first valid row of the window). Pre-LayerNorm blocks with causal,
padding-masked self-attention; chained heads (x, then y, then theta) read the last layer's output
at token ``t`` and predict the normalised change ``p_{t+1} - p_t``.

The carry holds the right-aligned window of the last ``history`` rows (poses and controls). ``step``
writes the control into the current row, attends over the window, predicts the next pose and shifts
it in (the oldest row drops out once the window is full). The window is recomputed every step
(``O(history^2)`` attention per step), which is what keeps the sliding window exact.
``params = {"norm": dataset statistics, "net": Flax parameters}``.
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
class TransformerConfig(Validated):
    d_model: int = param(64, lo=1, hi=4096, doc="token width")
    heads: int = param(4, lo=1, hi=64, doc="attention heads (must divide d_model)")
    layers: int = param(2, lo=1, hi=32)
    mlp: int = param(128, lo=1, hi=16384, doc="feed-forward width")
    head_features: tuple[int, ...] = param((64,), doc="hidden widths of each chained head")
    history: int = param(64, lo=1, hi=MAX_HISTORY, doc="window rows (also the training window)")

    def _check(self):
        if self.d_model % self.heads:
            raise ConfigError(f"TransformerConfig.d_model={self.d_model} must be a multiple of heads={self.heads}")


class Block(nn.Module):
    cfg: TransformerConfig

    @nn.compact
    def __call__(self, x, mask):
        y = nn.LayerNorm(name="ln1")(x)
        y = nn.MultiHeadDotProductAttention(num_heads=self.cfg.heads, qkv_features=self.cfg.d_model,
                                            name="attn")(y, y, mask=mask)
        x = x + y
        y = nn.LayerNorm(name="ln2")(x)
        y = nn.Dense(self.cfg.d_model, name="mlp_out")(nn.gelu(nn.Dense(self.cfg.mlp, name="mlp_in")(y)))
        return x + y


class TransformerNet(nn.Module):
    """``(pose_n (W, 3), ctrl_n (W, 2), first valid row ()) -> delta_n (W, 3)``; causal."""

    cfg: TransformerConfig

    @nn.compact
    def __call__(self, pose_n, ctrl_n, start):
        w = pose_n.shape[-2]
        d = self.cfg.d_model
        idx = jnp.arange(w)
        pos = jnp.clip(idx - start, 0, self.cfg.history - 1)
        x = (common.MLP((d, d), activate_last=False, name="pose_enc")(pose_n)
             + common.MLP((d, d), activate_last=False, name="ctrl_enc")(ctrl_n)
             + nn.Embed(self.cfg.history, d, name="pos")(pos))
        valid = idx >= start
        mask = (idx[:, None] >= idx[None, :]) & valid[None, :] & valid[:, None]
        mask = mask | (idx[:, None] == idx[None, :])  # padding rows attend to themselves: no empty softmax
        for i in range(self.cfg.layers):
            x = Block(self.cfg, name=f"block{i}")(x, mask[None])
        x = nn.LayerNorm(name="ln_out")(x)
        return common.ChainedHeads(self.cfg.head_features, name="heads")(x)


class TransformerCarry(struct.PyTreeNode):
    block_rel: jax.Array  # (N, 3) window of relative poses, last row = now
    control: jax.Array    # (N, 2) controls after each row (last row: filled by step)
    length: jax.Array     # () int, valid rows
    car: jax.Array        # (3,)


@dataclasses.dataclass(frozen=True)
class TransformerModel(PushModel):
    config: TransformerConfig = TransformerConfig()
    name: str = "transformer"

    def __post_init__(self):
        object.__setattr__(self, "history_size", self.config.history)

    @property
    def net(self) -> TransformerNet:
        return TransformerNet(self.config)

    def init_params(self, key, stats=None):
        n = self.config.history
        net = self.net.init(key, jnp.zeros((n, 3)), jnp.zeros((n, 2)), 0)["params"]
        return {"norm": stats if stats is not None else common.identity_stats(), "net": net}

    def _apply(self, params, block_rel, control, start):
        s = params["norm"]
        return self.net.apply({"params": params["net"]}, common.norm_pose(s, block_rel),
                              common.norm_ctrl(s, control), start)

    def init(self, params, history: History) -> TransformerCarry:
        n, m = self.config.history, history.block_rel.shape[0]
        length = jnp.minimum(history.length, n)
        if m >= n:
            rel = jnp.asarray(history.block_rel[m - n:], jnp.float32)
            ctl = jnp.asarray(history.control[m - n:], jnp.float32)
        else:
            rel = jnp.zeros((n, 3), jnp.float32).at[n - m:].set(history.block_rel)
            ctl = jnp.zeros((n, 2), jnp.float32).at[n - m:].set(history.control)
        return TransformerCarry(block_rel=rel, control=ctl, length=length.astype(jnp.int32),
                                car=jnp.asarray(history.car, jnp.float32))

    def step(self, params, carry: TransformerCarry, car_pose, control):
        n = self.config.history
        ctl = carry.control.at[-1].set(control)
        delta_n = self._apply(params, carry.block_rel, ctl, n - carry.length)[-1]
        rel = common.apply_delta(carry.block_rel[-1], common.denorm_delta(params["norm"], delta_n))
        window = jnp.concatenate([carry.block_rel[1:], rel[None]], 0)
        ctl = jnp.concatenate([ctl[1:], jnp.zeros((1, 2), ctl.dtype)], 0)
        car = self.move_car(jnp.asarray(car_pose, jnp.float32), control)
        return TransformerCarry(block_rel=window, control=ctl, length=jnp.minimum(carry.length + 1, n),
                                car=car), rel

    def sequence_deltas(self, params, block_rel, control):
        """Teacher forcing: normalised deltas ``(W, 3)`` for a full window ``block_rel (W, 3)``,
        ``control (W, 2)`` (``W <= history``); row t attends to rows 0..t."""
        return self._apply(params, block_rel, control, 0)
