"""Exact Gaussian-process pushing model (thesis section 5): first-order Markov.

Inputs ``x = (p_t, u_t)`` (relative pose (3,) + control (2,)), plus the last change ``p_t - p_{t-1}``
(3,) when ``velocity_input`` (the default: the block's velocity relative to the car is not a function
of the pose, and the first-order GP of the thesis cannot beat a constant-velocity guess one step
ahead), standardised with the dataset statistics; outputs the standardised change ``p_{t+1} - p_t``
(3,), one independent GP per output dimension with the kernel

    k(x, x') = sf2 * exp(-0.5 * sum_i ((x_i - x'_i) / l_i)^2) + (sn2 + jitter) * [x == x']

(ARD RBF with one length scale per input, plus white noise) on at most 3000 training points (a random
subset). Hyperparameters maximise the log marginal likelihood (optax Adam over log-parameters,
several random restarts, the best kept per output). Fitting runs in float64 (``jax.enable_x64``);
the stored ``alpha = K^-1 y`` and training inputs are float32 for fast MPC rollouts.

``params = {"norm", "x" (M, D), "alpha" (3, M), "log_ls" (3, D), "log_sf2" (3,), "log_sn2" (3,)}``, D = 5 or 8.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from pushjax.config import ConfigError, Validated, param
from pushjax.models import common
from pushjax.models.base import History, PushModel

OUT_DIM = 3
LOG_BOUNDS = (math.log(1e-5), math.log(1e5))  # scikit-learn's default hyperparameter bounds


@dataclasses.dataclass(frozen=True)
class GPConfig(Validated):
    points: int = param(2000, lo=2, hi=3000, doc="training points (random subset; thesis: < 3000)")
    fit_points: int = param(1000, lo=2, hi=3000, doc="points used to fit hyperparameters (a subset of points)")
    restarts: int = param(8, lo=1, hi=64, doc="random restarts of the likelihood fit (original: 15)")
    fit_steps: int = param(300, lo=1, hi=100000, doc="Adam steps per restart")
    lr: float = param(0.25, lo=0.0, lo_open=True, doc="Adam learning rate on log-hyperparameters")
    noise_min: float = param(1e-4, lo=1e-8, hi=1.0, doc="lower bound of the white-noise variance (standardised units)")
    jitter: float = param(1e-8, lo=0.0, hi=1.0, doc="added to the kernel diagonal besides the noise")
    velocity_input: bool = param(
        True, doc="also condition on the last change p_t - p_{t-1} (second order); false: the thesis' first-order GP"
    )

    def _check(self):
        if self.fit_points > self.points:
            raise ConfigError(f"GPConfig.fit_points={self.fit_points} must not exceed points={self.points}")


def rbf(x1, x2, log_ls, log_sf2):
    """ARD RBF kernel matrix ``(N1, N2)`` of inputs ``(N1, D)``, ``(N2, D)``; ``log_ls (D,)``."""
    a, b = x1 / jnp.exp(log_ls), x2 / jnp.exp(log_ls)
    d2 = jnp.sum(a * a, -1)[:, None] + jnp.sum(b * b, -1)[None, :] - 2.0 * a @ b.T
    return jnp.exp(log_sf2) * _gauss(d2)


def _gauss(d2):
    """``exp(-d2 / 2)``, flushed to exactly 0 below exp(-40): denormal floats slow CPUs ~100x."""
    arg = -0.5 * jnp.maximum(d2, 0.0)
    return jnp.where(arg < -40.0, 0.0, jnp.exp(jnp.maximum(arg, -40.0)))


@jax.jit  # one program per shape when called eagerly (op-by-op dispatch compiles each op)
def log_marginal_likelihood(x, y, log_ls, log_sf2, log_sn2, jitter=0.0):
    """``log p(y | x)`` of a zero-mean GP; ``x (N, D)``, ``y (N,)``. Same formula as scikit-learn."""
    n = x.shape[0]
    k = rbf(x, x, log_ls, log_sf2) + (jnp.exp(log_sn2) + jitter) * jnp.eye(n, dtype=x.dtype)
    chol = jnp.linalg.cholesky(k)
    alpha = jax.scipy.linalg.cho_solve((chol, True), y)
    return -0.5 * y @ alpha - jnp.sum(jnp.log(jnp.diag(chol))) - 0.5 * n * math.log(2 * math.pi)


@jax.jit
def lml_and_grad(x, y, h, jitter=0.0):
    """Log marginal likelihood and its analytic gradient w.r.t. ``h = {"log_ls" (D,), "log_sf2", "log_sn2"}``.

    ``dL/dtheta = 0.5 tr((alpha alpha^T - K^-1) dK/dtheta)``; one Cholesky and one inverse, O(n^3 + n^2 D).
    (Autodiff through the Cholesky is many times slower on a CPU.)
    """
    n = x.shape[0]
    ls = jnp.exp(h["log_ls"])
    a = x / ls
    d2 = jnp.sum(a * a, -1)[:, None] + jnp.sum(a * a, -1)[None, :] - 2.0 * a @ a.T
    k_rbf = jnp.exp(h["log_sf2"]) * _gauss(d2)
    sn2 = jnp.exp(h["log_sn2"])
    eye = jnp.eye(n, dtype=x.dtype)
    chol = jnp.linalg.cholesky(k_rbf + (sn2 + jitter) * eye)
    alpha = jax.scipy.linalg.cho_solve((chol, True), y)
    lml = -0.5 * y @ alpha - jnp.sum(jnp.log(jnp.diag(chol))) - 0.5 * n * math.log(2 * math.pi)
    w = jnp.outer(alpha, alpha) - jax.scipy.linalg.cho_solve((chol, True), eye)
    wk = w * k_rbf
    # sum_ij wk_ij (x_i - x_j)_d^2 / l_d^2 = sum_ij wk_ij (a_id^2 + a_jd^2 - 2 a_id a_jd)
    rows = jnp.sum(wk, 1)
    g_ls = 0.5 * (2.0 * rows @ (a * a) - 2.0 * jnp.sum(a * (wk @ a), 0))
    grad = {"log_ls": g_ls, "log_sf2": 0.5 * jnp.sum(wk), "log_sn2": 0.5 * sn2 * jnp.trace(w)}
    return lml, grad


@jax.jit
def solve_alpha(x, y, log_ls, log_sf2, log_sn2, jitter=0.0):
    """``K^-1 y`` (N,)."""
    n = x.shape[0]
    k = rbf(x, x, log_ls, log_sf2) + (jnp.exp(log_sn2) + jitter) * jnp.eye(n, dtype=x.dtype)
    return jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(k), True), y)


@jax.jit
def predict_mean(x_train, alpha, x, log_ls, log_sf2):
    """Posterior mean at ``x (M, D)``: ``k(x, X) alpha`` (M,)."""
    return rbf(x, x_train, log_ls, log_sf2) @ alpha


def fit_hyperparameters(x, y, cfg: GPConfig, key, progress: Callable[[int], None] | None = None):
    """Maximises the log marginal likelihood of each output column of ``y (N, O)`` on ``x (N, D)``.

    Returns ``(log_ls (O, D), log_sf2 (O,), log_sn2 (O,), lml (O,), curve (fit_steps,))`` where
    ``curve`` is the mean negative LML per point of the best restarts over the Adam steps.
    Runs in the dtype of ``x`` (call it under ``jax.enable_x64(True)`` with float64 inputs).
    """
    n_out, d = y.shape[1], x.shape[1]
    dtype = x.dtype
    k1, k2, k3 = jax.random.split(key, 3)
    r = cfg.restarts
    # Restart 0 starts from unit length scales, signal variance 1, noise 1e-2; others are random.
    init = {
        "log_ls": jnp.concatenate(
            [jnp.zeros((1, n_out, d)), jax.random.uniform(k1, (r - 1, n_out, d), minval=-1.5, maxval=2.0)]
        ),
        "log_sf2": jnp.concatenate(
            [jnp.zeros((1, n_out)), jax.random.uniform(k2, (r - 1, n_out), minval=-1.0, maxval=1.0)]
        ),
        "log_sn2": jnp.concatenate(
            [
                jnp.full((1, n_out), math.log(1e-2)),
                jax.random.uniform(k3, (r - 1, n_out), minval=math.log(1e-4), maxval=math.log(1e-1)),
            ]
        ),
    }
    init = jax.tree.map(lambda a: a.astype(dtype), init)
    lo_noise = math.log(max(cfg.noise_min, 1e-12))

    def clip(h):
        return {
            "log_ls": jnp.clip(h["log_ls"], *LOG_BOUNDS),
            "log_sf2": jnp.clip(h["log_sf2"], *LOG_BOUNDS),
            "log_sn2": jnp.clip(h["log_sn2"], max(lo_noise, LOG_BOUNDS[0]), LOG_BOUNDS[1]),
        }

    def nll(h, yy):
        return -log_marginal_likelihood(x, yy, h["log_ls"], h["log_sf2"], h["log_sn2"], cfg.jitter)

    def nll_and_grad(h, yy):
        lml, g = lml_and_grad(x, yy, h, cfg.jitter)
        return -lml, jax.tree.map(jnp.negative, g)

    # vmap over restarts and outputs: h leaves (R, O, ...), y columns (O, N).
    batched = jax.vmap(jax.vmap(nll_and_grad, (0, 0)), (0, None))
    # Cosine decay to 1% lets the final steps settle on the optimum instead of hovering around it.
    opt = optax.adam(optax.cosine_decay_schedule(cfg.lr, cfg.fit_steps, alpha=0.01))

    @jax.jit
    def update(h, state):
        value, grad = batched(h, y.T)
        grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        upd, state = opt.update(grad, state, h)
        return clip(optax.apply_updates(h, upd)), state, value

    h = clip(init)
    state = opt.init(h)
    values = []
    for _i in range(cfg.fit_steps):
        h, state, value = update(h, state)
        values.append(value)
        if progress is not None:
            progress(1)
    final = jax.jit(jax.vmap(jax.vmap(nll, (0, 0)), (0, None)))(h, y.T)  # (R, O)
    final = jnp.where(jnp.isfinite(final), final, jnp.inf)
    best = jnp.argmin(final, axis=0)  # (O,)
    pick = jax.tree.map(lambda a: a[best, jnp.arange(n_out)], h)
    curve = jnp.stack(values)[:, best, jnp.arange(n_out)]  # (steps, O)
    curve = np.asarray(jnp.mean(curve, axis=1)) / x.shape[0]
    lml = -final[best, jnp.arange(n_out)]
    return pick["log_ls"], pick["log_sf2"], pick["log_sn2"], lml, curve


class GPCarry(struct.PyTreeNode):
    block_rel: jax.Array  # (3,) current relative pose
    delta: jax.Array  # (3,) last change of it (p_t - p_{t-1}; zero without history)
    car: jax.Array  # (3,)


@dataclasses.dataclass(frozen=True)
class GPModel(PushModel):
    config: GPConfig = GPConfig()
    name: str = "gp"

    def __post_init__(self):
        object.__setattr__(self, "history_size", 2 if self.config.velocity_input else 1)

    def param_shapes(self, points: int) -> dict:
        """The params tree :meth:`fit` makes for ``points`` kept samples, as shapes: standardising
        stats, inputs ``x (M, D)``, one ``alpha (M,)`` and set of hyperparameters per output."""
        d = 8 if self.config.velocity_input else 5
        norm = {f"{k}_{s}": (n,) for k, n in (("pose", 3), ("ctrl", 2), ("delta", 3)) for s in ("mean", "std")}
        return {
            "norm": norm,
            "x": (points, d),
            "alpha": (3, points),
            "log_ls": (3, d),
            "log_sf2": (3,),
            "log_sn2": (3,),
        }

    def inputs(self, stats, block_rel, control, last_delta):
        """Standardised GP inputs ``(..., D)``."""
        parts = [common.norm_pose(stats, block_rel), common.norm_ctrl(stats, control)]
        if self.config.velocity_input:
            parts.append(common.norm_delta(stats, last_delta))
        return jnp.concatenate(parts, -1)

    def fit(self, block_rel, control, next_rel, stats, key, progress=None, last_delta=None):
        """Fits the GP to samples ``block_rel (N, 3)``, ``control (N, 2)`` -> ``next_rel (N, 3)``;
        ``last_delta (N, 3)`` = ``p_t - p_{t-1}`` (needed when ``velocity_input``).

        Uses a random subset of ``config.points`` samples (hyperparameters on ``config.fit_points`` of
        them). Returns ``(params, info)`` with ``info = {"lml": (3,), "curve": (fit_steps,)}``.
        """
        n = len(block_rel)
        if n < 2:
            raise ValueError(f"GP fit needs at least 2 samples, got {n}")
        k_sub, k_fit = jax.random.split(key)
        m = min(self.config.points, n)
        idx = np.asarray(jax.random.permutation(k_sub, n))[:m]
        if last_delta is None:
            if self.config.velocity_input:
                raise ValueError("GP fit with velocity_input needs last_delta (N, 3)")
            last_delta = np.zeros_like(block_rel)
        with jax.enable_x64(True):
            s64 = {k: jnp.asarray(v, jnp.float64) for k, v in stats.items()}
            x = self.inputs(
                s64,
                jnp.asarray(block_rel[idx], jnp.float64),
                jnp.asarray(control[idx], jnp.float64),
                jnp.asarray(last_delta[idx], jnp.float64),
            )
            y = common.norm_delta(
                s64,
                common.pose_delta(jnp.asarray(block_rel[idx], jnp.float64), jnp.asarray(next_rel[idx], jnp.float64)),
            )
            f = min(self.config.fit_points, m)
            log_ls, log_sf2, log_sn2, lml, curve = fit_hyperparameters(x[:f], y[:f], self.config, k_fit, progress)
            alpha = jax.jit(jax.vmap(lambda ls, sf, sn, yy: solve_alpha(x, yy, ls, sf, sn, self.config.jitter)))(
                log_ls, log_sf2, log_sn2, y.T
            )
            to32 = lambda a: jnp.asarray(np.asarray(a), jnp.float32)
            params = {
                "norm": {k: jnp.asarray(v, jnp.float32) for k, v in stats.items()},
                "x": to32(x),
                "alpha": to32(alpha),
                "log_ls": to32(log_ls),
                "log_sf2": to32(log_sf2),
                "log_sn2": to32(log_sn2),
            }
            info = {"lml": np.asarray(lml).tolist(), "curve": np.asarray(curve)}
        return params, info

    def predict_delta(self, params, block_rel, control, last_delta):
        """Predicted change of the relative pose ``(3,)`` for one ``block_rel (3,)``, ``control (2,)``,
        ``last_delta (3,)``."""
        mean = self._mean(params, self.inputs(params["norm"], block_rel, control, last_delta))
        return common.denorm_delta(params["norm"], mean)

    @staticmethod
    def _mean(params, x):
        """Standardised posterior mean (3,) at one standardised input ``x (5,)``."""
        ls = jnp.exp(params["log_ls"])  # (3, 5)
        diff = (params["x"][None, :, :] - x[None, None, :]) / ls[:, None, :]  # (3, M, 5)
        k = jnp.exp(params["log_sf2"])[:, None] * _gauss(jnp.sum(diff * diff, -1))
        return jnp.sum(k * params["alpha"], -1)

    def init(self, params, history: History) -> GPCarry:
        rows = jnp.asarray(history.block_rel, jnp.float32)  # an integer history works as for the networks
        if rows.shape[0] > 1:
            delta = jnp.where(history.length > 1, common.pose_delta(rows[-2], rows[-1]), 0.0)
        else:
            delta = jnp.zeros(3, jnp.float32)
        return GPCarry(
            block_rel=jnp.asarray(history.current, jnp.float32), delta=delta, car=jnp.asarray(history.car, jnp.float32)
        )

    def step(self, params, carry: GPCarry, car_pose, control):
        delta = self.predict_delta(params, carry.block_rel, control, carry.delta)
        rel = common.apply_delta(carry.block_rel, delta)
        car = self.move_car(jnp.asarray(car_pose, jnp.float32), control)
        return GPCarry(block_rel=rel, delta=delta, car=car), rel
