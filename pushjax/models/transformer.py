"""Causal Transformer pushing model (the thesis' future work): attention over the pose history.

Token ``t`` = encoded relative pose ``p_t`` + encoded control ``u_t``. Pre-LayerNorm blocks of causal
self-attention; chained heads (x, then y, then theta) read the last layer's output at token ``t`` and
predict the normalised change ``p_{t+1} - p_t``. ``params = {"norm": dataset statistics, "net": Flax
parameters}``. Two attention schemes (``TransformerConfig.attention``):

* ``"cached"`` (default): **sliding-window attention with relative positions**. In every layer,
  token ``t`` attends to tokens ``t - w + 1 .. t`` (``w = config.band``) with a learned bias per head
  and distance ``t - s``; there is no absolute position. A token's activations therefore never
  change once computed, so ``step`` keeps a cache of the keys and values of the last ``w - 1``
  tokens of every layer and computes only the new token: ``O(layers * w)`` per step. ``init`` runs
  the whole history through the network in one parallel pass and keeps the caches. The prediction
  at row ``t`` sees ``layers * (w - 1) + 1`` rows (the receptive field); the automatic ``w`` makes
  that the ``history`` rows read by ``init`` and trained on. ``init`` + ``H`` steps equals the
  teacher-forced pass over the history plus the ``H`` new rows, exactly.
* ``"recompute"``: the first version (checkpoint version 1): a learned absolute position embedding
  counted from the first valid row of a ``history``-row window, full causal attention inside it; the
  window is recomputed every step (``O(history^2)`` per step), and the carry is the window itself.
  Version-1 checkpoints load with this scheme.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from pushjax.config import ConfigError, Validated, param
from pushjax.models import common
from pushjax.models.base import MAX_HISTORY, History, PushModel

_NEG = -1e30  # logit of a masked key (finite: a row with every key masked would give NaN otherwise)


@dataclasses.dataclass(frozen=True)
class TransformerConfig(Validated):
    d_model: int = param(64, lo=1, hi=4096, doc="token width")
    heads: int = param(4, lo=1, hi=64, doc="attention heads (must divide d_model)")
    layers: int = param(2, lo=1, hi=32)
    mlp: int = param(128, lo=1, hi=16384, doc="feed-forward width")
    head_features: tuple[int, ...] = param((64,), doc="hidden widths of each chained head")
    history: int = param(64, lo=1, hi=MAX_HISTORY, doc="history rows read by init (also the training window)")
    window: int = param(
        0,
        lo=0,
        hi=MAX_HISTORY,
        doc="cached: rows each layer attends to (0: the largest whose receptive field fits in history)",
    )
    attention: str = param(
        "cached",
        choices=("cached", "recompute"),
        doc="cached: sliding window, relative positions, KV cache; recompute: checkpoint v1",
    )

    def _check(self):
        if self.d_model % self.heads:
            raise ConfigError(f"TransformerConfig.d_model={self.d_model} must be a multiple of heads={self.heads}")

    @property
    def band(self) -> int:
        """Attention window of the cached scheme, rows (the current one included)."""
        return self.window if self.window > 0 else (self.history - 1) // self.layers + 1


# ----------------------------------------------------------------------------------------------------
# "cached": sliding-window attention with relative positions and a key/value cache


class CachedBlock(nn.Module):
    """Pre-LN block: banded causal self-attention with a learned relative bias, then an MLP."""

    cfg: TransformerConfig

    def setup(self):
        d = self.cfg.d_model
        self.ln1 = nn.LayerNorm()
        self.qkv = nn.Dense(3 * d)
        self.proj = nn.Dense(d)
        self.ln2 = nn.LayerNorm()
        self.mlp_in = nn.Dense(self.cfg.mlp)
        self.mlp_out = nn.Dense(d)
        self.rel_bias = self.param("rel_bias", nn.initializers.zeros, (self.cfg.heads, self.cfg.band))

    def _qkv(self, x):
        """``x (S, d) -> q, k, v (S, heads, d / heads)``."""
        h = self.cfg.heads
        qkv = self.qkv(self.ln1(x)).reshape(x.shape[:-1] + (3, h, self.cfg.d_model // h))
        return qkv[..., 0, :, :], qkv[..., 1, :, :], qkv[..., 2, :, :]

    def _attend(self, x, q, k, v, bias, mask):
        """Attention of queries ``q (Q, h, e)`` over ``k, v (K, h, e)`` with ``bias (h, Q, K)`` and
        ``mask (Q, K)``, then the residual and the MLP: ``(Q, d)``."""
        logits = jnp.einsum("qhe,khe->hqk", q, k) / math.sqrt(q.shape[-1]) + bias
        w = jax.nn.softmax(jnp.where(mask[None], logits, _NEG), axis=-1)
        att = jnp.einsum("hqk,khe->qhe", w, v).reshape(x.shape)
        x = x + self.proj(att)
        return x + self.mlp_out(nn.gelu(self.mlp_in(self.ln2(x))))

    def sequence(self, x, valid):
        """All tokens ``x (S, d)`` (``valid (S,)``: padding rows are never attended to) ->
        ``(out (S, d), k (S, h, e), v (S, h, e))``."""
        s, w = x.shape[0], self.cfg.band
        q, k, v = self._qkv(x)
        i = jnp.arange(s)
        dist = i[:, None] - i[None, :]
        mask = ((dist >= 0) & (dist < w) & valid[None, :]) | (dist == 0)  # a padding row sees itself
        bias = self.rel_bias[:, jnp.clip(dist, 0, w - 1)]
        return self._attend(x, q, k, v, bias, mask), k, v

    def step(self, x, k_cache, v_cache, ok):
        """One new token ``x (d,)`` after cached ``k_cache, v_cache (w - 1, h, e)`` (``ok (w - 1,)``:
        filled slots; slot j lies ``w - 1 - j`` rows back) -> ``(out (d,), k (h, e), v (h, e))``."""
        q, k, v = self._qkv(x[None])
        keys = jnp.concatenate([k_cache, k], 0)
        vals = jnp.concatenate([v_cache, v], 0)
        mask = jnp.concatenate([ok, jnp.ones((1,), bool)])[None]
        bias = self.rel_bias[:, ::-1][:, None, :]
        return self._attend(x[None], q, keys, vals, bias, mask)[0], k[0], v[0]


class CachedNet(nn.Module):
    """``sequence(pose_n (S, 3), ctrl_n (S, 2), start) -> (delta_n (S, 3), k, v (layers, S, h, e))``
    (rows before ``start`` are padding) and ``step`` (one token against the caches)."""

    cfg: TransformerConfig

    def setup(self):
        d = self.cfg.d_model
        self.pose_enc = common.MLP((d, d), activate_last=False)
        self.ctrl_enc = common.MLP((d, d), activate_last=False)
        self.blocks = [CachedBlock(self.cfg) for _ in range(self.cfg.layers)]
        self.ln_out = nn.LayerNorm()
        self.heads = common.ChainedHeads(self.cfg.head_features)

    def __call__(self, pose_n, ctrl_n, start):
        return self.sequence(pose_n, ctrl_n, start)

    def sequence(self, pose_n, ctrl_n, start):
        x = self.pose_enc(pose_n) + self.ctrl_enc(ctrl_n)
        valid = jnp.arange(x.shape[0]) >= start
        ks, vs = [], []
        for block in self.blocks:
            x, k, v = block.sequence(x, valid)
            ks.append(k)
            vs.append(v)
        return self.heads(self.ln_out(x)), jnp.stack(ks), jnp.stack(vs)

    def step(self, pose_n, ctrl_n, k_cache, v_cache, ok):
        """``pose_n (3,)``, ``ctrl_n (2,)``, caches ``(layers, w - 1, h, e)`` -> ``(delta_n (3,), k, v
        (layers, h, e))`` (the new token's keys and values)."""
        x = self.pose_enc(pose_n) + self.ctrl_enc(ctrl_n)
        ks, vs = [], []
        for i, block in enumerate(self.blocks):
            x, k, v = block.step(x, k_cache[i], v_cache[i], ok)
            ks.append(k)
            vs.append(v)
        return self.heads(self.ln_out(x)), jnp.stack(ks), jnp.stack(vs)


class CachedCarry(struct.PyTreeNode):
    k: jax.Array  # (layers, w - 1, heads, d / heads) keys of the last w - 1 tokens, oldest first
    v: jax.Array  # same shape: their values
    filled: jax.Array  # () int, cache slots holding real tokens (the last ``filled`` ones)
    block_rel: jax.Array  # (3,) current block pose in the car frame
    car: jax.Array  # (3,)


# ----------------------------------------------------------------------------------------------------
# "recompute": the version-1 network (absolute positions in a recomputed window)


class Block(nn.Module):
    cfg: TransformerConfig

    @nn.compact
    def __call__(self, x, mask):
        y = nn.LayerNorm(name="ln1")(x)
        y = nn.MultiHeadDotProductAttention(num_heads=self.cfg.heads, qkv_features=self.cfg.d_model, name="attn")(
            y, y, mask=mask
        )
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
        x = (
            common.MLP((d, d), activate_last=False, name="pose_enc")(pose_n)
            + common.MLP((d, d), activate_last=False, name="ctrl_enc")(ctrl_n)
            + nn.Embed(self.cfg.history, d, name="pos")(pos)
        )
        valid = idx >= start
        mask = (idx[:, None] >= idx[None, :]) & valid[None, :] & valid[:, None]
        mask = mask | (idx[:, None] == idx[None, :])  # padding rows attend to themselves: no empty softmax
        for i in range(self.cfg.layers):
            x = Block(self.cfg, name=f"block{i}")(x, mask[None])
        x = nn.LayerNorm(name="ln_out")(x)
        return common.ChainedHeads(self.cfg.head_features, name="heads")(x)


class TransformerCarry(struct.PyTreeNode):
    block_rel: jax.Array  # (N, 3) window of relative poses, last row = now
    control: jax.Array  # (N, 2) controls after each row (last row: filled by step)
    length: jax.Array  # () int, valid rows
    car: jax.Array  # (3,)


# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TransformerModel(PushModel):
    config: TransformerConfig = TransformerConfig()
    name: str = "transformer"

    def __post_init__(self):
        object.__setattr__(self, "history_size", self.config.history)

    @property
    def cached(self) -> bool:
        return self.config.attention == "cached"

    @property
    def net(self):
        return CachedNet(self.config) if self.cached else TransformerNet(self.config)

    def init_params(self, key, stats=None):
        n = self.config.history
        net = jax.jit(lambda k: self.net.init(k, jnp.zeros((n, 3)), jnp.zeros((n, 2)), 0))(key)[
            "params"
        ]  # as the LSTM's
        return {"norm": stats if stats is not None else common.identity_stats(), "net": net}

    def _apply(self, params, block_rel, control, start, method=None):
        s = params["norm"]
        return self.net.apply(
            {"params": params["net"]},
            common.norm_pose(s, block_rel),
            common.norm_ctrl(s, control),
            start,
            method=method,
        )

    def _window(self, history: History):
        """The last ``history`` rows of ``history``, zeros in front of its valid rows: (rel (N, 3),
        ctl (N, 2), length)."""
        n, m = self.config.history, history.block_rel.shape[0]
        length = jnp.minimum(history.length, n).astype(jnp.int32)
        if m >= n:
            rel = jnp.asarray(history.block_rel[m - n :], jnp.float32)
            ctl = jnp.asarray(history.control[m - n :], jnp.float32)
        else:
            rel = jnp.zeros((n, 3), jnp.float32).at[n - m :].set(history.block_rel)
            ctl = jnp.zeros((n, 2), jnp.float32).at[n - m :].set(history.control)
        # Padding rows are zeroed: masked attention gives them weight 0, but 0 x NaN is still NaN.
        valid = (jnp.arange(n) >= n - length)[:, None]
        return jnp.where(valid, rel, 0.0), jnp.where(valid, ctl, 0.0), length

    def init(self, params, history: History):
        rel, ctl, length = self._window(history)
        car = jnp.asarray(history.car, jnp.float32)
        if not self.cached:
            return TransformerCarry(block_rel=rel, control=ctl, length=length, car=car)
        cfg, n = self.config, self.config.history
        c = cfg.band - 1
        shape = (cfg.layers, c, cfg.heads, cfg.d_model // cfg.heads)
        k = v = jnp.zeros(shape, jnp.float32)
        if n > 1 and c > 0:
            # Tokens 0 .. n-2 are the past rows with their controls; row n-1 is now (its control: step).
            _, ks, vs = self._apply(params, rel[:-1], ctl[:-1], n - length, method=CachedNet.sequence)
            take = min(c, n - 1)
            k = k.at[:, c - take :].set(ks[:, n - 1 - take :])
            v = v.at[:, c - take :].set(vs[:, n - 1 - take :])
        filled = jnp.clip(length - 1, 0, c).astype(jnp.int32)
        return CachedCarry(k=k, v=v, filled=filled, block_rel=rel[-1], car=car)

    def step(self, params, carry, car_pose, control):
        car = self.move_car(jnp.asarray(car_pose, jnp.float32), control)
        if not self.cached:
            return self._step_recompute(params, carry, car, control)
        c = self.config.band - 1
        s = params["norm"]
        ok = jnp.arange(c) >= c - carry.filled
        delta_n, k, v = self.net.apply(
            {"params": params["net"]},
            common.norm_pose(s, carry.block_rel),
            common.norm_ctrl(s, control),
            carry.k,
            carry.v,
            ok,
            method=CachedNet.step,
        )
        rel = common.apply_delta(carry.block_rel, common.denorm_delta(s, delta_n))
        if c > 0:
            kc = jnp.concatenate([carry.k[:, 1:], k[:, None]], 1)
            vc = jnp.concatenate([carry.v[:, 1:], v[:, None]], 1)
        else:
            kc, vc = carry.k, carry.v
        return CachedCarry(k=kc, v=vc, filled=jnp.minimum(carry.filled + 1, c), block_rel=rel, car=car), rel

    def _step_recompute(self, params, carry: TransformerCarry, car, control):
        n = self.config.history
        ctl = carry.control.at[-1].set(control)
        delta_n = self._apply(params, carry.block_rel, ctl, n - carry.length)[-1]
        rel = common.apply_delta(carry.block_rel[-1], common.denorm_delta(params["norm"], delta_n))
        window = jnp.concatenate([carry.block_rel[1:], rel[None]], 0)
        ctl = jnp.concatenate([ctl[1:], jnp.zeros((1, 2), ctl.dtype)], 0)
        return TransformerCarry(block_rel=window, control=ctl, length=jnp.minimum(carry.length + 1, n), car=car), rel

    def sequence_deltas(self, params, block_rel, control):
        """Teacher forcing: normalised deltas ``(W, 3)`` for a window ``block_rel (W, 3)``, ``control (W, 2)``
        starting from no context; row t attends to rows 0..t (cached: the last ``band`` of them per
        layer; any ``W``. recompute: ``W <= history``)."""
        if self.cached:
            return self._apply(params, block_rel, control, 0, method=CachedNet.sequence)[0]
        return self._apply(params, block_rel, control, 0)
