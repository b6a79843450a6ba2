"""Pieces shared by the learned models: dataset statistics, pose deltas, losses and small MLPs.

All learned models predict the *change* of the block pose relative to the car over one control
period, ``delta = (x' - x, y' - y, wrap(theta' - theta))`` (m, m, rad), normalised by dataset
statistics that travel inside ``params["norm"]`` (so a checkpoint carries its own scaling).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from pushjax import se2

_MIN_STD = 1e-6  # a constant column (e.g. zero steer everywhere) must not divide by zero


def pose_delta(a, b):
    """``b - a`` of relative poses ``(..., 3)``, the angle wrapped to [-pi, pi)."""
    d = jnp.asarray(b) - jnp.asarray(a)
    return d.at[..., 2].set(se2.wrap_angle(d[..., 2]))


def _np_delta(a, b):
    """NumPy (float64) form of :func:`pose_delta`."""
    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    d[..., 2] = (d[..., 2] + np.pi) % (2 * np.pi) - np.pi
    return d


def apply_delta(pose, delta):
    """``pose + delta`` of relative poses ``(..., 3)``, the angle wrapped."""
    out = pose + delta
    return out.at[..., 2].set(se2.wrap_angle(out[..., 2]))


def dataset_stats(pairs: Iterable[tuple[np.ndarray, np.ndarray]]) -> dict[str, jax.Array]:
    """Means and standard deviations of poses, controls and one-step deltas.

    pairs: ``(block_rel (T+1, 3), control (T, 2))`` per trajectory (see ``pushjax.data.iter_windows``).
    Returns a dict of float32 arrays: ``pose_mean/pose_std (3,)``, ``ctrl_mean/ctrl_std (2,)``,
    ``delta_mean/delta_std (3,)`` (units of the poses: m, m, rad; controls: m/s, rad).
    """
    poses, ctrls, deltas = [], [], []
    for rel, ctl in pairs:
        rel = np.asarray(rel, np.float64)
        if len(ctl) == 0:
            continue
        poses.append(rel[:-1])
        ctrls.append(np.asarray(ctl, np.float64))
        deltas.append(_np_delta(rel[:-1], rel[1:]))
    if not poses:
        raise ValueError("dataset_stats: no trajectory with at least one control step")
    p, c, d = (np.concatenate(x) for x in (poses, ctrls, deltas))

    def ms(x):
        return (jnp.asarray(x.mean(0), jnp.float32), jnp.asarray(np.maximum(x.std(0), _MIN_STD), jnp.float32))

    (pm, ps), (cm, cs), (dm, ds) = ms(p), ms(c), ms(d)
    return {"pose_mean": pm, "pose_std": ps, "ctrl_mean": cm, "ctrl_std": cs, "delta_mean": dm, "delta_std": ds}


def identity_stats() -> dict[str, jax.Array]:
    """Statistics that leave values unchanged (for tests and untrained models)."""
    z3, o3, z2, o2 = jnp.zeros(3), jnp.ones(3), jnp.zeros(2), jnp.ones(2)
    return {"pose_mean": z3, "pose_std": o3, "ctrl_mean": z2, "ctrl_std": o2, "delta_mean": z3, "delta_std": o3}


def norm_pose(stats, pose):
    return (pose - stats["pose_mean"]) / stats["pose_std"]


def norm_ctrl(stats, control):
    return (control - stats["ctrl_mean"]) / stats["ctrl_std"]


def norm_delta(stats, delta):
    return (delta - stats["delta_mean"]) / stats["delta_std"]


def denorm_delta(stats, delta_n):
    return delta_n * stats["delta_std"] + stats["delta_mean"]


def smooth_l1(x, beta: float = 1.0):
    """Elementwise smooth L1 (Huber / beta) of residuals ``x``: 0.5 x^2 / beta below beta, else |x| - beta / 2."""
    a = jnp.abs(x)
    return jnp.where(a < beta, 0.5 * x * x / beta, a - 0.5 * beta)


class MLP(nn.Module):
    """Dense layers with ReLU between them (and after the last when ``activate_last``)."""

    features: Sequence[int]
    activate_last: bool = True

    @nn.compact
    def __call__(self, x):
        for i, f in enumerate(self.features):
            x = nn.Dense(f, name=f"dense{i}")(x)
            if self.activate_last or i < len(self.features) - 1:
                x = nn.relu(x)
        return x


class ChainedHeads(nn.Module):
    """Thesis Fig. 4.2: x from ``h``, y from ``(h, x)``, theta from ``(h, x, y)``. ``h (..., F) -> (..., 3)``."""

    features: Sequence[int]

    @nn.compact
    def __call__(self, h):
        f = tuple(self.features) + (1,)
        x = MLP(f, activate_last=False, name="head_x")(h)
        y = MLP(f, activate_last=False, name="head_y")(jnp.concatenate([h, x], -1))
        t = MLP(f, activate_last=False, name="head_theta")(jnp.concatenate([h, x, y], -1))
        return jnp.concatenate([x, y, t], -1)


def mlp_apply(p, x, activate_last: bool = True):
    """:class:`MLP` from its parameter dict ``p`` (``dense0``, ``dense1``, ...), as plain jnp."""
    n = len(p)
    for i in range(n):
        x = dense_apply(p[f"dense{i}"], x)
        if activate_last or i < n - 1:
            x = jax.nn.relu(x)
    return x


def dense_apply(p, x):
    """``x @ kernel + bias``. A product with a tiny inner (<= 4) or outer (1) size is written as
    multiply-and-sum: XLA then fuses it with its neighbours instead of launching a GEMM for it."""
    k, b = p["kernel"], p["bias"]
    if k.shape[0] <= 4:
        return sum(x[..., i : i + 1] * k[i] for i in range(k.shape[0])) + b
    if k.shape[1] == 1:
        return jnp.sum(x * k[:, 0], -1, keepdims=True) + b
    return x @ k + b


def chained_heads_apply(p, h):
    """:class:`ChainedHeads` from its parameters, with the three heads' products on ``h`` fused
    into one: ``[h, x, y] W = h W_h + x w_x + y w_y``, so one matrix product serves all heads and
    the chained inputs enter as rank-one terms. ``h (..., F) -> (..., 3)``."""
    names = ("head_x", "head_y", "head_theta")
    f = h.shape[-1]
    first = [p[k]["dense0"] for k in names]
    both = h @ jnp.concatenate([d["kernel"][:f] for d in first], -1)
    parts = jnp.split(both, 3, axis=-1)
    outs = []
    for k, d, part in zip(names, first, parts):
        z = part + d["bias"]
        for j, prev in enumerate(outs):  # the chained inputs: x for y; x and y for theta
            z = z + prev * d["kernel"][f + j]
        rest = {f"dense{i - 1}": p[k][f"dense{i}"] for i in range(1, len(p[k]))}
        z = jax.nn.relu(z) if rest else z
        outs.append(mlp_apply(rest, z, activate_last=False) if rest else z)
    return jnp.concatenate(outs, -1)


def check_positive(name: str, value: int) -> None:
    if int(value) < 1:
        raise ValueError(f"{name}={value} must be >= 1")
