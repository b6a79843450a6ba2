"""Sampling model predictive control for pushing: thousands of (speed, steer) sequences per jitted call.

    mpc = MPC(MPCConfig(scheme="mppi"), model, params, scene)
    state = mpc.init()
    command, state, info = mpc.step(state, history, reference)   # one jitted call, never recompiles

or, in functional form (the state knows the controller that made it):

    state = pushjax.mpc.init(MPCConfig(), model, params, scene)
    command, state, info = pushjax.mpc.step(state, history, reference)

Each step consumes the state passed in (``donate_state``, on by default: its buffers hold the new
state, which on a GPU keeps the step's CUDA graph pointed at the same memory); keep the returned one.

Candidates ``(K, H, 2)`` come from the original work's fixed lattice library (steering levels x
constant-steer blocks, optionally pruned by dispersion), from Gaussian samples around the warm-started
plan weighted by MPPI (counter-based, :mod:`pushjax.noise`), or from CEM iterations. Every candidate is
rolled out through the model with ``vmap``; the model's history is encoded once (``model.init``) and
shared by all K. On a GPU the stable model's candidates are drawn, rolled out and scored in one fused
kernel instead (:mod:`pushjax.models.stable_kernel`, ``fused_kernel``); on a CPU in one XLA loop over
the horizon with polynomial trigonometry (:mod:`pushjax.models.stable_loop`).

Cost (thesis eq. 4.6), summed over the horizon: ``|p_block - p_ref|`` weighted by ``Q = diag(q_x, q_y,
q_theta)`` (default diag(1, 1, 0)) plus ``w_slide * |slide|``, the block's offset along the bumper;
optional terminal, smoothness and obstacle terms. ``p_ref`` is the lookahead waypoint ``lookahead``
m ahead of the block's progress along the reference (``reference_mode="lookahead"``, the thesis), or
one waypoint per horizon step, where the block would be at the nominal speed (``"timed"``, default:
it tracks a semicircle of 3 m with a third of the thesis' error in the kinematic model).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pushjax import fastmath, noise, se2
from pushjax.config import ConfigError, Validated, param, whole_ratio
from pushjax.models import stable_kernel, stable_loop
from pushjax.models.base import History, PushModel
from pushjax.paths import Reference


MAX_LATTICE = 1 << 20  # sequences in a lattice library, as for mpc.samples


@dataclasses.dataclass(frozen=True)
class MPCConfig(Validated):
    """Controller settings; defaults follow the original work's controller where it had one."""

    scheme: str = param("mppi", choices=("lattice", "mppi", "cem"))
    samples: int = param(1024, lo=1, hi=1 << 20, doc="K for mppi and cem (lattice: the library size)")
    horizon: int = param(12, lo=1, hi=1000, doc="H, horizon steps")
    step_dt: float = param(0.12, lo=1e-3, hi=2.0, doc="s per horizon step, a whole number of model steps (original: 0.125)")
    control_dt: float = param(0.02, lo=1e-3, hi=2.0, doc="s between calls (warm starts shift by this); in a closed "
                              "loop a whole multiple of sim.control_dt holds each command that long")
    speed: float = param(0.5, lo=0.0, hi=10.0, doc="nominal speed, m/s (lattice: the speed of every sequence)")
    speed_min: float = param(0.0, lo=-10.0, hi=10.0, doc="m/s")
    speed_max: float = param(1.0, lo=0.0, hi=10.0, doc="m/s")
    speed_std: float = param(0.0, lo=0.0, hi=5.0, doc="mppi/cem speed noise, m/s (0 = fixed speed)")
    steer_set: str = param("car", choices=("car", "ellipsoid", "stable"),
                           doc="steering bounds: the car's limit, or the stable push set of the mechanics")
    max_steer: float = param(0.38, lo=0.0, hi=1.2, lo_open=True, doc="rad, for steer_set='car'")
    steer_std: float = param(0.12, lo=0.0, hi=2.0, doc="mppi/cem steering noise, rad")
    temperature: float = param(0.05, lo=0.0, lo_open=True, doc="mppi: lambda, in units of the cost's spread")
    cem_iterations: int = param(3, lo=1, hi=50)
    cem_elites: int = param(64, lo=1)
    steer_levels: int = param(9, lo=1, hi=101, doc="lattice: steering values in [-max, max]")
    lattice_blocks: int = param(3, lo=1, hi=100, doc="lattice: constant-steer blocks per sequence")
    lattice_keep: int = param(0, lo=0, doc="lattice: keep this many by dispersion (0 = all)")
    lookahead: float = param(0.6, lo=0.0, hi=10.0, doc="m")
    reference_mode: str = param("timed", choices=("lookahead", "timed"), doc="lookahead: the thesis' single waypoint")
    extend_reference: bool = param(True, doc="waypoints past the path's end continue along the goal's "
                                   "heading (False: they stop at the goal, as in the thesis)")
    q_x: float = param(1.0, lo=0.0)
    q_y: float = param(1.0, lo=0.0)
    q_theta: float = param(0.0, lo=0.0)
    w_slide: float = param(1.0, lo=0.0, doc="weight of |slide| (m) along the bumper")
    w_terminal: float = param(0.0, lo=0.0, doc="extra weight on the last step's tracking error")
    w_smooth: float = param(0.0, lo=0.0, doc="weight of |steer change| between horizon steps")
    w_obstacle: float = param(10.0, lo=0.0, doc="cost per horizon step with block or car centre in an occupied cell")
    seed: int = param(0, lo=0, hi=2**32 - 1, doc="random seed (32 bits: larger seeds would collide)")
    shard_candidates: bool = param(False, doc="split the K candidates over all local devices (K must divide evenly)")
    fused_kernel: str = param("auto", choices=("auto", "off", "bf16", "tf32", "ieee"),
                              doc="fused GPU kernels. auto: on a GPU the stable model's rollouts and cost run as "
                                  "one exact float32 kernel, the LSTM stays on XLA; on a CPU the stable model's "
                                  "run as one XLA loop over the horizon (pushjax.models.stable_loop). bf16, tf32, "
                                  "ieee: the LSTM's rollout kernel in that precision too (H100: bf16 halves its "
                                  "time; tf32 and ieee are slower than XLA). off: vectorised XLA only. Off GPUs "
                                  "explicit modes run the kernels in Pallas' interpreter (slow, for tests)")
    command_on_host: bool = param(False, doc="the step writes the command (2,) into pinned host memory, so reading it "
                                              "on the host is cheap (H100: 0.13 ms against 0.8 ms from device memory)")
    donate_state: bool = param(True, doc="the step reuses the buffers of the state passed in for the state it "
                                          "returns, so the state passed in is consumed: keep using the returned "
                                          "one (a consumed state gets a clear error). On a GPU this saves re-pointing "
                                          "the step's CUDA graph at new buffers every call; false keeps every state "
                                          "usable")
    pinned_observation: bool = param(False, doc="a host (NumPy) history is put in pinned host memory and copied to "
                                               "the device inside the step, instead of by a transfer call of its own "
                                               "(where the device offers pinned host memory)")
    stream_history: bool = param(False, doc="carry the model's encoded history between calls and feed only the "
                                             "newest row (LSTM: one cell per call, not the window; each call "
                                             "must see the history one control period after the last)")
    oracle_timestep: Optional[float] = param(None, lo=1e-5, hi=0.05,
                                             doc="physics step (s) of the MJX controller's own rollouts; None: the "
                                                 "scene's. Coarser steps trade the oracle's accuracy for speed "
                                                 "(sim.control_dt must be a whole multiple of it)")

    def _check(self):
        if self.speed_min > self.speed_max:
            raise ConfigError(f"speed_min={self.speed_min} exceeds speed_max={self.speed_max}")
        if not self.speed_min <= self.speed <= self.speed_max:
            raise ConfigError(f"speed={self.speed} must lie in [speed_min, speed_max] = "
                              f"[{self.speed_min}, {self.speed_max}]")
        if self.scheme == "lattice" and self.horizon % self.lattice_blocks:
            raise ConfigError(f"horizon={self.horizon} must be a multiple of lattice_blocks={self.lattice_blocks}")
        if self.scheme == "lattice" and self.steer_levels ** self.lattice_blocks > MAX_LATTICE:
            raise ConfigError(f"steer_levels={self.steer_levels} ** lattice_blocks={self.lattice_blocks} = "
                              f"{float(self.steer_levels) ** self.lattice_blocks:.3g} sequences; at most {MAX_LATTICE:,} "
                              f"(the cap of mpc.samples)")
        if self.scheme == "cem" and self.cem_elites > self.samples:
            raise ConfigError(f"cem_elites={self.cem_elites} exceeds samples={self.samples}")


class MPCState(struct.PyTreeNode):
    """What the controller carries between calls."""

    nominal: jax.Array   # (H, 2) warm-start plan
    key: jax.Array       # PRNG key
    progress: jax.Array  # () m along the reference reached so far (never decreases)
    model_carry: Any = None  # stream_history: the model's carry of the last call (None: encode afresh)
    # The MPC that made this state (static: part of the tree's structure, so never traced), for step().
    controller: Any = struct.field(pytree_node=False, default=None)


class ObstacleMap(struct.PyTreeNode):
    """Occupied cells for the obstacle cost: ``occupied (rows, cols)`` float (1 = occupied), row 0 at
    the bottom; ``origin (2,)`` m of the lower-left corner; ``resolution`` m per cell. Outside = free.
    Build it with :meth:`from_grid`, which checks and converts its inputs."""

    occupied: jax.Array
    origin: jax.Array
    resolution: jax.Array

    @classmethod
    def from_grid(cls, grid) -> "ObstacleMap":
        """From a :class:`pushjax.planning.occupancy.OccupancyMap`."""
        return cls(occupied=jnp.asarray(grid.occupied, jnp.float32), origin=jnp.asarray(grid.origin, jnp.float32),
                   resolution=jnp.asarray(grid.resolution, jnp.float32))

    def lookup(self, xy):
        """1.0 where points ``xy (..., 2)`` fall in an occupied cell, else 0.0."""
        ij = jnp.floor((xy - self.origin) / self.resolution).astype(jnp.int32)
        rows, cols = self.occupied.shape
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < cols) & (ij[..., 1] >= 0) & (ij[..., 1] < rows)
        value = self.occupied[jnp.clip(ij[..., 1], 0, rows - 1), jnp.clip(ij[..., 0], 0, cols - 1)]
        return jnp.where(inside, value, 0.0)


class MPCInfo(struct.PyTreeNode):
    best_cost: jax.Array       # ()
    num_valid: jax.Array       # () candidates with finite cost (cem: of the final mean and warm start)
    stopped: jax.Array         # () bool: no finite rollout, so the command is a stop
    waypoint: jax.Array        # (3,) lookahead waypoint (first horizon step's reference)
    predicted_block: jax.Array  # (H, 3) best candidate's block poses in the world
    predicted_car: jax.Array   # (H, 3) best candidate's car poses
    plan: jax.Array            # (H, 2) the plan sent: best (lattice; cem: the better of the final mean
    #                            and the warm start) or MPPI-weighted control sequence
    progress: jax.Array        # () m along the reference


def steer_bounds(config: MPCConfig, scene=None) -> tuple[float, float]:
    """(min, max) steering in rad: ``max_steer``, capped by ``scene``'s car limit where a scene is
    given (planning beyond what the car can steer wastes candidates), or the stable push set."""
    if config.steer_set == "car":
        lim = config.max_steer if scene is None else min(config.max_steer, scene.car.max_steer)
        return -lim, lim
    from pushjax import mechanics
    from pushjax.sim.scene import SceneConfig

    scene = scene or SceneConfig()
    out = mechanics.stable_push_set(scene.friction_block_bumper, scene.block_side,
                                    scene.car.rear_to_origin + scene.bumper_offset, scene.car.wheelbase,
                                    bumper_length=scene.bumper_length)[config.steer_set]
    lo, hi = float(out["delta_min"]), float(out["delta_max"])
    lim = scene.car.max_steer
    return max(lo, -lim), min(hi, lim)


def lattice_library(config: MPCConfig, bounds, dt_speed=None) -> np.ndarray:
    """The original work's library: ``steer_levels ** lattice_blocks`` constant-steer-block sequences
    at ``config.speed``, plus a stop sequence; pruned to ``lattice_keep`` by dispersion. (K, H, 2)."""
    import itertools

    levels = np.linspace(bounds[0], bounds[1], config.steer_levels)
    if config.steer_levels == 1:  # one level: drive straight (or as near as the bounds allow)
        levels = np.array([np.clip(0.0, bounds[0], bounds[1])])
    block = config.horizon // config.lattice_blocks
    seqs = [np.repeat(np.array(c), block) for c in itertools.product(levels, repeat=config.lattice_blocks)]
    steer = np.array(seqs)
    lib = np.stack([np.full_like(steer, config.speed), steer], axis=-1)
    if config.lattice_keep and config.lattice_keep < len(lib):
        lib = lib[_disperse(lib, config, config.lattice_keep)]
    stop = np.zeros((1, config.horizon, 2))
    return np.concatenate([lib, stop]).astype(np.float32)


def _disperse(lib: np.ndarray, config: MPCConfig, keep: int) -> np.ndarray:
    """Greedy farthest-point selection on the sequences' car paths (bicycle model)."""
    from pushjax import car as car_lib

    paths = np.asarray(car_lib.rollout(jnp.zeros(3), jnp.asarray(lib), config.step_dt))[..., :2].reshape(len(lib), -1)
    chosen = [int(np.argmin(np.abs(lib[:, :, 1]).sum(1)))]  # start from the straightest
    d = np.linalg.norm(paths - paths[chosen[0]], axis=1)
    while len(chosen) < keep:
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(paths - paths[i], axis=1))
    return np.array(sorted(chosen))


_HISTORY_FIELDS = (("block_rel", 2, 3), ("control", 2, 2), ("car", 1, 3))  # (name, ndim, last axis)


def check_model_params(model: PushModel, params) -> None:
    """Raises ValueError at construction when a learned model gets no params or params of another
    tree or shape (they would otherwise fail deep inside the first jitted step)."""
    from pushjax.models import checkpoint, registry

    if model.name not in registry.LEARNED:
        return
    if params is None:
        raise ValueError(f"the {model.name} model needs its params (from init_params, fit, or "
                         f"pushjax.models.checkpoint.load)")
    if isinstance(params, dict) and "fused" in params:  # a rollout kernel set up by fused_params
        params = {k: v for k, v in params.items() if k != "fused"}
    checkpoint.check_params("MPC", model, params, against="the model's config")


def check_history(history: History) -> None:
    """Raises ValueError before any device work if a concrete history is malformed: wrong shapes,
    or NaN / inf in host (NumPy) fields. Fields already on the device are checked for shape only:
    checking their values would copy them to the host at every call. Non-finite device values make
    every rollout non-finite, so the step stops the car (``info.stopped``)."""
    if not isinstance(history, History):
        raise ValueError(f"the observation must be a pushjax.models.base.History (History.from_arrays builds one "
                         f"from arrays), got {type(history).__name__}")
    for name, ndim, want in _HISTORY_FIELDS:  # runs at every call: kept lean
        value = getattr(history, name)
        if isinstance(value, jax.core.Tracer):
            return
        if isinstance(value, (list, tuple)):
            raise ValueError(f"observation field {name} is a {type(value).__name__}; build the history with "
                             f"History.from_arrays, which takes lists")
        shape = tuple(np.shape(value))
        if len(shape) != ndim or shape[-1] != want:
            raise ValueError(f"observation field {name} has shape {shape}; expected "
                             f"{'(3,)' if name == 'car' else f'(N, {want})'}")
        if isinstance(value, jax.Array):
            continue
        if not (isinstance(value, np.ndarray) and value.dtype.kind == "f"):
            value = np.asarray(value, np.float64)
        if not np.isfinite(value).all():
            raise ValueError(f"observation field {name} holds NaN or inf")
    rows, controls = np.shape(history.block_rel)[0], np.shape(history.control)[0]
    if rows < 1 or controls != rows:
        raise ValueError(f"observation has {rows} pose rows and {controls} control rows; expected the same "
                         f"number, at least one (History.from_arrays pads them)")
    length = history.length
    if not isinstance(length, (jax.Array, jax.core.Tracer)):
        value = np.asarray(length)
        if value.shape != () or value.dtype.kind not in "iuf" or not np.isfinite(value) or value != np.floor(value):
            raise ValueError(f"observation length={length!r} must be a whole number of valid rows")
        n = int(value)
        if not 1 <= n <= rows:
            raise ValueError(f"observation length={n} must count the valid rows, 1 to {rows}: a history "
                             f"without a current pose cannot be controlled")


def check_not_consumed(state: MPCState) -> None:
    """Raises ValueError if ``state``'s buffers were donated to an earlier step (``donate_state``)."""
    for leaf in jax.tree_util.tree_leaves(state):
        if isinstance(leaf, jax.Array) and not isinstance(leaf, jax.core.Tracer) and leaf.is_deleted():
            raise ValueError("this MPCState was consumed by an earlier mpc.step (mpc.donate_state=true reuses its "
                             "buffers): pass the state that step returned, or set mpc.donate_state=false to keep "
                             "every state usable")


def check_reference(reference: Reference) -> None:
    """Raises ValueError if a :class:`Reference` (one built by hand, not by ``from_points``) has
    points other than ``(M >= 2, 3)``, arc lengths other than ``(M,)``, or non-finite or non-positive
    length. Its values are read from the device, so :meth:`MPC.step` checks each new Reference once."""
    shape, s_shape = tuple(np.shape(reference.points)), tuple(np.shape(reference.s))
    if len(shape) != 2 or shape[1] != 3 or shape[0] < 2:
        raise ValueError(f"reference points have shape {shape}; expected (M, 3) with at least two points "
                         f"(Reference.from_points builds them)")
    if s_shape != shape[:1] or np.shape(reference.length) != ():
        raise ValueError(f"reference arc lengths have shape {s_shape} and its length {np.shape(reference.length)}; "
                         f"expected ({shape[0]},) and ()")
    if any(isinstance(v, jax.core.Tracer) for v in (reference.points, reference.s, reference.length)):
        return
    points, s, length = (np.asarray(v, np.float64) for v in (reference.points, reference.s, reference.length))
    if not (np.isfinite(points).all() and np.isfinite(s).all() and np.isfinite(length)):
        raise ValueError("reference holds NaN or inf")
    if not length > 0 or np.any(np.diff(s) <= 0):
        raise ValueError(f"reference has length {float(length):g} m and arc lengths that do not increase: "
                         f"it must be a path of positive length (Reference.from_points builds one)")


def init(config: MPCConfig, model: PushModel, params: Any = None, scene=None,
         obstacles: Optional["ObstacleMap"] = None, *, key: Optional[jax.Array] = None,
         history: Optional[History] = None) -> MPCState:
    """Functional form of ``MPC(config, model, params, scene, obstacles).init(key, history)``: the first
    state of a new controller, which the state carries (``state.controller``) for :func:`step`. Build
    it once: each call compiles a new controller; its steps never recompile."""
    return MPC(config, model, params, scene, obstacles).init(key, history)


def step(state: MPCState, observation: History, reference, params=None):
    """Functional form of ``state.controller.step(state, observation, reference)``: ``(command (2,) =
    (speed m/s, steer rad), new state, info)``; ``reference`` is a :class:`Reference` or path points."""
    if not isinstance(state, MPCState) or not isinstance(state.controller, MPC):
        raise ValueError("pushjax.mpc.step needs a state made by pushjax.mpc.init or MPC.init (and then "
                         "returned by step), which carries its controller")
    return state.controller.step(state, observation, reference, params)


def pinned_host_shardings():
    """(device, pinned host) shardings of the first local device, or None where it has no pinned
    host memory."""
    from jax.sharding import SingleDeviceSharding

    dev = jax.local_devices()[0]
    if "pinned_host" not in {m.kind for m in dev.addressable_memories()}:
        return None
    return SingleDeviceSharding(dev), SingleDeviceSharding(dev, memory_kind="pinned_host")


def pack_history(history: History) -> np.ndarray:
    """A host-side History of N rows as one float32 vector ``(5 N + 4,)``: rows, controls, car, length."""
    return np.concatenate([np.asarray(history.block_rel, np.float32).ravel(),
                           np.asarray(history.control, np.float32).ravel(),
                           np.asarray(history.car, np.float32).ravel(),
                           np.asarray(history.length, np.float32).reshape(1)])


def unpack_history(packed) -> History:
    """Inverse of :func:`pack_history` (traceable: N follows from the static size)."""
    n = (packed.shape[0] - 4) // 5
    return History(block_rel=packed[:3 * n].reshape(n, 3), control=packed[3 * n:5 * n].reshape(n, 2),
                   car=packed[5 * n:5 * n + 3], length=packed[-1].astype(jnp.int32))


class MPC:
    """Sampling MPC over any :class:`~pushjax.models.base.PushModel`."""

    def __init__(self, config: MPCConfig, model: PushModel, params: Any = None, scene=None,
                 obstacles: Optional[ObstacleMap] = None):
        repeat = whole_ratio(config.step_dt, model.dt)
        if repeat is None:
            raise ConfigError(f"mpc.step_dt={config.step_dt} must be a whole multiple of the model's "
                              f"dt={model.dt} s")
        self.config, self.model = config, model
        check_model_params(model, params)
        self.params = self.prepare_params(params)
        self.obstacles = obstacles
        self.repeat = repeat
        self.bounds = steer_bounds(config, scene)
        self.library = (jnp.asarray(lattice_library(config, self.bounds))
                        if config.scheme == "lattice" else None)
        self._candidate_sharding = None
        if config.shard_candidates and jax.local_device_count() > 1:
            from jax.sharding import Mesh, NamedSharding, PartitionSpec

            n = jax.local_device_count()
            if self.num_candidates % n:
                raise ConfigError(f"mpc.samples={self.num_candidates} candidates do not split evenly over {n} devices")
            mesh = Mesh(np.asarray(jax.local_devices()), ("k",))
            self._candidate_sharding = NamedSharding(mesh, PartitionSpec("k"))
        fusable = (model.fused_cost and config.fused_kernel != "off" and self._candidate_sharding is None
                   and (obstacles is None or config.w_obstacle == 0))
        # The stable model's rollouts and cost in one pass: GPU kernels, or an XLA loop on a CPU.
        self._fused_cost = fusable and (config.fused_kernel != "auto" or jax.default_backend() == "gpu")
        self._loop_cost = fusable and config.fused_kernel == "auto" and jax.default_backend() == "cpu"
        self._step = jax.jit(self._step_impl, donate_argnums=self._donate)
        self._step_packed = self._jit_packed_step()
        self._host_memory_unproven = config.command_on_host or config.pinned_observation
        self._checked_reference = None  # the last Reference that check_reference passed

    @property
    def _donate(self) -> tuple[int, ...]:
        """``donate_argnums`` of the jitted steps: the state (argument 1) where ``donate_state``."""
        return (1,) if self.config.donate_state else ()

    @property
    def _single_device_host_output(self) -> bool:
        """``command_on_host`` applies: one device holds the whole step (no split candidates)."""
        return self.config.command_on_host and self._candidate_sharding is None

    def _jit_packed_step(self):
        """The jitted step for host histories; with ``command_on_host`` its command output lives in
        pinned host memory (where the device offers it), the state and info on the device; with
        ``pinned_observation`` its packed history arrives there."""
        shardings = None if self._candidate_sharding is not None else pinned_host_shardings()
        self._observation_sharding = shardings if self.config.pinned_observation and shardings else None
        if self._single_device_host_output and shardings is not None:
            on_dev, on_host = shardings
            return jax.jit(self._step_packed_impl, donate_argnums=self._donate,
                           out_shardings=(on_host, on_dev, on_dev))
        return jax.jit(self._step_packed_impl, donate_argnums=self._donate)

    def prepare_params(self, params):
        """``params`` with the model's fused rollout kernel set up, as ``fused_kernel`` asks."""
        mode = self.config.fused_kernel
        if mode in ("off", "auto") or params is None:
            return params
        return self.model.fused_params(params, mode)

    @property
    def num_candidates(self) -> int:
        return int(self.library.shape[0] + 1) if self.library is not None else self.config.samples

    @property
    def streaming(self) -> bool:
        """Whether calls carry the model's encoded history (``stream_history`` and a model that streams)."""
        return self.config.stream_history and self.model.streams

    def init(self, key: Optional[jax.Array] = None, history: Optional[History] = None, params=None) -> MPCState:
        """A fresh state. When streaming, ``history`` (the first call's) encodes the carry now, so
        every call, the first included, runs the same program (as in a scan); without it the
        first call encodes its whole window and later calls compile once more."""
        c = self.config
        nominal = jnp.tile(jnp.array([c.speed, 0.0], jnp.float32), (c.horizon, 1))
        key = jax.random.PRNGKey(c.seed) if key is None else key
        carry = None
        if self.streaming and history is not None:
            prev = history.replace(block_rel=jnp.roll(jnp.asarray(history.block_rel), 1, axis=0),
                                   control=jnp.roll(jnp.asarray(history.control), 1, axis=0),
                                   length=jnp.maximum(jnp.asarray(history.length) - 1, 1))
            carry = self.model.init(self.params if params is None else params, prev)
        state = MPCState(nominal=nominal, key=key, progress=jnp.zeros((), jnp.float32), model_carry=carry,
                         controller=self)
        if c.donate_state:  # its own buffers: the first step consumes them, not the caller's key or history
            state = jax.tree_util.tree_map(lambda a: jnp.array(a, copy=True), state)
        if self._single_device_host_output or self._observation_sharding is not None:
            # Committed like the step's outputs, so the first and later calls share one program.
            state = jax.device_put(state, jax.local_devices()[0])
        return state

    # ----- pieces ----------------------------------------------------------------------------
    def clip(self, u):
        c = self.config
        return jnp.stack([jnp.clip(u[..., 0], c.speed_min, c.speed_max),
                          jnp.clip(u[..., 1], self.bounds[0], self.bounds[1])], axis=-1)

    def rollouts(self, params, carry, car_pose, controls):
        """World (car (K, H, 3), block (K, H, 3), block_rel (K, H, 3)) at the end of each horizon step."""
        fine = jnp.repeat(controls, self.repeat, axis=1)
        cars, rels = self.model.rollout_batch(params, carry, car_pose, fine)
        cars, rels = cars[:, self.repeat - 1::self.repeat], rels[:, self.repeat - 1::self.repeat]
        return cars, se2.compose(cars, rels), rels

    def waypoints(self, reference: Reference, progress):
        """(H, 3) reference poses for the horizon steps."""
        c = self.config
        if c.reference_mode == "lookahead":
            return jnp.tile(reference.at(progress + c.lookahead, extend=c.extend_reference), (c.horizon, 1))
        # One waypoint per step, where the block should be at the nominal speed (beyond the thesis).
        t = jnp.arange(1, c.horizon + 1) * c.step_dt
        return reference.at(progress + c.speed * t, extend=c.extend_reference)

    def cost(self, block, rel, controls, ref):
        """Per-candidate cost (K,) of world block poses (K, H, 3) against reference poses (H, 3)."""
        c = self.config
        err = jnp.abs(block - ref)
        err = err.at[..., 2].set(jnp.abs(se2.angle_diff(block[..., 2], ref[..., 2])))
        track = c.q_x * err[..., 0] + c.q_y * err[..., 1] + c.q_theta * err[..., 2]
        total = jnp.sum(track + c.w_slide * jnp.abs(rel[..., 1]), axis=-1)
        total = total + c.w_terminal * track[..., -1]
        total = total + c.w_smooth * jnp.sum(jnp.abs(jnp.diff(controls[..., 1], axis=-1)), axis=-1)
        return jnp.where(jnp.isfinite(total), total, jnp.inf)

    def _cost_terms(self) -> stable_kernel.CostTerms:
        c = self.config
        return stable_kernel.CostTerms(q_x=c.q_x, q_y=c.q_y, q_theta=c.q_theta, w_slide=c.w_slide,
                                       w_terminal=c.w_terminal, w_smooth=c.w_smooth)

    def shift(self, plan):
        """The plan advanced by ``control_dt`` (linear interpolation, last value held). The sample
        times are static, so this is a gather and a blend (no search on the device)."""
        c = self.config
        u = np.arange(c.horizon) + c.control_dt / c.step_dt
        lo = np.minimum(np.floor(u), c.horizon - 1).astype(np.int32)
        hi = np.minimum(lo + 1, c.horizon - 1)
        f = jnp.asarray(np.clip(u - lo, 0.0, 1.0)[:, None], jnp.float32)
        return plan[lo] * (1.0 - f) + plan[hi] * f

    def _sampling(self) -> noise.Sampling:
        c = self.config
        return noise.Sampling(speed_std=c.speed_std, steer_std=c.steer_std, speed_bounds=(c.speed_min, c.speed_max),
                              steer_bounds=tuple(self.bounds))

    def _one_rollout(self, params, carry, car_pose, controls):
        """World (car (H, 3), block (H, 3)) poses of one candidate ``controls (H, 2)``, through XLA."""
        cars, block, _ = self.rollouts(params, carry, car_pose, controls[None])
        return cars[0], block[0]

    def _best_poses(self, carry, car_pose, cands_t, i):
        """(car (H, 3), block (H, 3)) of candidate ``i`` of ``cands_t (H, 2, K)``, by the fused kernel."""
        return stable_kernel.best_rollout(car_pose, carry.block_rel, cands_t, i, self.config.step_dt,
                                          self.model.car_params)

    # ----- one call --------------------------------------------------------------------------
    def _step_impl(self, params, state: MPCState, history: History, reference: Reference):
        c = self.config
        car_pose = history.car
        block_now = se2.compose(car_pose, history.current)
        s_near = reference.nearest(block_now[:2], state.progress - 0.25, state.progress + 1.0)
        progress = jnp.where(jnp.isfinite(s_near), jnp.maximum(state.progress, s_near), state.progress)  # NaN pose: stay
        ref = self.waypoints(reference, progress)
        if self.streaming and state.model_carry is not None:
            carry = self.model.advance(params, state.model_carry, history)
        else:
            carry = self.model.init(params, history)
        key, sub = jax.random.split(state.key)

        def evaluate(controls):
            """(costs (K,), pick) where ``pick(i)`` gives candidate i's (car (H, 3), block (H, 3))."""
            if self._fused_cost:  # costs from one kernel; only the chosen candidate's poses are rebuilt
                costs = stable_kernel.rollout_cost(car_pose, carry.block_rel, controls, ref, self._cost_terms(),
                                                   c.step_dt, self.model.car_params)
                return costs, lambda i: self._best_poses(carry, car_pose, controls[i][..., None], 0)
            if self._loop_cost:
                costs = stable_loop.rollout_cost(car_pose, carry.block_rel, controls, ref, self._cost_terms(),
                                                 c.step_dt, self.model.car_params)
                return costs, lambda i: self._one_rollout(params, carry, car_pose, controls[i])
            if self._candidate_sharding is not None:
                # Each device rolls out its slice of K; XLA reduces argmin / weights across devices.
                controls = jax.lax.with_sharding_constraint(controls, self._candidate_sharding)
            cars, block, rel = self.rollouts(params, carry, car_pose, controls)
            cost = self.cost(block, rel, controls, ref)
            if self.obstacles is not None and c.w_obstacle > 0:
                hits = self.obstacles.lookup(block[..., :2]) + self.obstacles.lookup(cars[..., :2])
                cost = cost + c.w_obstacle * jnp.sum(hits, axis=-1)
            return cost, lambda i: (cars[i], block[i])

        if c.scheme == "lattice":
            cands = jnp.concatenate([self.library, state.nominal[None]], axis=0)
            costs, pick = evaluate(cands)
            best = jnp.argmin(costs)
            plan = cands[best]
        elif c.scheme == "mppi":
            seed = noise.seed_words(sub)
            if self._fused_cost:  # candidates drawn, rolled out and scored in one kernel
                costs, cands_t = stable_kernel.sample_rollout_cost(
                    car_pose, carry.block_rel, state.nominal, seed, c.samples, self._sampling(), ref,
                    self._cost_terms(), c.step_dt, self.model.car_params)
                pick = lambda i: self._best_poses(carry, car_pose, cands_t, i)  # noqa: E731
                weighted_sum = lambda w: jnp.tensordot(cands_t[:, :, :c.samples], w, axes=(2, 0))  # noqa: E731
            elif self._loop_cost:  # drawn a step at a time in the loop; drawn again where needed
                sampling = self._sampling()
                costs = stable_loop.sample_rollout_cost(car_pose, carry.block_rel, state.nominal, seed, c.samples,
                                                        sampling, ref, self._cost_terms(), c.step_dt,
                                                        self.model.car_params)
                pick = lambda i: self._one_rollout(  # noqa: E731
                    params, carry, car_pose, noise.candidate(state.nominal, seed, i, sampling, fastmath.sincos))
                weighted_sum = lambda w: noise.weighted_sum(state.nominal, seed, w, sampling, fastmath.sincos)  # noqa: E731
            else:
                cands = noise.sample(state.nominal, seed, c.samples, self._sampling())
                costs, pick = evaluate(cands)
                weighted_sum = lambda w: jnp.tensordot(w, cands, axes=(0, 0))  # noqa: E731
            best = jnp.argmin(costs)
            finite = jnp.isfinite(costs)
            spread = jnp.maximum(jnp.std(jnp.where(finite, costs, costs[best])), 1e-6)
            w = jnp.where(finite, jnp.exp(-(costs - costs[best]) / (c.temperature * spread)), 0.0)
            plan = weighted_sum(w) / jnp.maximum(w.sum(), 1e-12)
        else:  # cem
            def iteration(carry_, k):
                mean, std = carry_
                cands = self.clip(mean[None] + std[None] * jax.random.normal(k, (c.samples, c.horizon, 2)))
                cands = cands.at[0].set(mean)
                costs, _ = evaluate(cands)
                order = jnp.argsort(costs)[: c.cem_elites]
                # Only finite rollouts are elites; with none, the distribution stays as it was.
                ok = jnp.isfinite(costs[order]).astype(cands.dtype)[:, None, None]
                n = ok.sum()
                elite = cands[order]
                new_mean = jnp.sum(elite * ok, 0) / jnp.maximum(n, 1.0)
                new_std = jnp.sqrt(jnp.sum(ok * (elite - new_mean) ** 2, 0) / jnp.maximum(n, 1.0))
                return (jnp.where(n > 0, new_mean, mean), jnp.where(n > 0, jnp.maximum(new_std, 1e-3), std)), None

            std0 = jnp.tile(jnp.array([max(c.speed_std, 1e-3), c.steer_std], jnp.float32), (c.horizon, 1))
            (mean, _), _ = jax.lax.scan(iteration, (state.nominal, std0), jax.random.split(sub, c.cem_iterations))
            cands = jnp.concatenate([mean[None], state.nominal[None]], axis=0)
            costs, pick = evaluate(cands)
            best = jnp.argmin(costs)  # the mean, unless the warm start rolls out better (or only it is finite)
            plan = cands[best]
        num_valid = jnp.sum(jnp.isfinite(costs))
        stopped = num_valid == 0
        plan = jnp.where(stopped, jnp.zeros_like(plan), self.clip(plan))
        command = plan[0]
        nominal = jnp.where(stopped, jnp.tile(jnp.array([c.speed, 0.0]), (c.horizon, 1)), self.shift(plan))
        car_best, block_best = pick(best)
        info = MPCInfo(best_cost=costs[best], num_valid=num_valid, stopped=stopped, waypoint=ref[0],
                       predicted_block=block_best, predicted_car=car_best, plan=plan, progress=progress)
        return command, state.replace(nominal=nominal.astype(jnp.float32), key=key, progress=progress,
                                      model_carry=carry if self.streaming else None), info

    def step(self, state: MPCState, history: History, reference: Reference, params=None):
        """One control step: ``(command (2,) = (speed m/s, steer rad), new state, info)``. With
        ``donate_state`` (the default) ``state`` is consumed: pass the returned state to the next call."""
        check_history(history)
        if self.config.donate_state:
            check_not_consumed(state)
        if np.shape(state.nominal) != (self.config.horizon, 2):
            raise ValueError(f"state plans {np.shape(state.nominal)[0]} steps but this MPC's horizon is "
                             f"{self.config.horizon}: pass the state this MPC's init() made")
        rows = np.shape(history.block_rel)[0]
        if rows != max(1, self.model.history_size):
            raise ValueError(f"observation has {rows} rows; the {self.model.name} model reads "
                             f"{max(1, self.model.history_size)} (History.from_arrays(..., size="
                             f"model.history_size) pads or trims to that)")
        if not isinstance(reference, Reference):
            reference = Reference.from_points(reference)
        elif reference is not self._checked_reference:  # reads the device once per new Reference
            check_reference(reference)
            self._checked_reference = reference
        params = self.params if params is None else self.prepare_params(params)
        if history.sim_state is None and all(isinstance(getattr(history, f), np.ndarray)
                                             for f in ("block_rel", "control", "length", "car")):
            # A history from the host travels as one buffer: one transfer instead of four.
            packed = pack_history(history)
            if self._observation_sharding is not None:
                packed = jax.device_put(packed, self._observation_sharding[1])
            if self._host_memory_unproven:
                return self._first_host_memory_step(params, state, packed, reference)
            return self._step_packed(params, state, packed, reference)
        return self._step(params, state, history, reference)

    def _first_host_memory_step(self, params, state, packed, reference):
        """The first call with ``command_on_host`` or ``pinned_observation``: a backend that refuses
        pinned host memory gets the plain step (with a warning) instead of an error; later calls
        skip this check."""
        import warnings

        try:
            out = self._step_packed(params, state, packed, reference)
        except Exception as e:  # noqa: BLE001  (any compile refusal of the memory kind)
            warnings.warn(f"mpc.command_on_host / mpc.pinned_observation: this backend refused pinned host memory "
                          f"({type(e).__name__}: {str(e)[:200]}); the step uses device memory only")
            self._observation_sharding = None
            self._step_packed = jax.jit(self._step_packed_impl, donate_argnums=self._donate)
            out = self._step_packed(params, state, np.asarray(packed), reference)
        self._host_memory_unproven = False
        return out

    def _step_packed_impl(self, params, state, packed, reference):
        if self._observation_sharding is not None:  # pinned host memory -> the device, inside the program
            packed = jax.device_put(packed, self._observation_sharding[0])
        return self._step_impl(params, state, unpack_history(packed), reference)
