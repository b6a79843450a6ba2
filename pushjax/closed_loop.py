"""The controller driving the MJX simulator at the control rate, one or many loops at once.

Each control period: build the model's :class:`~pushjax.models.base.History` from ring buffers,
call the MPC (one jitted step), apply the command in the simulator for ``sim.control_dt`` s, record.
A loop ends at the goal (block within ``goal_tolerance`` of the path's end; with ``mpc.landing``
only once car and block have stopped there, slower than ``mpc.landing.stop_speed``), when the
simulator reports lost contact, when the block has passed the goal without reaching it
(``lost_reason`` ``OVERSHOT``), with landing when the car has stopped at the path's end with the
block outside the tolerance (``STOPPED_OFF_GOAL``), or at the time limit. Loops run in jitted
chunks of ``chunk`` periods. The MPC runs every period, or, when ``mpc.control_dt`` is a multiple N
of ``sim.control_dt``, every N periods with its command held in between (:func:`command_hold`).

A batch of loops is one ``vmap`` of the same program. Per loop it may vary (see :class:`Variations`)
the start (lateral offset, heading), the block's physics (block-floor and block-bumper friction,
block mass) and Gaussian noise on the block pose the controller observes, and it may follow its own
reference with its own time limit. Physics variations are a
batch of MJX models: only the model leaves that differ between loops carry a batch axis, the rest
is shared, and new values never recompile. The batch axis is split over every local device with
``jax.sharding`` (a 1-D mesh named ``batch``). A batch is padded by repeating its last loop to a
multiple of ``PAD_PER_DEVICE`` loops per device, so it always splits evenly and nearby batch sizes
share one compiled program; the padding is dropped from the results.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from pushjax import metrics, registry, se2
from pushjax.config import ConfigError, Validated, any_given, param, whole_ratio
from pushjax.models.base import History
from pushjax.mpc import MPC, MPCState
from pushjax.paths import Reference
from pushjax.sim import mocap as mocap_lib
from pushjax.sim import physics as physics_lib
from pushjax.sim.env import LOST_REASONS, PushEnv, State, yaw_quat
from pushjax.sim.mocap import MocapConfig
from pushjax.sim.physics import ACTUATION, PHYSICS, PhysicsBatch

CONTROLLERS = registry.CONTROLLERS  # run.controller's choices
OVERSHOT = "block passed the goal"  # the log's lost_reason of a loop that missed the goal and went on
TIME_LIMIT = "time limit"  # lost_reason of a loop that kept the block but ran out of time short of the goal
STOPPED_OFF_GOAL = "stopped off the goal"  # lost_reason of a landing loop that came to rest outside the tolerance
UNFINISHED = "stopped before its end"  # lost_reason of a loop that ``stop`` ended while it was still going


@dataclasses.dataclass(frozen=True)
class RunConfig(Validated):
    """One closed-loop experiment."""

    controller: str = param(registry.DEFAULT_CONTROLLER, choices=CONTROLLERS)
    path: str = param("semicircle:5", doc="straight:L | semicircle:R | s-turn:R | left-turn:R | file:PATH.json")
    offset: float = param(0.0, lo=-0.2, hi=0.2, doc="initial lateral displacement of the block, m")
    goal_tolerance: float = param(0.03, lo=0.0, lo_open=True, doc="m")
    max_time: float | None = param(
        None,
        lo=0.0,
        lo_open=True,
        doc="s, of each push (with run.recover, of each replanned push too); "
        "None: twice the push's path length at the MPC speed plus 5 s",
    )
    chunk: int = param(50, lo=1, doc="control periods per device call")
    model_dir: str | None = param(None, doc="checkpoint of a learned model (default: the shipped one)")
    recover: int = param(
        0,
        lo=0,
        hi=10,
        doc="when the block is lost: re-approach, replan and push again, at most this many times (pushjax.recovery)",
    )
    mocap: MocapConfig = param(MocapConfig())  # the motion capture the controller sees through


# name: (lower bound, lower bound open, upper bound, what it is); the physics and actuators' from sim.physics.
_FIELDS = {
    "offset": (-0.2, False, 0.2, "initial lateral displacement of the block along the bumper, m"),
    "heading": (-10.0, False, 10.0, "initial heading of car and block, rad"),
    **{name: physics_lib.BOUNDS[name] for name in PHYSICS},
    "noise_xy": (0.0, False, 1.0, "std of the observed block x and y, m"),
    "noise_yaw": (0.0, False, math.pi, "std of the observed block yaw, rad"),
    "seed": (0, False, 2**31 - 1, "seed of the observation noise"),
    **{name: physics_lib.BOUNDS[name] for name in ACTUATION},
    "observation_delay": (0.0, False, 1.0, "s from a pose's capture to the controller, whole physics steps"),
    "observation_rate": (0.0, True, math.inf, "motion-capture frames per s (inf: every physics step)"),
    "drop_probability": (0.0, False, 0.999, "chance that a motion-capture frame is lost"),
}
VARIATION_FIELDS = tuple(_FIELDS)  # what a batched run may vary per loop (Variations' fields)
MOCAP = ("observation_delay", "observation_rate", "drop_probability")  # the controller's view (sim.mocap)
PAD_PER_DEVICE = 4  # batched runs pad the batch to a multiple of this many loops per device


@dataclasses.dataclass(frozen=True)
class Variations:
    """Per-loop conditions of one batched run. Each field is ``None`` (every loop keeps the scene's
    value, resp. no offset, heading 0, no noise, seed 0) or a sequence of B values, one per loop.

    ``offset`` m (+ = car's left) and ``heading`` rad place the start; ``friction_block_ground``,
    ``friction_block_bumper`` (effective pair values) and ``mass_scale`` (block mass and inertia
    multiplier) change the simulated block only, never the controller's model, and so do
    ``car_mass_scale`` (chassis mass multiplier) and ``tyre_friction`` (wheel-floor, wheeled car) for
    the car; ``noise_xy`` (m) and
    ``noise_yaw`` (rad) are the standard deviations of Gaussian noise added to the block pose the
    controller observes each period, drawn from ``seed`` (per loop: a loop's noise depends on its
    seed and the period only, not on its place in the batch). ``command_delay`` (s, a whole number
    of physics steps, at most ``sim.max_command_delay``), ``steer_rate`` (rad/s, ``inf``: none) and
    ``speed_time_constant`` (s) set each loop's actuators (:class:`pushjax.sim.env.Actuator`; where
    not given, ``sim``'s values). ``observation_delay`` (s, whole physics steps, at most the
    loop's ``mocap.max_delay``), ``observation_rate`` (frames per s, ``inf``: every physics step; at
    least ``mocap.min_rate``) and ``drop_probability`` set the motion capture the controller sees
    through (:mod:`pushjax.sim.mocap`; where not given, the loop's :class:`MocapConfig`); the pose
    noise then changes per frame, not per period.
    """

    offset: Sequence[float] | None = None
    heading: Sequence[float] | None = None
    friction_block_ground: Sequence[float] | None = None
    friction_block_bumper: Sequence[float] | None = None
    mass_scale: Sequence[float] | None = None
    car_mass_scale: Sequence[float] | None = None
    tyre_friction: Sequence[float] | None = None
    noise_xy: Sequence[float] | None = None
    noise_yaw: Sequence[float] | None = None
    seed: Sequence[int] | None = None
    command_delay: Sequence[float] | None = None
    steer_rate: Sequence[float] | None = None
    speed_time_constant: Sequence[float] | None = None
    observation_delay: Sequence[float] | None = None
    observation_rate: Sequence[float] | None = None
    drop_probability: Sequence[float] | None = None

    def __post_init__(self):
        sizes = {}
        for name, (lo, lo_open, hi, what) in _FIELDS.items():
            raw = getattr(self, name)
            if raw is None:
                continue
            a = np.asarray(raw)
            if a.ndim != 1 or a.size == 0:
                raise ValueError(
                    f"Variations.{name} must be a non-empty 1-D sequence (one value per loop), got shape {a.shape}"
                )
            if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
                raise ValueError(f"Variations.{name} must hold numbers ({what}), got dtype {a.dtype}")
            if name == "seed" and not (np.issubdtype(a.dtype, np.integer) or np.all(a == np.round(a))):
                raise ValueError(f"Variations.seed must hold integers, got {a.tolist()}")
            bad = np.isnan(a) | (np.isinf(a) & (hi != math.inf)) | (a < lo) | (a > hi) | ((a == lo) & lo_open)
            if bad.any():
                i = int(np.argmax(bad))
                rng = f"{'(' if lo_open else '['}{lo}, {hi}]"
                raise ValueError(f"Variations.{name}[{i}]={a[i].item()!r} is outside {rng} ({what})")
            sizes[name] = a.size
            conv = (lambda x: tuple(int(v) for v in x)) if name == "seed" else (lambda x: tuple(float(v) for v in x))
            object.__setattr__(self, name, conv(a))
        if not sizes:
            raise ValueError(f"Variations needs at least one of {', '.join(_FIELDS)}")
        if len(set(sizes.values())) > 1:
            raise ValueError(f"Variations fields differ in length (one value per loop): {sizes}")

    @property
    def size(self) -> int:
        """B, the number of loops."""
        return next(len(getattr(self, f)) for f in _FIELDS if getattr(self, f) is not None)

    @property
    def has_physics(self) -> bool:
        return any_given(self, PHYSICS)

    @property
    def has_actuation(self) -> bool:
        return any_given(self, ACTUATION)

    @property
    def has_mocap(self) -> bool:
        return any_given(self, MOCAP)

    def column(self, name: str, default) -> np.ndarray:
        """Field ``name`` as an array (B,), ``default`` where it is None."""
        v = getattr(self, name)
        return np.asarray(v) if v is not None else np.full(self.size, default)

    def rows(self) -> list[dict]:
        """One dict per loop with the fields that were given."""
        given = [f for f in _FIELDS if getattr(self, f) is not None]
        return [{f: getattr(self, f)[i] for f in given} for i in range(self.size)]

    @classmethod
    def from_rows(cls, rows: Sequence[dict]) -> Variations:
        """From one dict per loop; a field missing from some rows takes its neutral value there."""
        if not rows:
            raise ValueError("Variations.from_rows needs at least one row")
        unknown = sorted({k for r in rows for k in r} - set(_FIELDS))
        if unknown:
            raise ValueError(f"unknown Variations fields {unknown}; known: {', '.join(_FIELDS)}")
        neutral = {"offset": 0.0, "heading": 0.0, "mass_scale": 1.0, "noise_xy": 0.0, "noise_yaw": 0.0, "seed": 0}
        out = {}
        for f in _FIELDS:
            if any(f in r for r in rows):
                missing = [i for i, r in enumerate(rows) if f not in r]
                if missing and f not in neutral:
                    raise ValueError(f"Variations field {f} is given for some rows but not for rows {missing[:5]}")
                out[f] = [r.get(f, neutral.get(f)) for r in rows]
        return cls(**out)

    @classmethod
    def grid(cls, **levels: Sequence) -> Variations:
        """The full factorial of the given levels, e.g. ``grid(offset=[-0.03, 0.03], mass_scale=[0.5, 2])``
        (4 loops; the first field varies slowest)."""
        names = list(levels)
        combos = list(itertools.product(*(list(levels[n]) for n in names)))
        return cls(**{n: [c[k] for c in combos] for k, n in enumerate(names)})


class LoopState(struct.PyTreeNode):
    env: State
    mpc: MPCState
    rel: jax.Array  # (N, 3) history of observed block poses relative to the car
    ctl: jax.Array  # (N, 2) controls after each of them (last row unused)
    length: jax.Array  # () valid history rows
    done: jax.Array  # ()
    success: jax.Array  # ()
    overshot: jax.Array  # () ended because the block passed the goal without reaching it
    stalled: jax.Array  # () landing: ended at rest at the path's end, the block outside the tolerance
    steps: jax.Array  # () control periods taken
    limit: jax.Array  # () control periods allowed (the loop's time limit)
    noise_key: jax.Array  # (2,) PRNG key of the observation noise
    noise_std: jax.Array  # (3,) std of the observed block (x m, y m, yaw rad)
    mocap: mocap_lib.Mocap | None = None  # the motion capture the controller sees through (None: the true pose)


class Record(struct.PyTreeNode):
    car: jax.Array
    block: jax.Array
    observed: jax.Array  # (3,) block pose the controller saw (block + observation noise)
    slide: jax.Array
    contact: jax.Array
    command: jax.Array
    best_cost: jax.Array
    stopped: jax.Array
    done: jax.Array
    estimate: jax.Array | None = None  # (2,) mpc.adapt's block-bumper and block-ground friction estimates


def observation_noise(key, period, std):
    """Noise (3,) on the block pose observed after ``period`` control periods: N(0, diag(std)^2)."""
    return std * jax.random.normal(jax.random.fold_in(key, period), (3,))


def _observe(obs, delta, std):
    """(observed world block pose (3,), observed block pose in the car frame (3,))."""
    # Without noise the observation is the true one bit for bit, not a recomputed frame change.
    exact = jnp.all(std == 0)
    noisy = obs.block + delta
    block = jnp.where(exact, obs.block, noisy.at[2].set(se2.wrap_angle(noisy[2])))
    rel = jnp.where(exact, obs.block_rel, se2.relative(obs.car, block))
    return block, rel


def _observe_frame(obs, seen: mocap_lib.Mocap, key, std):
    """:func:`_observe` of the motion-capture frame the controller has (its noise drawn per frame)."""
    car, block = seen.held[:3], seen.held[3:]
    frame = obs.replace(car=car, block=block, block_rel=se2.relative(car, block))
    return _observe(frame, observation_noise(key, seen.frame, std), std)


def _quat_mul(a, b):
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


class ClosedLoop:
    """Runs ``mpc`` on ``env`` along references. ``mpc_params`` default to ``mpc.params``.

    ``mesh``: a 1-D device mesh with axis ``batch`` for batched runs (default: every local device).
    """

    def __init__(
        self,
        env: PushEnv,
        mpc: MPC,
        goal_tolerance: float = 0.03,
        chunk: int = 50,
        mesh: Mesh | None = None,
        mocap: MocapConfig | None = None,
    ):
        self.env, self.mpc = env, mpc
        self.mocap = MocapConfig() if mocap is None else mocap
        if not isinstance(self.mocap, MocapConfig):
            raise ValueError(f"mocap must be a pushjax.sim.mocap.MocapConfig, got {type(mocap).__name__}")
        self.trail_length = self.mocap.trail_length(env.scene.physics.timestep, env.substeps)
        self.lookback = env.substeps + 1  # frames that can arrive in one period (at most one per physics step)
        if not self.mocap.ideal:
            self.mocap_params(None)  # a delay of no whole number of physics steps fails here
        self.tol, self.chunk = goal_tolerance, chunk
        self.landing = mpc.config.landing if mpc.config.landing.enabled else None  # stop at the goal
        self.hold = command_hold(mpc.config.control_dt, env.sim.control_dt)
        if chunk % self.hold:
            raise ValueError(
                f"chunk={chunk} control periods must be a whole number of MPC calls of "
                f"{self.hold} periods each (mpc.control_dt / sim.control_dt)"
            )
        if self.hold > 1 and mpc.streaming:
            raise ValueError(
                "mpc.stream_history feeds one history row per MPC call; with "
                f"mpc.control_dt = {self.hold} x sim.control_dt turn it off"
            )
        self.n_hist = max(1, mpc.model.history_size)
        if self.n_hist > 1 and abs(mpc.model.dt - env.sim.control_dt) > 1e-9:
            # The loop records one history row per sim.control_dt; the model reads rows model.dt apart.
            raise ConfigError(
                f"the {mpc.model.name} model reads history rows {mpc.model.dt} s apart (its "
                f"training data's control period), but sim.control_dt={env.sim.control_dt} s; "
                f"set sim.control_dt={mpc.model.dt} or train on data of that period"
            )
        # A model that rolls out the simulator (the MJX oracle) starts from the plant's own simulator state.
        name = getattr(mpc.model, "name", "")
        self.uses_sim = name in registry.MODELS and registry.model(name).needs_env
        self.mesh = mesh
        self._chunk = jax.jit(self._chunk_impl)
        self._chunk_batch = jax.jit(self._chunk_vmapped, static_argnums=(5,))
        self.physics = PhysicsBatch(env)  # per-loop MJX model leaves of the physics variations
        self.last_batch = None  # loops, padded loops and devices of the last batched run

    def init(
        self, env_state: State, key=None, noise_std=None, noise_seed=0, limit=2**30, mocap_params=None
    ) -> LoopState:
        """Loop state at ``env_state``; ``noise_std (3,)`` of the observed block (default none);
        ``limit``: control periods after which the loop ends (its time limit); ``mocap_params``:
        (delay in physics steps, physics steps per frame, drop probability) of the motion capture
        (default: the loop's MocapConfig, none at all where it is ideal)."""
        n = self.n_hist
        std = jnp.zeros(3, jnp.float32) if noise_std is None else jnp.asarray(noise_std, jnp.float32)
        noise_key = jax.random.PRNGKey(noise_seed)
        if mocap_params is None and not self.mocap.ideal:
            mocap_params = self.mocap_params(None)
        seen = None
        if mocap_params is not None:
            poses = jnp.concatenate([env_state.obs.car, env_state.obs.block])
            seen = mocap_lib.start(poses, self.trail_length, *mocap_params, jax.random.fold_in(noise_key, 0x6D6F63))
        _, rel0 = _observe(env_state.obs, observation_noise(noise_key, 0, std), std)
        rel = jnp.zeros((n, 3), jnp.float32).at[-1].set(rel0)
        ctl = jnp.zeros((n, 2), jnp.float32)
        length = jnp.ones((), jnp.int32)
        # A streaming MPC gets its carry now, so every period of the scan runs the same program.
        first = (
            History(block_rel=rel, control=ctl, length=length, car=env_state.obs.car) if self.mpc.streaming else None
        )
        return LoopState(
            env=env_state,
            mpc=self.mpc.init(key, history=first),
            rel=rel,
            ctl=ctl,
            length=length,
            done=jnp.zeros((), bool),
            success=jnp.zeros((), bool),
            overshot=jnp.zeros((), bool),
            stalled=jnp.zeros((), bool),
            steps=jnp.zeros((), jnp.int32),
            limit=jnp.asarray(limit, jnp.int32),
            noise_key=noise_key,
            noise_std=std,
            mocap=seen,
        )

    def _shift_block(self, state: State, delta) -> State:
        """The environment state with the block moved by ``delta`` (world x, y, yaw): what an MJX
        oracle controller sees when the observation is noisy."""
        q, a = state.data.qpos, self.env._block_qadr
        q = q.at[a : a + 2].add(delta[:2])
        if self.env.block_free:
            q = q.at[a + 3 : a + 7].set(_quat_mul(yaw_quat(delta[2]), q[a + 3 : a + 7]))
        else:
            q = q.at[a + 3].add(delta[2])
        return state.replace(data=state.data.replace(qpos=q))

    def _period(self, env_model, mpc_params, s: LoopState, reference: Reference):
        """One MPC call, then ``hold`` control periods under its command (records (hold, ...))."""
        sim_state = None
        if self.uses_sim:
            now = observation_noise(s.noise_key, s.steps, s.noise_std)
            sim_state = jax.lax.cond(jnp.all(s.noise_std == 0), lambda: s.env, lambda: self._shift_block(s.env, now))
        car = s.env.obs.car if s.mocap is None else s.mocap.held[:3]  # the car as the controller sees it
        history = History(block_rel=s.rel, control=s.ctl, length=s.length, car=car, sim_state=sim_state)
        command, mpc_state, info = self.mpc._step_impl(mpc_params, s.mpc, history, reference)
        if self.hold == 1:  # no inner loop: on a GPU each loop iteration costs a launch round trip
            new, rec = self._apply(env_model, s, command, mpc_state, info, reference)
            return new, jax.tree_util.tree_map(lambda x: x[None], rec)
        return jax.lax.scan(
            lambda c, _: self._apply(env_model, c, command, mpc_state, info, reference), s, None, length=self.hold
        )

    def _apply(self, env_model, s: LoopState, command, mpc_state, info, reference: Reference):
        """One control period under ``command``: simulate, observe, judge goal and loss, record."""
        # The loop's own time limit governs, not the simulator's episode step limit.
        free = s.env.replace(done=jnp.zeros((), bool))
        seen = s.mocap
        if seen is None:  # the true pose of this moment (and noise drawn per period)
            env_state = self.env._step(env_model, free, command)
            observed, obs_rel = _observe(
                env_state.obs, observation_noise(s.noise_key, s.steps + 1, s.noise_std), s.noise_std
            )
        else:  # the newest motion-capture frame that has arrived (and noise drawn per frame)
            env_state, trail = self.env._step(env_model, free, command, record_poses=True)
            seen, _ = mocap_lib.advance(seen, trail, env_state.steps, self.lookback)
            observed, obs_rel = _observe_frame(env_state.obs, seen, s.noise_key, s.noise_std)
        ctl = jnp.roll(s.ctl.at[-1].set(command), -1, axis=0).at[-1].set(0.0)
        rel = jnp.roll(s.rel, -1, axis=0).at[-1].set(obs_rel)
        # Goal and loss are judged on the true pose, never on the noisy observation.
        at_goal = (jnp.linalg.norm(env_state.obs.block[:2] - reference.goal[:2]) <= self.tol) & reference.near_end(
            mpc_state.progress, self.tol
        )  # not where the path passes its own end
        stalled = jnp.zeros((), bool)
        if self.landing is not None:  # the push is over once the car has stopped
            at_rest = _moved(s.env.obs, env_state.obs) <= self.landing.stop_speed * self.env.sim.control_dt
            stalled = at_rest & ~at_goal & (mpc_state.progress >= reference.length - self.tol)
            at_goal = at_goal & at_rest
        lost = env_state.lost != 0
        overshot = _passed_goal(reference, mpc_state.progress, env_state.obs.block[:2], self.tol) & ~at_goal
        new = LoopState(
            env=env_state,
            mpc=mpc_state,
            rel=rel,
            ctl=ctl,
            length=jnp.minimum(s.length + 1, self.n_hist),
            done=at_goal | lost | overshot | stalled | (s.steps + 1 >= s.limit),
            success=at_goal & ~lost,
            overshot=overshot & ~lost,
            stalled=stalled & ~lost & ~overshot,
            steps=s.steps + 1,
            limit=s.limit,
            noise_key=s.noise_key,
            noise_std=s.noise_std,
            mocap=seen,
        )
        new = jax.tree_util.tree_map(lambda old, nw: jnp.where(s.done, old, nw), s, new)
        if s.mocap is None:
            before = _observe(s.env.obs, observation_noise(s.noise_key, s.steps, s.noise_std), s.noise_std)[0]
        else:
            before = _observe_frame(s.env.obs, s.mocap, s.noise_key, s.noise_std)[0]
        observed = jnp.where(s.done, before, observed)
        rec = Record(
            car=new.env.obs.car,
            block=new.env.obs.block,
            observed=observed,
            slide=new.env.obs.slide,
            contact=new.env.obs.contact,
            command=command,
            best_cost=info.best_cost,
            stopped=info.stopped,
            done=new.done,
            estimate=info.estimate,
        )
        return new, rec

    def _chunk_impl(self, env_model, mpc_params, s: LoopState, reference: Reference):
        s, rec = jax.lax.scan(
            lambda c, _: self._period(env_model, mpc_params, c, reference), s, None, length=self.chunk // self.hold
        )
        return s, jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), rec)

    def _chunk_vmapped(self, env_model, varied, mpc_params, s: LoopState, references: Reference, idx):
        """vmap of :meth:`_chunk_impl` over loops; ``varied`` holds the model leaves ``idx`` and
        ``references`` every leaf with a leading loop axis (B, ...); every other leaf of ``env_model``
        is shared."""

        def one(leaves, state, reference):
            return self._chunk_impl(physics_lib.with_leaves(env_model, idx, leaves), mpc_params, state, reference)

        return jax.vmap(one)(varied, s, references)

    # ----- physics variations ------------------------------------------------------------------
    def physics_batch(self, variations: Variations) -> tuple[tuple[int, ...], tuple[np.ndarray, ...]]:
        """(indices of the MJX model leaves that vary with the physics, those leaves per loop,
        stacked (B, ...)): :meth:`pushjax.sim.physics.PhysicsBatch.batch` of the loops' values of
        :data:`PHYSICS` (the scene's where not given). Each distinct combination is one MuJoCo compile."""
        d = self.physics.defaults
        return self.physics.batch(np.stack([variations.column(name, v) for name, v in zip(PHYSICS, d)], axis=1))

    # ----- running -----------------------------------------------------------------------------
    def run(
        self,
        reference,
        offset: float = 0.0,
        heading: float = 0.0,
        max_time=60.0,
        mpc_params=None,
        batch_offsets: np.ndarray | None = None,
        progress=None,
        variations: Variations | None = None,
        noise_xy: float = 0.0,
        noise_yaw: float = 0.0,
        noise_seed: int = 0,
        env_state: State | None = None,
        env_model=None,
        stop=None,
    ) -> list[dict]:
        """Runs one loop, or one per loop of ``variations`` (or per entry of ``batch_offsets``, all at
        ``heading``), and returns per-loop logs (numpy): ``car, block, observed (T, 3)``, ``slide,
        contact (T,)``, ``command (T, 2)``, ... and ``success``, ``lost``, ``lost_reason``, ``steps``,
        ``finished``.

        ``reference``: a :class:`Reference` or path points (N, 2|3) for every loop, or, for a batched
        run, a sequence of them with one per loop. ``max_time`` (s): one time limit, or a sequence with
        one per loop; a loop ends at it (``success`` False, ``lost`` 0).

        A single loop starts from ``env.reset(heading, offset)`` or from ``env_state``, simulates
        ``env_model`` (default ``env.mjx_model``) and may see observation noise of std ``noise_xy``
        m / ``noise_yaw`` rad drawn from ``noise_seed``.

        ``progress(periods)`` is called after each chunk. ``stop()``, if given, too: when it returns
        True the run ends there, and loops that were still going come back with ``finished`` False.
        """
        params = self.mpc.params if mpc_params is None else mpc_params
        if batch_offsets is not None:
            if variations is not None:
                raise ValueError("give batch_offsets or variations, not both")
            b = len(np.atleast_1d(batch_offsets))
            variations = Variations(offset=np.atleast_1d(batch_offsets), heading=np.full(b, heading))
        if variations is not None and not isinstance(variations, Variations):
            raise ValueError(f"variations must be a pushjax.closed_loop.Variations, got {type(variations).__name__}")
        loops = None if variations is None else variations.size
        references = _references(reference, loops)
        limits = self._limits(max_time, loops)
        if variations is None:
            if noise_xy < 0 or noise_yaw < 0 or not np.isfinite([noise_xy, noise_yaw]).all():
                raise ValueError(f"noise_xy={noise_xy} m and noise_yaw={noise_yaw} rad must be >= 0")
            if env_state is None:
                try:  # the same ranges as a batch's
                    Variations(offset=[offset], heading=[heading])
                except ValueError as e:
                    raise ValueError(str(e).replace("Variations.", "").replace("[0]", "")) from None
                self._check_offsets([offset])
                env_state = self.env.reset(heading, offset)
            state = _committed(
                self.init(
                    env_state, noise_std=[noise_xy, noise_xy, noise_yaw], noise_seed=noise_seed, limit=int(limits[0])
                )
            )
            model = self.env.mjx_model if env_model is None else env_model
            state, rec = self._loop(
                lambda s: self._chunk(model, params, s, references[0]), state, int(limits[0]), progress, stop
            )
            return _split_logs(rec, state, None)
        if env_state is not None or env_model is not None:
            raise ValueError(
                "env_state and env_model apply to a single loop; batched loops start from resets "
                "and take their physics from variations"
            )
        self._check_offsets(variations.column("offset", 0.0))
        self.actuation(variations)  # bad delays and frame rates are refused before any work
        self.mocap_params(variations)
        return self._run_batch(references, variations, params, limits, progress, stop)

    def _check_offsets(self, offsets) -> None:
        """Raises ValueError for a start offset whose block centre lies off this scene's bumper (the
        Variations bounds allow +-0.2 m, for any bumper; this one may be shorter)."""
        half = 0.5 * self.env.scene.bumper_length
        offsets = np.asarray(offsets, dtype=np.float64)
        bad = ~(np.abs(offsets) < half)
        if bad.any():
            i = int(np.argmax(bad))
            where = f"offset[{i}]" if offsets.size > 1 else "offset"
            raise ValueError(
                f"{where}={offsets[i]:g} m puts the block off the bumper: it must lie within "
                f"+-{half:g} m (half of scene.bumper_length={self.env.scene.bumper_length} m)"
            )

    def _limits(self, max_time, loops: int | None) -> np.ndarray:
        """Control periods allowed per loop, (1,) or (B,), from ``max_time`` (s, one or one per loop)."""
        t = np.atleast_1d(np.asarray(max_time, dtype=np.float64))
        if t.ndim != 1 or t.size not in (1, loops or 1):
            raise ValueError(
                f"max_time must be one number or one per loop ({loops or 1}), got shape {np.shape(max_time)}"
            )
        if not np.all(np.isfinite(t) & (t > 0)):
            raise ValueError(f"max_time={max_time} must be positive numbers of seconds")
        periods = np.minimum(np.ceil(t / self.env.sim.control_dt - 1e-9), 2**30).astype(np.int64)  # int32 state
        return periods if loops is None else np.broadcast_to(periods, (loops,)).copy()

    def _run_batch(self, references: list, v: Variations, params, limits: np.ndarray, progress, stop) -> list[dict]:
        mesh = self.mesh if self.mesh is not None else Mesh(np.asarray(jax.local_devices()), ("batch",))
        b = v.size
        # Pad to a multiple of PAD_PER_DEVICE loops per device: nearby batch sizes share one program.
        quantum = PAD_PER_DEVICE * mesh.devices.size
        padded = -(-b // quantum) * quantum
        pad = lambda x: np.concatenate([x, np.repeat(x[-1:], padded - b, axis=0)]) if padded > b else x
        shard, shared = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
        idx, varied = self.physics_batch(v)
        varied = jax.device_put(tuple(jnp.asarray(pad(x)) for x in varied), shard)
        envs = self.env.reset_batch(pad(v.column("heading", 0.0)), pad(v.column("offset", 0.0)), np.zeros(padded))
        if v.has_actuation or self.env.actuated:
            envs = envs.replace(actuator=jax.vmap(self.env.actuator)(*(jnp.asarray(pad(x)) for x in self.actuation(v))))
        seen = None
        if v.has_mocap or not self.mocap.ideal:
            seen = tuple(jnp.asarray(pad(x)) for x in self.mocap_params(v))
        # Every loop samples with the MPC's own seed, so a batched loop equals the single one.
        keys = jnp.tile(jax.random.PRNGKey(self.mpc.config.seed)[None], (padded, 1))
        std = np.stack([v.column("noise_xy", 0.0), v.column("noise_xy", 0.0), v.column("noise_yaw", 0.0)], 1)
        seeds = pad(v.column("seed", 0).astype(np.int64))
        state = jax.vmap(self.init)(
            envs,
            keys,
            jnp.asarray(pad(std), jnp.float32),
            jnp.asarray(seeds, jnp.uint32),
            jnp.asarray(pad(limits), jnp.int32),
            seen,
        )
        state = jax.device_put(state, shard)
        # One reference per loop (a shared one is repeated: the same program serves both cases).
        refs = jax.tree_util.tree_map(lambda *xs: pad(np.stack([np.asarray(x) for x in xs])), *references)
        refs = jax.device_put(refs, shard)
        model, params = jax.device_put((self.env.mjx_model, params), shared)
        # vmap puts the loop axis first; records are (time, loop, ...) like the single case.
        used = set()  # devices that held the loop state the program returned

        def run_chunk(s):
            s, rec = _time_major(self._chunk_batch(model, varied, params, s, refs, idx))
            used.update(jax.tree_util.tree_leaves(s.env.time)[0].sharding.device_set)
            # XLA may return an equivalent sharding under another name (one device: P() for
            # P('batch')); the same name again keeps later chunks on the first chunk's trace.
            return jax.device_put(s, shard), rec

        state, rec = self._loop(run_chunk, state, int(limits.max()), progress, stop)
        self.last_batch = {"loops": b, "padded": padded, "devices": len(used)}
        return _split_logs(rec, state, b)

    def actuation(self, v: Variations) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each loop's actuators (B,): delay in physics steps (int32), steering rate rad/s (inf:
        none) and motor time constant s; ``sim``'s values where ``v`` does not give them."""
        sim, env = self.env.sim, self.env
        delays = v.column("command_delay", sim.command_delay)
        if np.any(delays > sim.max_command_delay + 1e-12):
            i = int(np.argmax(delays > sim.max_command_delay + 1e-12))
            raise ValueError(
                f"command_delay[{i}]={delays[i]:g} s exceeds sim.max_command_delay={sim.max_command_delay} s "
                f"(raise it: it sets the length of the actuators' delay line)"
            )
        steps = np.array([env.whole_steps(d, f"command_delay[{i}]") for i, d in enumerate(delays)], np.int32)
        rate = v.column("steer_rate", math.inf if sim.steer_rate is None else sim.steer_rate).astype(np.float32)
        return steps, rate, v.column("speed_time_constant", sim.speed_time_constant).astype(np.float32)

    def mocap_params(self, v: Variations | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each loop's motion capture (B,), or the MocapConfig's (scalars) for ``v=None``: delay in
        physics steps (int32), physics steps per frame (float32, at least 1: no faster than the
        physics) and the chance of losing a frame; the config's values where ``v`` does not give them."""
        cfg, env = self.mocap, self.env
        dt = env.scene.physics.timestep
        rate = math.inf if cfg.rate is None else cfg.rate
        if v is None:
            delays, rates, drops = np.array([cfg.delay]), np.array([rate]), np.array([cfg.drop_probability])
        else:
            delays = v.column("observation_delay", cfg.delay)
            rates = v.column("observation_rate", rate)
            drops = v.column("drop_probability", cfg.drop_probability)
        for name, bad, limit in (
            ("observation_delay", delays > cfg.max_delay + 1e-12, f"exceeds mocap.max_delay={cfg.max_delay} s"),
            ("observation_rate", rates < cfg.min_rate, f"is below mocap.min_rate={cfg.min_rate} Hz"),
        ):
            if np.any(bad):
                i = int(np.argmax(bad))
                value = (delays if name == "observation_delay" else rates)[i]
                raise ValueError(f"{name}[{i}]={value:g} {limit} (raise it: it sets the pose trail's length)")
        steps = np.array([env.whole_steps(d, f"observation_delay[{i}]") for i, d in enumerate(delays)])
        frame = np.maximum(1.0 / (rates * dt), 1.0)
        out = (steps.astype(np.int32), frame.astype(np.float32), drops.astype(np.float32))
        return tuple(x[0] for x in out) if v is None else out

    def _loop(self, run_chunk, state, limit, progress, stop=None):
        records, taken = [], 0
        while taken < limit:
            state, rec = run_chunk(state)
            rec = jax.tree_util.tree_map(np.asarray, rec)
            records.append(rec)
            taken += self.chunk
            if progress is not None:
                progress(self.chunk)
            if np.all(rec.done[-1]) or (stop is not None and stop()):
                break
        rec = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *records)
        return jax.tree_util.tree_map(np.asarray, state), rec


def default_max_time(reference: Reference, speed: float) -> float:
    """A loop's default time limit, s: twice the reference's length at ``speed`` (m/s, at least
    0.05) plus 5 s."""
    return 2.0 * float(reference.length) / max(float(speed), 0.05) + 5.0


def _references(reference, loops: int | None) -> list[Reference]:
    """``reference`` as a list of :class:`Reference`: one for a single loop, ``loops`` for a batch (a
    single reference or path is shared by every loop)."""
    as_ref = lambda r: r if isinstance(r, Reference) else Reference.from_points(r)
    if isinstance(reference, Reference) or _is_points(reference):
        return [as_ref(reference)] * (loops or 1)
    if not isinstance(reference, (list, tuple)):
        raise ValueError(
            f"reference must be a Reference, path points (N, 2|3) or a sequence of them, got {type(reference).__name__}"
        )
    refs = [as_ref(r) for r in reference]
    if loops is None or len(refs) != loops:
        raise ValueError(
            f"{len(refs)} references given; a sequence of references needs a batched run with "
            f"one loop per reference ({loops or 'a single loop'} here)"
        )
    sizes = {r.points.shape for r in refs}
    if len(sizes) > 1:
        raise ValueError(
            f"the references of one batch must have one size (Reference.from_points(size=...)), got {sizes}"
        )
    return refs


def _is_points(x) -> bool:
    """Whether ``x`` reads as one path's points (a 2-D numeric array), not as a sequence of paths."""
    try:
        return np.asarray(x, dtype=np.float64).ndim == 2
    except (TypeError, ValueError):
        return False


def _committed(tree):
    """``tree`` committed to one device, as a jitted chunk's outputs are: ``init`` mixes committed
    and uncommitted arrays, and jit compiles a second program for a different mix (measured: the
    first two chunks of a loop compiled twice)."""
    for leaf in jax.tree_util.tree_leaves(tree):
        if isinstance(leaf, jax.Array) and leaf.committed:
            return jax.device_put(tree, leaf.sharding)
    return jax.device_put(tree, jax.local_devices()[0])


def command_hold(mpc_dt: float, sim_dt: float) -> int:
    """Control periods each MPC command is held for: ``mpc.control_dt / sim.control_dt``, a whole
    number (an MPC slower than the loop, such as the MJX oracle on a CPU, replans less often). An MPC
    period at or below the loop's gives 1 (a call every period)."""
    ratio = mpc_dt / sim_dt
    if ratio <= 1.0 + 1e-6:
        return 1
    hold = whole_ratio(mpc_dt, sim_dt)
    if hold is None:
        raise ConfigError(f"mpc.control_dt={mpc_dt} s must be a whole multiple of sim.control_dt={sim_dt} s")
    return hold


def _passed_goal(reference: Reference, progress, block_xy, tolerance: float):
    """True once the block has gone more than ``tolerance`` past the goal along the path's final
    heading while the MPC's progress is on the last segment: a pusher cannot back up to the goal, so
    driving on to the time limit would only add distance to the path tracking error."""
    beyond = jnp.dot(block_xy - reference.goal[:2], reference.goal_direction)
    return (progress >= reference.s[-2]) & (beyond > tolerance)


def _moved(before, after):
    """The larger distance (m) that the car's and the block's centres moved between two observations."""
    car = jnp.linalg.norm(after.car[:2] - before.car[:2])
    return jnp.maximum(car, jnp.linalg.norm(after.block[:2] - before.block[:2]))


def _time_major(out):
    state, rec = out
    return state, jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), rec)


def _split_logs(rec: Record, final: LoopState, count: int | None) -> list[dict]:
    """Per-loop logs, each cut after its last period; ``count`` loops of a batch (None: one loop)."""
    logs = []
    batched = count is not None
    for i in range(count if batched else 1):
        pick = (lambda x, i=i: x[:, i]) if batched else (lambda x: x)
        done = pick(rec.done)
        end = int(np.argmax(done)) + 1 if done.any() else len(done)
        lost = int(final.env.lost[i] if batched else final.env.lost)
        overshot = bool(final.overshot[i] if batched else final.overshot)
        stalled = bool(final.stalled[i] if batched else final.stalled)
        success = bool(final.success[i] if batched else final.success)
        logs.append(
            {
                "car": pick(rec.car)[:end],
                "block": pick(rec.block)[:end],
                "observed": pick(rec.observed)[:end],
                "slide": pick(rec.slide)[:end],
                "contact": pick(rec.contact)[:end],
                "command": pick(rec.command)[:end],
                "best_cost": pick(rec.best_cost)[:end],
                "stopped": pick(rec.stopped)[:end],
                **({} if rec.estimate is None else {"estimate": pick(rec.estimate)[:end]}),
                "success": success,
                "lost": lost,
                "lost_reason": _end_reason(success, lost, overshot, bool(done.any()), stalled),
                "steps": end,
                "finished": bool(done.any()),
                "final_state": jax.tree_util.tree_map(lambda x, i=i: x[i], final.env) if batched else final.env,
            }
        )
    return logs


def _end_reason(success: bool, lost: int, overshot: bool, finished: bool, stalled: bool = False) -> str:
    """Why a loop ended: "none" at the goal, else the simulator's lost reason, :data:`OVERSHOT`,
    :data:`STOPPED_OFF_GOAL` (landing: at rest at the end, outside the tolerance), :data:`TIME_LIMIT`
    (block kept but the goal not reached in time) or :data:`UNFINISHED`."""
    if lost or success:
        return LOST_REASONS[lost]  # "none" at the goal
    if overshot:
        return OVERSHOT
    if stalled:
        return STOPPED_OFF_GOAL
    return TIME_LIMIT if finished else UNFINISHED


def score(log: dict, path: np.ndarray, tolerance: float = 0.03) -> dict:
    """Thesis metrics of one log (see :mod:`pushjax.metrics`) and :func:`log_fields`."""
    m = metrics.episode_metrics(log["block"][:, :2], log["slide"], path, log["lost"] != 0, tolerance)
    m.update(log_fields(log))
    return m


def log_fields(log: dict) -> dict:
    """What :func:`score` adds to the metrics from the log itself: its length, why it ended, whether the
    loop judged the goal reached, and how many of its commands the MPC stopped."""
    return {
        "steps": log["steps"],
        "lost_reason": log["lost_reason"],
        "reached_goal": log["success"],
        "stopped_commands": int(np.sum(log["stopped"])),
    }
