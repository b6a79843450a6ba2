"""Batched MJX environment of the pushing scene.

``env = PushEnv(scene, sim)`` compiles the MJCF once; ``env.reset(key, heading)`` and
``env.step(state, action)`` act on a :class:`State` pytree and vmap over a batch (use
``env.reset_batch`` / ``env.step_batch``). The action (speed m/s, steering rad) is held for one control
period of ``sim.control_dt`` s, i.e. ``control_dt / timestep`` physics steps.

The MJX model travels as a jit *argument* (``env.mjx_model``), never as a closure constant:
closing over it makes XLA fold the model into the program and compiles run for minutes.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from pushjax import car as car_lib
from pushjax import se2
from pushjax._mjx import mjx
from pushjax.config import ConfigError, Validated, param, whole_ratio
from pushjax.sim.scene import SceneConfig, block_rest_height, build_mjcf

LOST_NONE, LOST_TIMEOUT, LOST_SLIDE, LOST_BEHIND, LOST_NO_REACH = 0, 1, 2, 3, 4
LOST_REASONS = {
    LOST_NONE: "none",
    LOST_TIMEOUT: "no bumper contact for contact_timeout",
    LOST_SLIDE: "block slid past the end of the bumper",
    LOST_BEHIND: "block behind the bumper",
    LOST_NO_REACH: "the bumper did not reach the block within approach_timeout",
}


@dataclasses.dataclass(frozen=True)
class SimConfig(Validated):
    """Control rate, start poses and contact-loss rules of the environment."""

    control_dt: float = param(0.02, lo=1e-4, hi=1.0, doc="control period, s (50 Hz)")
    gap: float = param(0.04, lo=0.0, hi=1.0, doc="bumper face to block face at reset, m")
    contact_timeout: float = param(
        0.5,
        lo=0.0,
        lo_open=True,
        doc="lost after this long without bumper contact once the bumper has touched the block, s",
    )
    approach_timeout: float = param(
        5.0, lo=0.0, lo_open=True, doc="lost when the bumper has not yet touched the block this long after reset, s"
    )
    contact_distance: float = param(0.001, lo=0.0, hi=0.05, doc="a bumper contact counts below this distance, m")
    slide_limit: float | None = param(
        None, lo=0.0, lo_open=True, doc="lost when |slide| exceeds this, m; None: half the bumper length"
    )
    max_steps: int = param(10000, lo=1, doc="episode limit in physics steps")
    command_delay: float = param(
        0.0, lo=0.0, hi=1.0, doc="s from a command to its effect at the actuators, a whole number of physics steps"
    )
    steer_rate: float | None = param(
        None, lo=0.0, lo_open=True, doc="steering servo slew limit, rad/s; None: the servo follows at once"
    )
    speed_time_constant: float = param(
        0.0, lo=0.0, hi=5.0, doc="s, first-order response of the commanded speed at the motor; 0: at once"
    )
    max_command_delay: float = param(
        0.1,
        lo=0.0,
        hi=1.0,
        doc="s, the longest command delay a batched run may give a loop (the command queue's length)",
    )

    @property
    def ideal_actuators(self) -> bool:
        """No delay, no servo limit, no motor lag: the actuators take each command at once."""
        return self.command_delay == 0 and self.steer_rate is None and self.speed_time_constant == 0

    def _check(self):
        if self.command_delay > self.max_command_delay:
            raise ConfigError(
                f"command_delay={self.command_delay} s exceeds max_command_delay={self.max_command_delay} s"
            )


class Observation(struct.PyTreeNode):
    """What the environment reports after each control period (leading batch axes allowed)."""

    car: jax.Array  # (3,) car origin pose in the world (x m, y m, theta rad)
    block: jax.Array  # (3,) block centre pose in the world
    block_rel: jax.Array  # (3,) block pose in the car frame (thesis p^{b->c})
    contact: jax.Array  # () bool: block touches the bumper
    slide: jax.Array  # () block centre offset along the bumper from its centre, m (+ = car's left)


class Actuator(struct.PyTreeNode):
    """The car's actuators between a command and the wheels, advanced every physics step.

    A command enters ``queue`` when it is sent; ``delay`` physics steps later it becomes the target;
    the steering servo moves toward the target steer at ``steer_rate`` rad/s at most (``inf``: at
    once) and the motor's commanded speed follows the target speed with time constant ``speed_tau``
    s (0: at once). ``applied`` is what the actuators hold now. The three parameters are arrays, so
    batched runs give each loop its own without recompiling; the queue's length is static.
    """

    queue: jax.Array  # (Q, 2) commands (speed m/s, steer rad) of the last Q physics steps, newest last
    applied: jax.Array  # (2,) speed and steer the actuators hold
    delay: jax.Array  # () int32, physics steps from a command to its effect (0 .. Q - 1)
    steer_rate: jax.Array  # () rad/s, servo slew limit (inf: none)
    speed_tau: jax.Array  # () s, motor time constant (0: none)

    def advance(self, command, dt: float):
        """(the actuator one physics step of ``dt`` s later, the (speed, steer) applied in that step)
        with ``command (2,)`` the latest sent."""
        queue = jnp.roll(self.queue, -1, axis=0).at[-1].set(command)
        target = queue[queue.shape[0] - 1 - self.delay]
        step = self.steer_rate * dt
        steer = jnp.where(
            jnp.isinf(self.steer_rate), target[1], self.applied[1] + jnp.clip(target[1] - self.applied[1], -step, step)
        )
        gain = -jnp.expm1(-dt / jnp.maximum(self.speed_tau, 1e-12))  # 1 - exp(-dt / tau), exactly 1 for tau = 0
        speed = jnp.where(self.speed_tau > 0, self.applied[0] + gain * (target[0] - self.applied[0]), target[0])
        applied = jnp.stack([speed, steer])
        return self.replace(queue=queue, applied=applied), applied


class State(struct.PyTreeNode):
    """Environment state; all leaves are arrays so the state vmaps and scans."""

    data: mjx.Data
    obs: Observation
    time: jax.Array  # () s since reset
    last_contact: jax.Array  # () s, time of the last bumper contact; 0 until the first one
    steps: jax.Array  # () int, physics steps taken
    done: jax.Array  # () bool: lost, or the step limit reached
    lost: jax.Array  # () int, one of LOST_* (why the block was lost)
    action: jax.Array  # (2,) last applied (speed, steer) after clipping
    actuator: Actuator | None = None  # the actuators' delay line and state (None: ideal actuators)


def yaw_from_quat(q):
    """Yaw (rad) of quaternions ``q (..., 4)`` in MuJoCo's (w, x, y, z) order."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_quat(theta):
    """Quaternion (w, x, y, z) of a rotation by ``theta`` about z."""
    return jnp.stack(
        [jnp.cos(0.5 * theta), jnp.zeros_like(theta), jnp.zeros_like(theta), jnp.sin(0.5 * theta)], axis=-1
    )


def check_action(action, shape=None) -> None:
    """Raises ValueError if a concrete action array holds NaN, inf, or has the wrong shape:
    ``shape`` when given (``(2,)`` for one environment, ``(B, 2)`` for a batch), else ``(..., 2)``."""
    if isinstance(action, jax.core.Tracer):
        return
    a = np.asarray(action)
    if a.ndim == 0 or a.shape[-1] != 2 or (shape is not None and a.shape != tuple(shape)):
        want = "(..., 2)" if shape is None else str(tuple(shape))
        raise ValueError(f"action must have shape {want} = (speed m/s, steer rad), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("action holds NaN or inf; expected finite (speed m/s, steer rad)")


def _check_start(values: dict, batched: bool = False) -> None:
    """Raises ValueError unless every reset argument is finite and a scalar (one environment) or,
    ``batched``, of shape ``(B,)`` with one ``B``."""
    sizes = set()
    for name, v in values.items():
        a = np.asarray(v, dtype=np.float64)
        if not batched and a.ndim != 0:
            raise ValueError(
                f"{name} must be a number for one environment, got shape {a.shape}; use reset_batch for several"
            )
        if batched:
            if a.ndim != 1:
                raise ValueError(f"{name} must have shape (B,) for reset_batch, got {a.shape}")
            sizes.add(a.shape[0])
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}={v} must be finite (m for offset, rad for angles)")
    if len(sizes) > 1:
        raise ValueError(f"heading, offset and yaw_offset must have one length, got {sorted(sizes)}")


class PushEnv:
    """The pushing scene in MJX. Build once per scene; every function jits with the model as argument."""

    def __init__(self, scene: SceneConfig = SceneConfig(), sim: SimConfig = SimConfig(), actuated: bool | None = None):
        substeps = whole_ratio(sim.control_dt, scene.physics.timestep)
        if substeps is None:
            raise ConfigError(
                f"sim.control_dt={sim.control_dt} must be a whole multiple of "
                f"scene.physics.timestep={scene.physics.timestep}"
            )
        self.scene, self.sim = scene, sim
        self.substeps = substeps
        # Ideal actuators take the command as it comes; otherwise every state carries an Actuator
        # (``actuated=True`` gives one even to ideal settings, for batched runs that vary them).
        self.actuated = (not sim.ideal_actuators) if actuated is None else bool(actuated)
        self.delay_steps = self.whole_steps(sim.command_delay)
        self.queue_length = self.whole_steps(sim.max_command_delay, "sim.max_command_delay") + 1
        self.xml = build_mjcf(scene)
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.wheeled = scene.car_model == "wheeled"
        m = self.mj_model
        self.block_free = scene.block_joints == "free"
        self._block_qadr = int(m.joint("block" if self.block_free else "block_x").qposadr[0])
        if self.wheeled:
            self._car_qadr = int(m.joint("car").qposadr[0])
        else:
            self._car_qadr = int(m.joint("car_x").qposadr[0])
        self._block_z = block_rest_height(scene)
        self._car_z = scene.car.wheel_radius
        self._slide_limit = sim.slide_limit if sim.slide_limit is not None else 0.5 * scene.bumper_length
        self._pair = (min(m.geom("block").id, m.geom("bumper").id), max(m.geom("block").id, m.geom("bumper").id))
        self._step_jit = jax.jit(self._step)
        self._reset_jit = jax.jit(self._reset)
        self._step_batch_jit = jax.jit(jax.vmap(self._step, in_axes=(None, 0, 0)))
        self._reset_batch_jit = jax.jit(jax.vmap(self._reset, in_axes=(None, 0, 0, 0)))

    # ----- actuators ---------------------------------------------------------------------------
    def whole_steps(self, delay: float, field: str = "sim.command_delay") -> int:
        """``delay`` s (a command's or an observation's) as a whole number of physics steps; a
        ConfigError naming ``field`` otherwise."""
        dt = self.scene.physics.timestep
        steps = round(delay / dt)
        if abs(steps * dt - delay) > 1e-6 * max(1.0, delay):
            raise ConfigError(
                f"{field}={delay} s must be a whole number of physics steps of scene.physics.timestep={dt} s"
            )
        return steps

    def actuator(self, delay=None, steer_rate=None, speed_tau=None) -> Actuator:
        """A fresh :class:`Actuator` (the car at rest) with these parameters, or the config's where
        None: ``delay`` in physics steps (int, may be traced), ``steer_rate`` rad/s (``inf``: none),
        ``speed_tau`` s."""
        sim = self.sim
        if delay is None:
            delay = self.delay_steps
        if steer_rate is None:
            steer_rate = jnp.inf if sim.steer_rate is None else sim.steer_rate
        if speed_tau is None:
            speed_tau = sim.speed_time_constant
        return Actuator(
            queue=jnp.zeros((self.queue_length, 2), jnp.float32),
            applied=jnp.zeros(2, jnp.float32),
            delay=jnp.clip(jnp.asarray(delay, jnp.int32), 0, self.queue_length - 1),
            steer_rate=jnp.asarray(steer_rate, jnp.float32),
            speed_tau=jnp.asarray(speed_tau, jnp.float32),
        )

    # ----- poses -------------------------------------------------------------------------------
    def car_pose(self, data) -> jax.Array:
        """Car origin pose (3,) from MJX or MuJoCo data."""
        q = data.qpos
        a = self._car_qadr
        if self.wheeled:
            return jnp.stack([q[a], q[a + 1], yaw_from_quat(q[a + 3 : a + 7])])
        return jnp.stack([q[a], q[a + 1], se2.wrap_angle(q[a + 2])])

    def block_pose(self, data) -> jax.Array:
        """Block centre pose (3,) from MJX or MuJoCo data."""
        q, a = data.qpos, self._block_qadr
        yaw = yaw_from_quat(q[a + 3 : a + 7]) if self.block_free else se2.wrap_angle(q[a + 3])
        return jnp.stack([q[a], q[a + 1], yaw])

    def observe(self, data) -> Observation:
        car = self.car_pose(data)
        block = self.block_pose(data)
        rel = se2.relative(car, block)
        return Observation(car=car, block=block, block_rel=rel, contact=self.bumper_contact(data, rel), slide=rel[1])

    def bumper_contact(self, data, block_rel=None) -> jax.Array:
        """True where the block touches the bumper or is closer to it than ``sim.contact_distance``.

        MJX reports the pair's distance only while the geoms overlap, so the gap before that comes
        from the poses (:meth:`bumper_gap`); ``block_rel`` (3,) is the block in the car frame."""
        con = data._impl.contact
        g = jnp.sort(con.geom, axis=-1)
        mine = (g[:, 0] == self._pair[0]) & (g[:, 1] == self._pair[1])
        touching = jnp.any(mine & (con.dist < self.sim.contact_distance))
        if block_rel is None:
            block_rel = se2.relative(self.car_pose(data), self.block_pose(data))
        return touching | (self.bumper_gap(block_rel) < self.sim.contact_distance)

    def bumper_gap(self, block_rel) -> jax.Array:
        """Top-down distance (m) from the bumper face (the segment ``x = bumper_offset``,
        ``|y| <= bumper_length / 2`` of the car frame) to the block's square, for ``block_rel (3,)``
        in the car frame. Exact while they are apart (the nearest points of two convex polygons
        include a vertex of one of them); overlapping shapes are MJX's to report."""
        h, half, face = 0.5 * self.scene.block_side, 0.5 * self.scene.bumper_length, self.scene.bumper_offset
        signs = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
        corners = block_rel[:2] + se2.rotate(block_rel[2], h * signs)  # (4, 2), car frame
        to_face = jnp.hypot(corners[:, 0] - face, corners[:, 1] - jnp.clip(corners[:, 1], -half, half))
        ends = se2.rotate(-block_rel[2], jnp.array([[face, half], [face, -half]]) - block_rel[:2])  # block frame
        to_block = jnp.hypot(jnp.maximum(jnp.abs(ends[:, 0]) - h, 0.0), jnp.maximum(jnp.abs(ends[:, 1]) - h, 0.0))
        return jnp.minimum(jnp.min(to_face), jnp.min(to_block))

    # ----- reset ------------------------------------------------------------------------------
    def initial_qpos(self, heading, offset, yaw_offset):
        """qpos (nq,) with the block at the origin and the car behind it, both heading ``heading`` rad.

        As in the thesis, the block sits at the origin and the bumper face ``gap`` m behind its rear
        face; ``offset`` m shifts the block along the bumper (+ = car's left) and ``yaw_offset`` rad
        turns it relative to the car.
        """
        q = jnp.asarray(self.mj_model.qpos0, dtype=self.mjx_model.qpos0.dtype)
        ahead = self.scene.bumper_offset + self.sim.gap + 0.5 * self.scene.block_side
        nominal = jnp.stack([0.0, 0.0, heading])
        car = se2.compose(nominal, jnp.stack([-ahead, -offset, 0.0]))
        a = self._car_qadr
        if self.wheeled:
            q = q.at[a : a + 3].set(jnp.stack([car[0], car[1], self._car_z]))
            q = q.at[a + 3 : a + 7].set(yaw_quat(car[2]))
        else:
            q = q.at[a : a + 3].set(car)
        b = self._block_qadr
        q = q.at[b : b + 3].set(jnp.stack([0.0, 0.0, self._block_z]))
        if self.block_free:
            q = q.at[b + 3 : b + 7].set(yaw_quat(heading + yaw_offset))
        else:
            q = q.at[b + 3].set(heading + yaw_offset)
        return q

    def _reset(self, model, heading, offset, yaw_offset) -> State:
        data = mjx.make_data(model)
        data = data.replace(qpos=self.initial_qpos(heading, offset, yaw_offset))
        # No forward pass here (it would double the compile): poses come from qpos, and the gap
        # means no bumper contact yet; mjx.step runs the full forward pass on the first step.
        car, block = self.car_pose(data), self.block_pose(data)
        rel = se2.relative(car, block)
        obs = Observation(car=car, block=block, block_rel=rel, contact=jnp.zeros((), bool), slide=rel[1])
        zero = jnp.zeros((), jnp.float32)
        return State(
            data=data,
            obs=obs,
            time=zero,
            last_contact=zero,
            steps=jnp.zeros((), jnp.int32),
            done=jnp.zeros((), bool),
            lost=jnp.zeros((), jnp.int32),
            action=jnp.zeros(2, jnp.float32),
            actuator=self.actuator() if self.actuated else None,
        )

    def reset(self, heading=0.0, offset=0.0, yaw_offset=0.0) -> State:
        """One environment: block at the origin, car ``gap`` m behind it, heading ``heading`` rad."""
        if not any(isinstance(v, jax.core.Tracer) for v in (heading, offset, yaw_offset)):
            _check_start({"heading": heading, "offset": offset, "yaw_offset": yaw_offset})
        return self._reset_jit(self.mjx_model, jnp.float32(heading), jnp.float32(offset), jnp.float32(yaw_offset))

    def reset_batch(self, heading, offset, yaw_offset) -> State:
        """A batch of environments from arrays ``(B,)`` of heading, offset (m) and yaw offset (rad)."""
        if not any(isinstance(v, jax.core.Tracer) for v in (heading, offset, yaw_offset)):
            _check_start({"heading": heading, "offset": offset, "yaw_offset": yaw_offset}, batched=True)
        heading, offset, yaw_offset = (jnp.asarray(x, jnp.float32) for x in (heading, offset, yaw_offset))
        return self._reset_batch_jit(self.mjx_model, heading, offset, yaw_offset)

    # ----- step -------------------------------------------------------------------------------
    def clip_action(self, action):
        c = self.scene.car
        return jnp.stack(
            [jnp.clip(action[0], -c.max_speed, c.max_speed), jnp.clip(action[1], -c.max_steer, c.max_steer)]
        )

    def _ctrl(self, data, action):
        """Actuator controls for the (clipped) action at the current state."""
        if self.wheeled:
            return jnp.concatenate([car_lib.ackermann_angles(action[1], self.scene.car), action[:1]])
        # Planar car: the body follows the bicycle twist; velocity actuators act in the world frame.
        twist = car_lib.body_twist(action, self.scene.car)
        yaw = data.qpos[self._car_qadr + 2]
        return jnp.concatenate([se2.rotate(yaw, twist[:2]), twist[2:]])

    def physics_step(self, model, data, action):
        """One physics step with the action applied (used by the CPU parity reference too)."""
        return mjx.step(model, data.replace(ctrl=self._ctrl(data, action).astype(data.ctrl.dtype)))

    def _step(self, model, state: State, action, record_poses: bool = False):
        """One control period under ``action``: the new State, and with ``record_poses`` also the
        world poses (car, block) after each physics step, ``(substeps, 6)`` (what a motion-capture
        system could have seen)."""
        action = self.clip_action(jnp.asarray(action, jnp.float32))
        actuator = state.actuator

        def poses(data):
            return jnp.concatenate([self.car_pose(data), self.block_pose(data)]) if record_poses else None

        if actuator is None:  # ideal actuators: the command acts at once, for the whole period

            def sub(data, _):
                data = self.physics_step(model, data, action)
                return data, poses(data)

            data, trail = jax.lax.scan(sub, state.data, None, length=self.substeps)
        else:  # the command enters the actuators' delay line; each physics step applies what they hold

            def sub(carry, _):
                data, act = carry
                act, applied = act.advance(action, self.scene.physics.timestep)
                data = self.physics_step(model, data, applied)
                return (data, act), poses(data)

            (data, actuator), trail = jax.lax.scan(sub, (state.data, actuator), None, length=self.substeps)
        obs = self.observe(data)
        time = state.time + self.sim.control_dt
        last_contact = jnp.where(obs.contact, time, state.last_contact)
        behind = obs.block_rel[0] < self.scene.bumper_offset
        slid = jnp.abs(obs.slide) > self._slide_limit
        # Until the first touch the car is still closing the reset gap: only the approach limit applies.
        touched = last_contact > 0.0
        timeout = touched & (time - last_contact > self.sim.contact_timeout)
        unreached = ~touched & (time > self.sim.approach_timeout)
        lost = jnp.where(
            behind,
            LOST_BEHIND,
            jnp.where(
                slid, LOST_SLIDE, jnp.where(timeout, LOST_TIMEOUT, jnp.where(unreached, LOST_NO_REACH, LOST_NONE))
            ),
        )
        steps = state.steps + self.substeps
        new = State(
            data=data,
            obs=obs,
            time=time,
            last_contact=last_contact,
            steps=steps,
            done=(lost != LOST_NONE) | (steps >= self.sim.max_steps),
            lost=lost.astype(jnp.int32),
            action=action,
            actuator=actuator,
        )
        # A finished episode stays frozen, so batches can run in lockstep.
        new = jax.tree_util.tree_map(lambda old, nw: jnp.where(state.done, old, nw), state, new)
        return (new, trail) if record_poses else new

    def step(self, state: State, action) -> State:
        """Advances one environment by one control period. ``action``: (2,) = (speed m/s, steer rad)."""
        check_action(action, (2,))
        return self._step_jit(self.mjx_model, commit_edits(state), jnp.asarray(action, jnp.float32))

    def step_batch(self, state: State, actions) -> State:
        """Advances a batch by one control period. ``actions``: (B, 2) for the state's B."""
        check_action(actions, (int(np.shape(state.time)[0]) if np.ndim(state.time) else -1, 2))
        return self._step_batch_jit(self.mjx_model, commit_edits(state), jnp.asarray(actions, jnp.float32))


def commit_edits(tree):
    """``tree`` with its uncommitted leaves put on the one device its committed leaves are on.

    jit keys its cache on whether each argument is committed to a device. A state from ``reset`` is
    committed; one edited with ``state.replace(...)`` and ``jnp.asarray`` (or NumPy) leaves is not
    wholly, and would recompile the MJX step (tens of seconds on a CPU). Trees that are uniform, or
    committed across several devices, are returned unchanged."""
    leaves = jax.tree_util.tree_leaves(tree)
    committed = [x for x in leaves if isinstance(x, jax.Array) and x.committed]
    if not committed or len(committed) == len(leaves):
        return tree
    devices = committed[0].sharding.device_set
    if len(devices) != 1:
        return tree
    device = next(iter(devices))
    return jax.tree_util.tree_map(
        lambda x: x if isinstance(x, jax.Array) and x.committed else jax.device_put(x, device), tree
    )
