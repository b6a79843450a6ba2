"""The controller's view of the world through a motion-capture system: late, framed, and lossy.

A real car's controller sees poses that a motion-capture system measured some time ago
(``delay``), at its own frame rate (``rate``, the pose held between frames), with frames lost now and
then (``drop_probability``, each frame on its own), plus the closed loop's Gaussian pose noise. Here
every physics step's true poses go into a trail; frame ``k`` is captured at physics step
``round(k * frame_steps)`` and arrives ``delay`` physics steps later, so everything is exact to the
physics step. At each control period the controller gets the newest frame that has arrived and was
not dropped, or keeps the frame it had::

    m = start(poses0, trail_length, delay_steps, frame_steps, drop, key)   # poses (car, block) (6,)
    m, fresh = advance(m, poses, now, lookback)                            # poses (S, 6) of S steps

The parameters are arrays, so batched runs give each loop its own without recompiling; the trail's
length (and so the longest delay and the slowest frame rate) is static.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from pushjax.config import ConfigError, Validated, param


@dataclasses.dataclass(frozen=True)
class MocapConfig(Validated):
    """The motion-capture system the controller sees through (the defaults: a perfect, instant one)."""

    delay: float = param(0.0, lo=0.0, hi=1.0, doc="s from a pose's capture to the controller, whole physics steps")
    rate: float | None = param(
        None, lo=0.0, lo_open=True, hi=10000.0, doc="frames per s, the pose held between frames; None: every period"
    )
    drop_probability: float = param(0.0, lo=0.0, hi=1.0, hi_open=True, doc="chance that a frame is lost")
    max_delay: float = param(0.1, lo=0.0, hi=1.0, doc="s, the longest delay a batched run may give a loop")
    min_rate: float = param(10.0, lo=0.1, hi=10000.0, doc="Hz, the slowest frame rate a batched run may give a loop")

    @property
    def ideal(self) -> bool:
        """Every control period sees the true pose of that moment."""
        return self.delay == 0 and self.rate is None and self.drop_probability == 0

    def _check(self):
        if self.delay > self.max_delay:
            raise ConfigError(f"delay={self.delay} s exceeds max_delay={self.max_delay} s")
        if self.rate is not None and self.rate < self.min_rate:
            raise ConfigError(f"rate={self.rate} Hz is below min_rate={self.min_rate} Hz")

    def trail_length(self, timestep: float, substeps: int) -> int:
        """Physics steps of poses to keep: the longest delay, the longest frame gap and one period."""
        return int(math.ceil(self.max_delay / timestep) + math.ceil(1.0 / (self.min_rate * timestep)) + substeps + 1)


class Mocap(struct.PyTreeNode):
    """A loop's motion-capture state. Poses are ``(car x, y, theta, block x, y, theta)`` in the world."""

    trail: jax.Array  # (W, 6) true poses after each of the last W physics steps, newest last
    held: jax.Array  # (6,) the poses of the frame the controller has now (noise-free)
    frame: jax.Array  # () int32, that frame's index (0: the one captured at the start)
    delay: jax.Array  # () int32, physics steps from capture to arrival
    frame_steps: jax.Array  # () float32, physics steps between frames
    drop: jax.Array  # () float32, chance that a frame is lost
    key: jax.Array  # PRNG key of the losses


def start(poses, trail_length: int, delay, frame_steps, drop, key) -> Mocap:
    """The state at the start (physics step 0): the trail filled with ``poses (6,)``, which the
    controller has as frame 0."""
    poses = jnp.asarray(poses, jnp.float32)
    return Mocap(
        trail=jnp.tile(poses[None], (trail_length, 1)),
        held=poses,
        frame=jnp.zeros((), jnp.int32),
        delay=jnp.asarray(delay, jnp.int32),
        frame_steps=jnp.asarray(frame_steps, jnp.float32),
        drop=jnp.asarray(drop, jnp.float32),
        key=key,
    )


def capture_step(frame, frame_steps):
    """The physics step at which frame ``frame`` is captured."""
    return jnp.round(frame.astype(jnp.float32) * frame_steps).astype(jnp.int32)


def dropped(m: Mocap, frame):
    """Whether frame ``frame`` (int array) is lost: a draw of its own per frame and loop."""
    u = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(m.key, k)))(frame.reshape(-1)).reshape(frame.shape)
    return u < m.drop


def advance(m: Mocap, poses, now, lookback: int):
    """``(state, fresh)`` after the physics steps whose poses are ``poses (S, 6)``, ``now`` (int)
    being the physics step count after the last of them. The controller gets the newest frame that
    has arrived by ``now``, is newer than its own and was not lost (``fresh``), else keeps its own.
    ``lookback`` (static) bounds how many frames may arrive in one period."""
    trail = jnp.concatenate([m.trail[poses.shape[0] :], poses.astype(m.trail.dtype)])
    arrived = now - m.delay  # frames captured at or before this physics step have arrived
    # The newest k with round(k * f) <= arrived: k < (arrived + 0.5) / f.
    newest = jnp.ceil((arrived.astype(jnp.float32) + 0.5) / m.frame_steps).astype(jnp.int32) - 1
    candidates = newest - jnp.arange(lookback, dtype=jnp.int32)  # newest first
    ok = (candidates > m.frame) & (arrived >= 0) & ~dropped(m, jnp.maximum(candidates, 0))
    pick = candidates[jnp.argmax(ok)]
    fresh = jnp.any(ok)
    age = now - capture_step(pick, m.frame_steps)  # physics steps since that frame's capture
    w = trail.shape[0]
    pose = trail[jnp.clip(w - 1 - age, 0, w - 1)]
    return m.replace(trail=trail, held=jnp.where(fresh, pose, m.held), frame=jnp.where(fresh, pick, m.frame)), fresh
