"""The controller: one jitted call per control step, built from a scheme and an evaluator.

    mpc = MPC(MPCConfig(scheme="mppi"), model, params, scene)
    state = mpc.init()
    command, state, info = mpc.step(state, history, reference)   # one jitted call, never recompiles

Each step: the block's progress along the reference, the reference pose of each horizon step
(:meth:`MPC.waypoints`) and, with ``landing``, each step's speed cap (:meth:`MPC.speed_cap`, which
caps the warm start, the candidates a scheme builds and the plan sent), the model's history
encoded once (``model.init``, or advanced by one row when streaming), then the scheme
(:mod:`pushjax.mpc.schemes`) chooses a plan from candidates that the evaluator
(:mod:`pushjax.mpc.evaluators`) rolls out and scores. The first control of the clipped plan is the
command; the plan, shifted by ``control_dt``, is the next warm start. With no
finite rollout the command is a stop (``info.stopped``).
"""

from __future__ import annotations

import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from pushjax import car as car_lib
from pushjax import mechanics, se2
from pushjax.config import ConfigError, whole_ratio
from pushjax.models.base import History, PushModel
from pushjax.mpc import adaptation, evaluators, landing, schemes
from pushjax.mpc import robust as robust_lib
from pushjax.mpc.checks import check_history, check_model_params, check_not_consumed, check_reference
from pushjax.mpc.config import MPCConfig
from pushjax.mpc.cost import CostTerms, ObstacleMap, trajectory_cost
from pushjax.mpc.observation import pack_history, pinned_host_shardings, unpack_history
from pushjax.paths import Reference
from pushjax.sim.scene import SceneConfig


class MPCState(struct.PyTreeNode):
    """What the controller carries between calls."""

    nominal: jax.Array  # (H, 2) warm-start plan: speed m/s, steer rad per horizon step
    key: jax.Array  # PRNG key
    progress: jax.Array  # () m along the reference reached so far (never decreases)
    model_carry: Any = None  # stream_history: the model's carry of the last call (None: encode afresh)
    scheme_state: Any = None  # what the scheme carries between calls (Scheme.init; None for the built-in ones)
    sent: Any = None  # (D, 2) the last D commands sent, oldest first, still in flight (command_delay > 0)
    estimate: Any = None  # mpc.adapt: the friction estimate (pushjax.mpc.adaptation.FrictionEstimate)
    # The MPC that made this state (static: part of the tree's structure, so never traced), for step().
    controller: Any = struct.field(pytree_node=False, default=None)


class MPCInfo(struct.PyTreeNode):
    """What one step found, beside its command."""

    best_cost: jax.Array  # ()
    num_valid: jax.Array  # () candidates with finite cost (cem: of the final mean and warm start)
    stopped: jax.Array  # () bool: no finite rollout, so the command is a stop
    waypoint: jax.Array  # (3,) first horizon step's reference pose
    predicted_block: jax.Array  # (H, 3) best candidate's block poses in the world
    predicted_car: jax.Array  # (H, 3) best candidate's car poses
    plan: jax.Array  # (H, 2) the plan sent: best (lattice; cem: the better of the final mean
    #                            and the warm start) or MPPI-weighted control sequence
    progress: jax.Array  # () m along the reference
    estimate: Any = None  # mpc.adapt: (2,) the block-bumper and block-ground friction estimates


def steer_bounds(config: MPCConfig, scene: SceneConfig | None = None) -> tuple[float, float]:
    """(min, max) steering in rad: ``max_steer``, capped by ``scene``'s car limit where a scene is
    given (planning beyond what the car can steer wastes candidates), or the stable push set."""
    if config.steer_set == "car":
        lim = config.max_steer if scene is None else min(config.max_steer, scene.car.max_steer)
        return -lim, lim
    scene = scene or SceneConfig()
    out = mechanics.stable_push_set(
        scene.friction_block_bumper,
        scene.block_side,
        scene.car.rear_to_origin + scene.bumper_offset,
        scene.car.wheelbase,
        bumper_length=scene.bumper_length,
    )[config.steer_set]
    lo, hi = float(out["delta_min"]), float(out["delta_max"])
    lim = scene.car.max_steer
    return max(lo, -lim), min(hi, lim)


class MPC:
    """Sampling MPC over any :class:`~pushjax.models.base.PushModel`.

    ``config``: :class:`~pushjax.mpc.MPCConfig`; ``params``: the model's (None for the stable and
    MJX models); ``scene``: the :class:`~pushjax.sim.scene.SceneConfig` whose car and mechanics bound
    the steering; ``obstacles``: an :class:`~pushjax.mpc.ObstacleMap` for the obstacle term.
    ``scheme`` (a :class:`~pushjax.mpc.schemes.Scheme`) chooses each step's plan; ``evaluator``
    (an :class:`~pushjax.mpc.evaluators.Evaluator` class, which each step instantiates with what
    its rollouts share) rolls out and scores the candidates.
    """

    def __init__(
        self,
        config: MPCConfig,
        model: PushModel,
        params: Any = None,
        scene=None,
        obstacles: ObstacleMap | None = None,
    ):
        repeat = whole_ratio(config.step_dt, model.dt)
        if repeat is None:
            raise ConfigError(f"mpc.step_dt={config.step_dt} must be a whole multiple of the model's dt={model.dt} s")
        self.config, self.model = config, model
        check_model_params(model, params)
        self.params = self.prepare_params(params)
        self.obstacles = obstacles
        self.repeat = repeat
        self.bounds = steer_bounds(config, scene)
        self.cost_terms = CostTerms.from_config(config.cost)
        self.scheme = schemes.get(config.scheme)(config, self.bounds)
        self.candidate_sharding = None
        if config.shard_candidates and jax.local_device_count() > 1:
            n = jax.local_device_count()
            if self.num_candidates % n:
                raise ConfigError(f"mpc.samples={self.num_candidates} candidates do not split evenly over {n} devices")
            mesh = Mesh(np.asarray(jax.local_devices()), ("k",))
            self.candidate_sharding = NamedSharding(mesh, PartitionSpec("k"))
        self._setup_robust_and_adapt()
        self.evaluator = evaluators.select(self)
        self.in_flight = in_flight_durations(config.command_delay, config.control_dt)
        self._step = jax.jit(self._step_impl, donate_argnums=self._donate)
        self._step_packed = self._jit_packed_step()
        self._host_memory_unproven = config.command_on_host or config.pinned_observation
        self._checked_reference = None  # the last Reference that check_reference passed

    def _setup_robust_and_adapt(self) -> None:
        """The physics the adaptive option estimates for this model (``adapted``) and the robust
        option's fixed worlds (``_robust_physics``, ``_robust_slip``); ConfigError where they cannot apply."""
        c, model = self.config, self.model
        self.adapted = ()
        if c.adapt.enabled:
            self.adapted = tuple(n for n in adaptation.ESTIMATED if n in model.physics)
            if not self.adapted or not hasattr(model, "slide_rate"):
                raise ConfigError(
                    f"mpc.adapt.enabled: the {model.name} model takes no friction to adapt "
                    f"(it has physics = {model.physics}); the stable model does"
                )
        c.robust.check_model(model, self.adapted)
        if c.robust.enabled:
            fixed = tuple(n for n in c.robust.sampled(model) if n not in self.adapted)
            self._robust_physics = robust_lib.physics_samples(c.robust, fixed)
            self._robust_slip = robust_lib.slip_scenarios(c.robust)
            # Strata of the posterior for adapted physics, paired with the others by a permutation.
            rng = np.random.default_rng(c.robust.seed + 2)
            self._robust_quantiles = {n: rng.permutation(robust_lib.strata(c.robust.samples)) for n in self.adapted}

    def robust_worlds(self, estimate=None):
        """``(physics {name: (M,)}, slip (M,))``: the robust option's worlds; adapted physics at
        quantiles of ``estimate``'s posterior."""
        physics = {n: jnp.asarray(v) for n, v in self._robust_physics.items()}
        for n, q in self._robust_quantiles.items():
            physics[n] = adaptation.quantiles(self.config.adapt, adaptation.log_posterior(estimate, n), q)
        return physics, jnp.asarray(self._robust_slip)

    @property
    def library(self) -> jax.Array | None:
        """The lattice scheme's fixed library ``(K - 1, H, 2)``; None for the sampling schemes."""
        return getattr(self.scheme, "library", None)

    @property
    def num_candidates(self) -> int:
        """K, the candidates each step rolls out."""
        return self.scheme.num_candidates

    @property
    def streaming(self) -> bool:
        """Whether calls carry the model's encoded history (``stream_history`` and a model that streams)."""
        return self.config.stream_history and self.model.streams

    @property
    def _donate(self) -> tuple[int, ...]:
        """``donate_argnums`` of the jitted steps: the state (argument 1) where ``donate_state``."""
        return (1,) if self.config.donate_state else ()

    @property
    def _single_device_host_output(self) -> bool:
        """``command_on_host`` applies: one device holds the whole step (no split candidates)."""
        return self.config.command_on_host and self.candidate_sharding is None

    def _jit_packed_step(self):
        """The jitted step for host histories; with ``command_on_host`` its command output lives in
        pinned host memory (where the device offers it), the state and info on the device; with
        ``pinned_observation`` its packed history arrives there."""
        shardings = None if self.candidate_sharding is not None else pinned_host_shardings()
        self._observation_sharding = shardings if self.config.pinned_observation and shardings else None
        if self._single_device_host_output and shardings is not None:
            on_dev, on_host = shardings
            return jax.jit(self._step_packed_impl, donate_argnums=self._donate, out_shardings=(on_host, on_dev, on_dev))
        return jax.jit(self._step_packed_impl, donate_argnums=self._donate)

    def prepare_params(self, params):
        """``params`` with the model's fused rollout kernel set up, as ``fused_kernel`` asks."""
        mode = self.config.fused_kernel
        if mode in ("off", "auto") or params is None:
            return params
        return self.model.fused_params(params, mode)

    def init(self, key: jax.Array | None = None, history: History | None = None, params=None) -> MPCState:
        """A fresh state. When streaming, ``history`` (the first call's) encodes the carry now, so
        every call, the first included, runs the same program (as in a scan); without it the
        first call encodes its whole window and later calls compile once more."""
        c = self.config
        nominal = jnp.tile(jnp.array([c.speed, 0.0], jnp.float32), (c.horizon, 1))
        key = jax.random.PRNGKey(c.seed) if key is None else key
        carry = None
        if self.streaming and history is not None:
            prev = history.replace(
                block_rel=jnp.roll(jnp.asarray(history.block_rel), 1, axis=0),
                control=jnp.roll(jnp.asarray(history.control), 1, axis=0),
                length=jnp.maximum(jnp.asarray(history.length) - 1, 1),
            )
            carry = self.model.init(self.params if params is None else params, prev)
        state = MPCState(
            nominal=nominal,
            key=key,
            progress=jnp.zeros((), jnp.float32),
            model_carry=carry,
            scheme_state=self.scheme.init(),
            sent=None if self.in_flight is None else jnp.zeros((len(self.in_flight), 2), jnp.float32),
            estimate=adaptation.start(c.adapt) if self.adapted else None,
            controller=self,
        )
        if c.donate_state:  # its own buffers: the first step consumes them, not the caller's key or history
            state = jax.tree_util.tree_map(lambda a: jnp.array(a, copy=True), state)
        if self._single_device_host_output or self._observation_sharding is not None:
            # Committed like the step's outputs, so the first and later calls share one program.
            state = jax.device_put(state, jax.local_devices()[0])
        return state

    # ----- pieces ----------------------------------------------------------------------------
    def rollouts(self, params, carry, car_pose, controls):
        """World (car (K, H, 3), block (K, H, 3), block_rel (K, H, 3)) at the end of each horizon
        step of ``controls (K, H, 2)``, through the model in XLA."""
        return evaluators.rollouts(self.model, params, carry, car_pose, controls, self.repeat)

    def cost(self, block, rel, controls, ref):
        """Per-candidate cost (K,) of world block poses (K, H, 3) against reference poses (H, 3)
        (:func:`pushjax.mpc.cost.trajectory_cost` with this controller's weights)."""
        return trajectory_cost(self.cost_terms, block, rel, controls, ref)

    def waypoints(self, reference: Reference, progress):
        """(H, 3) reference poses for the horizon steps. With ``landing`` they stop at the goal:
        the timed ones follow the stopping profile (:func:`pushjax.mpc.landing.arc_lengths`)."""
        c, cost = self.config, self.config.cost
        extend = cost.extend_reference and not c.landing.enabled
        if cost.reference_mode == "lookahead":
            return jnp.tile(reference.at(progress + cost.lookahead, extend=extend), (c.horizon, 1))
        # One waypoint per step, where the block should be at the nominal speed (beyond the thesis).
        t = jnp.arange(1, c.horizon + 1) * c.step_dt
        if c.landing.enabled:
            return reference.at(landing.arc_lengths(progress, reference.length, c.speed, c.landing.deceleration, t))
        return reference.at(progress + c.speed * t, extend=extend)

    def speed_cap(self, reference: Reference, progress):
        """(H,) the most speed (m/s) each horizon step may plan with ``landing`` (the stopping
        profile's mean speed over the step, :func:`pushjax.mpc.landing.speed_caps`); None without."""
        c = self.config
        if not c.landing.enabled:
            return None
        return landing.speed_caps(progress, reference.length, c.speed, c.landing.deceleration, c.step_dt, c.horizon)

    def warm_start(self, nominal, cap):
        """The warm start ``nominal (H, 2)`` under the speed ``cap (H,)`` (None: as it is): each
        step's speed at most the cap; a scheme of :attr:`~pushjax.mpc.schemes.Scheme.fixed_speed`
        drives at the cap itself, so its speed follows the block's progress up as well as down."""
        if cap is None:
            return nominal
        if self.scheme.fixed_speed:
            return nominal.at[:, 0].set(cap)
        return self.scheme.cap_speeds(nominal, cap)

    def shift(self, plan):
        """The plan advanced by ``control_dt`` (linear interpolation, last value held). The sample
        times are static, so this is a gather and a blend (no search on the device)."""
        c = self.config
        u = np.arange(c.horizon) + c.control_dt / c.step_dt
        lo = np.minimum(np.floor(u), c.horizon - 1).astype(np.int32)
        hi = np.minimum(lo + 1, c.horizon - 1)
        f = jnp.asarray(np.clip(u - lo, 0.0, 1.0)[:, None], jnp.float32)
        return plan[lo] * (1.0 - f) + plan[hi] * f

    # ----- one call --------------------------------------------------------------------------
    def predict_car(self, car_pose, sent):
        """The car's pose ``(3,)`` when the next command takes effect: ``car_pose`` moved by the
        commands ``sent (D, 2)`` still in flight, each for its share of ``command_delay`` s."""
        for j, duration in enumerate(self.in_flight):
            if duration > 0:
                car_pose = car_lib.step_exact(car_pose, sent[j], float(duration), self.model.car_params)
        return car_pose

    def _step_impl(self, params, state: MPCState, history: History, reference: Reference):
        c = self.config
        estimate = state.estimate
        if estimate is not None:  # from what the car sees, before any prediction of the delay
            estimate = adaptation.update(c.adapt, estimate, history.current, history.car, c.control_dt, self.model)
        if self.in_flight is not None and history.sim_state is None:  # (an MJX oracle simulates the delay itself)
            history = history.replace(car=self.predict_car(history.car, state.sent))
        car_pose = history.car
        block_now = se2.compose(car_pose, history.current)
        s_near = reference.nearest(block_now[:2], state.progress - 0.25, state.progress + 1.0)
        progress = jnp.where(
            jnp.isfinite(s_near), jnp.maximum(state.progress, s_near), state.progress
        )  # NaN pose: stay
        ref = self.waypoints(reference, progress)
        cap = self.speed_cap(reference, progress)
        if self.streaming and state.model_carry is not None:
            carry = self.model.advance(params, state.model_carry, history)
        else:
            carry = self.model.init(params, history)
        physics = None
        if estimate is not None:
            physics = adaptation.estimates(c.adapt, estimate)
            params, carry = self.model.with_physics(params, carry, {n: physics[n] for n in self.adapted})
        key, sub = jax.random.split(state.key)
        evaluator = self.evaluator(self, params, carry, car_pose, ref, estimate=estimate, speed_cap=cap)
        nominal = self.warm_start(state.nominal, cap)
        plan, costs, best, pick, scheme_state = self.scheme.update(evaluator, nominal, sub, state.scheme_state)
        num_valid = jnp.sum(jnp.isfinite(costs))
        stopped = num_valid == 0
        plan = jnp.where(stopped, jnp.zeros_like(plan), self.scheme.cap_speeds(self.scheme.clip(plan), cap))
        command = plan[0]
        nominal = jnp.where(stopped, jnp.tile(jnp.array([c.speed, 0.0]), (c.horizon, 1)), self.shift(plan))
        car_best, block_best = pick(best)
        info = MPCInfo(
            best_cost=costs[best],
            num_valid=num_valid,
            stopped=stopped,
            waypoint=ref[0],
            predicted_block=block_best,
            predicted_car=car_best,
            plan=plan,
            progress=progress,
            estimate=None if physics is None else jnp.stack([physics[n] for n in adaptation.ESTIMATED]),
        )
        return (
            command,
            state.replace(
                nominal=nominal.astype(jnp.float32),
                key=key,
                progress=progress,
                model_carry=carry if self.streaming else None,
                scheme_state=scheme_state,
                sent=None if state.sent is None else jnp.concatenate([state.sent[1:], command[None]]),
                estimate=None if estimate is None else adaptation.sent(estimate, command),
            ),
            info,
        )

    def step(self, state: MPCState, history: History, reference: Reference, params=None):
        """One control step: ``(command (2,) = (speed m/s, steer rad), new state, info)``. With
        ``donate_state`` (the default) ``state`` is consumed: pass the returned state to the next call."""
        check_history(history)
        if self.config.donate_state:
            check_not_consumed(state)
        if np.shape(state.nominal) != (self.config.horizon, 2):
            raise ValueError(
                f"state plans {np.shape(state.nominal)[0]} steps but this MPC's horizon is "
                f"{self.config.horizon}: pass the state this MPC's init() made"
            )
        rows = np.shape(history.block_rel)[0]
        if rows != max(1, self.model.history_size):
            raise ValueError(
                f"observation has {rows} rows; the {self.model.name} model reads "
                f"{max(1, self.model.history_size)} (History.from_arrays(..., size="
                f"model.history_size) pads or trims to that)"
            )
        if not isinstance(reference, Reference):
            reference = Reference.from_points(reference)
        elif reference is not self._checked_reference:  # reads the device once per new Reference
            check_reference(reference)
            self._checked_reference = reference
        params = self.params if params is None else self.prepare_params(params)
        if history.sim_state is None and all(
            isinstance(getattr(history, f), np.ndarray) for f in ("block_rel", "control", "length", "car")
        ):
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
        try:
            out = self._step_packed(params, state, packed, reference)
        except Exception as e:  # noqa: BLE001  (any compile refusal of the memory kind)
            warnings.warn(
                f"mpc.command_on_host / mpc.pinned_observation: this backend refused pinned host memory "
                f"({type(e).__name__}: {str(e)[:200]}); the step uses device memory only",
                stacklevel=3,
            )
            self._observation_sharding = None
            self._step_packed = jax.jit(self._step_packed_impl, donate_argnums=self._donate)
            out = self._step_packed(params, state, np.asarray(packed), reference)
        self._host_memory_unproven = False
        return out

    def _step_packed_impl(self, params, state, packed, reference):
        if self._observation_sharding is not None:  # pinned host memory -> the device, inside the program
            packed = jax.device_put(packed, self._observation_sharding[0])
        return self._step_impl(params, state, unpack_history(packed), reference)


def in_flight_durations(delay: float, control_dt: float) -> np.ndarray | None:
    """Seconds of the window ``[t, t + delay]`` during which each of the last D commands acts (oldest
    first; each sent ``control_dt`` s after the one before, the newest ``control_dt`` s before t and
    each acting ``delay`` s after it was sent), or None without a delay. They add up to ``delay``."""
    if delay <= 0:
        return None
    count = int(np.ceil(delay / control_dt - 1e-9))
    start = delay - control_dt * (count - np.arange(count))  # when each takes effect, relative to t
    return np.clip(np.minimum(start + control_dt, delay) - np.maximum(start, 0.0), 0.0, None)


def init(
    config: MPCConfig,
    model: PushModel,
    params: Any = None,
    scene=None,
    obstacles: ObstacleMap | None = None,
    *,
    key: jax.Array | None = None,
    history: History | None = None,
) -> MPCState:
    """Functional form of ``MPC(config, model, params, scene, obstacles).init(key, history)``: the first
    state of a new controller, which the state carries (``state.controller``) for :func:`step`. Build
    it once: each call compiles a new controller; its steps never recompile."""
    return MPC(config, model, params, scene, obstacles).init(key, history)


def step(state: MPCState, observation: History, reference, params=None):
    """Functional form of ``state.controller.step(state, observation, reference)``: ``(command (2,) =
    (speed m/s, steer rad), new state, info)``; ``reference`` is a :class:`Reference` or path points."""
    if not isinstance(state, MPCState) or not isinstance(state.controller, MPC):
        raise ValueError(
            "pushjax.mpc.step needs a state made by pushjax.mpc.init or MPC.init (and then "
            "returned by step), which carries its controller"
        )
    return state.controller.step(state, observation, reference, params)
