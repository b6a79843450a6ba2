"""Checks of what a user hands the MPC, each raising a ValueError that says what to pass instead.

They run on the host before any device work: a malformed history, a hand-built reference, a
learned model without its params, or a state an earlier step consumed would otherwise fail deep
inside the first jitted step, or silently.
"""

from __future__ import annotations

import jax
import numpy as np

from pushjax import registry
from pushjax.models import checkpoint
from pushjax.models.base import History, PushModel
from pushjax.paths import Reference

_HISTORY_FIELDS = (("block_rel", 2, 3), ("control", 2, 2), ("car", 1, 3))  # (name, ndim, last axis)


def check_model_params(model: PushModel, params) -> None:
    """Raises ValueError at construction when a learned model gets no params or params of another
    tree or shape (they would otherwise fail deep inside the first jitted step)."""
    if model.name not in registry.LEARNED:
        return
    if params is None:
        raise ValueError(
            f"the {model.name} model needs its params (from init_params, fit, or pushjax.models.checkpoint.load)"
        )
    if isinstance(params, dict) and "fused" in params:  # a rollout kernel set up by fused_params
        params = {k: v for k, v in params.items() if k != "fused"}
    checkpoint.check_params("MPC", model, params, against="the model's config")


def check_history(history: History) -> None:
    """Raises ValueError before any device work if a concrete history is malformed: wrong shapes,
    or NaN / inf in host (NumPy) fields. Fields already on the device are checked for shape only:
    checking their values would copy them to the host at every call. Non-finite device values make
    every rollout non-finite, so the step stops the car (``info.stopped``)."""
    if not isinstance(history, History):
        raise ValueError(
            f"the observation must be a pushjax.models.base.History (History.from_arrays builds one "
            f"from arrays), got {type(history).__name__}"
        )
    for name, ndim, want in _HISTORY_FIELDS:  # runs at every call: kept lean
        value = getattr(history, name)
        if isinstance(value, jax.core.Tracer):
            return
        if isinstance(value, (list, tuple)):
            raise ValueError(
                f"observation field {name} is a {type(value).__name__}; build the history with "
                f"History.from_arrays, which takes lists"
            )
        shape = tuple(np.shape(value))
        if len(shape) != ndim or shape[-1] != want:
            raise ValueError(
                f"observation field {name} has shape {shape}; expected {'(3,)' if name == 'car' else f'(N, {want})'}"
            )
        if isinstance(value, jax.Array):
            continue
        if not (isinstance(value, np.ndarray) and value.dtype.kind == "f"):
            value = np.asarray(value, np.float64)
        if not np.isfinite(value).all():
            raise ValueError(f"observation field {name} holds NaN or inf")
    rows, controls = np.shape(history.block_rel)[0], np.shape(history.control)[0]
    if rows < 1 or controls != rows:
        raise ValueError(
            f"observation has {rows} pose rows and {controls} control rows; expected the same "
            f"number, at least one (History.from_arrays pads them)"
        )
    length = history.length
    if not isinstance(length, (jax.Array, jax.core.Tracer)):
        value = np.asarray(length)
        if value.shape != () or value.dtype.kind not in "iuf" or not np.isfinite(value) or value != np.floor(value):
            raise ValueError(f"observation length={length!r} must be a whole number of valid rows")
        n = int(value)
        if not 1 <= n <= rows:
            raise ValueError(
                f"observation length={n} must count the valid rows, 1 to {rows}: a history "
                f"without a current pose cannot be controlled"
            )


def check_not_consumed(state) -> None:
    """Raises ValueError if the buffers of ``state`` (an :class:`~pushjax.mpc.MPCState`) were donated
    to an earlier step (``donate_state``)."""
    for leaf in jax.tree_util.tree_leaves(state):
        if isinstance(leaf, jax.Array) and not isinstance(leaf, jax.core.Tracer) and leaf.is_deleted():
            raise ValueError(
                "this MPCState was consumed by an earlier mpc.step (mpc.donate_state=true reuses its "
                "buffers): pass the state that step returned, or set mpc.donate_state=false to keep "
                "every state usable"
            )


def check_reference(reference: Reference) -> None:
    """Raises ValueError if a :class:`Reference` (one built by hand, not by ``from_points``) has
    points other than ``(M >= 2, 3)``, arc lengths other than ``(M,)``, or non-finite or non-positive
    length. Its values are read from the device, so :meth:`MPC.step` checks each new Reference once."""
    shape, s_shape = tuple(np.shape(reference.points)), tuple(np.shape(reference.s))
    if len(shape) != 2 or shape[1] != 3 or shape[0] < 2:
        raise ValueError(
            f"reference points have shape {shape}; expected (M, 3) with at least two points "
            f"(Reference.from_points builds them)"
        )
    if s_shape != shape[:1] or np.shape(reference.length) != ():
        raise ValueError(
            f"reference arc lengths have shape {s_shape} and its length {np.shape(reference.length)}; "
            f"expected ({shape[0]},) and ()"
        )
    if any(isinstance(v, jax.core.Tracer) for v in (reference.points, reference.s, reference.length)):
        return
    points, s, length = (np.asarray(v, np.float64) for v in (reference.points, reference.s, reference.length))
    if not (np.isfinite(points).all() and np.isfinite(s).all() and np.isfinite(length)):
        raise ValueError("reference holds NaN or inf")
    if not length > 0 or np.any(np.diff(s) <= 0):
        raise ValueError(
            f"reference has length {float(length):g} m and arc lengths that do not increase: "
            f"it must be a path of positive length (Reference.from_points builds one)"
        )
