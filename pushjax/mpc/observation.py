"""Host-side observations travel to the device as one buffer, optionally through pinned memory.

A :class:`~pushjax.models.base.History` of N rows held in NumPy is packed into one float32 vector
``(5 N + 4,)`` (:func:`pack_history`), so a step costs one transfer instead of four; the jitted
step unpacks it (:func:`unpack_history`). Where the device offers pinned host memory, the command
may be written there and the packed history read from there (:func:`pinned_host_shardings`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import SingleDeviceSharding

from pushjax.models.base import History


def pinned_host_shardings():
    """(device, pinned host) shardings of the first local device, or None where it has no pinned
    host memory."""
    dev = jax.local_devices()[0]
    if "pinned_host" not in {m.kind for m in dev.addressable_memories()}:
        return None
    return SingleDeviceSharding(dev), SingleDeviceSharding(dev, memory_kind="pinned_host")


def pack_history(history: History) -> np.ndarray:
    """A host-side History of N rows as one float32 vector ``(5 N + 4,)``: rows, controls, car, length."""
    return np.concatenate(
        [
            np.asarray(history.block_rel, np.float32).ravel(),
            np.asarray(history.control, np.float32).ravel(),
            np.asarray(history.car, np.float32).ravel(),
            np.asarray(history.length, np.float32).reshape(1),
        ]
    )


def unpack_history(packed) -> History:
    """Inverse of :func:`pack_history` (traceable: N follows from the static size)."""
    n = (packed.shape[0] - 4) // 5
    return History(
        block_rel=packed[: 3 * n].reshape(n, 3),
        control=packed[3 * n : 5 * n].reshape(n, 2),
        car=packed[5 * n : 5 * n + 3],
        length=packed[-1].astype(jnp.int32),
    )
