"""Per-row physics and timing of batched MJX runs, and the ranges data generation draws them from.

:class:`PhysicsBatch` turns rows of :data:`PHYSICS` values into a batch of MJX models in which only
the model leaves that these values change carry the batch axis (found once by probing a scene with
all of them changed); every other leaf is shared, and new values never recompile. The closed loop
(:class:`pushjax.closed_loop.ClosedLoop`) and data generation (:mod:`pushjax.sim.generate`) use it.

:class:`RandomizeConfig` (the settings' ``data.randomize``) gives a range per physics and timing
parameter; :func:`draw` draws each trajectory's values from its own random stream.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import mujoco
import numpy as np

from pushjax._mjx import mjx
from pushjax.config import ConfigError, Validated, any_given, param
from pushjax.sim.scene import SceneConfig, build_mjcf

# name: (lower bound, lower bound open, upper bound, what it is); the closed loop's Variations share them.
BOUNDS = {
    "friction_block_ground": (0.0, True, 5.0, "block-floor friction"),
    "friction_block_bumper": (0.0, True, 5.0, "block-bumper friction"),
    "mass_scale": (0.0, True, 100.0, "block mass (and inertia) multiplier"),
    "car_mass_scale": (0.0, True, 100.0, "car chassis mass multiplier"),
    "tyre_friction": (0.0, True, 5.0, "wheel-floor friction of the wheeled car"),
    "command_delay": (
        0.0,
        False,
        1.0,
        "s from a command to its effect, whole physics steps up to sim.max_command_delay",
    ),
    "steer_rate": (0.0, True, math.inf, "steering servo slew limit, rad/s (inf: none)"),
    "speed_time_constant": (0.0, False, 5.0, "s, first-order motor response to the commanded speed (0: none)"),
}
PHYSICS = ("friction_block_ground", "friction_block_bumper", "mass_scale", "car_mass_scale", "tyre_friction")
ACTUATION = ("command_delay", "steer_rate", "speed_time_constant")  # the car's actuators (sim.env.Actuator)
RANDOMIZED = PHYSICS + ACTUATION  # what data generation may draw per trajectory (RandomizeConfig's fields)
# A probe of every physics value changed at once (value * factor + offset), to find the leaves they move.
_PROBE, _PROBE_ADD = (0.731, 0.617, 1.37, 1.29, 0.83), (0.01, 0.02, 0.0, 0.0, 0.01)
_CACHE_SIZE = 4096  # physics rows whose model leaves a PhysicsBatch keeps (oldest dropped first)


def physics_defaults(scene: SceneConfig) -> tuple[float, ...]:
    """The scene's value of each of :data:`PHYSICS` (multipliers: 1)."""
    return (scene.friction_block_ground, scene.friction_block_bumper, 1.0, 1.0, scene.wheel_friction)


def varied_scene(scene: SceneConfig, *physics: float) -> SceneConfig:
    """``scene`` with these values of :data:`PHYSICS` (the multipliers applied to its masses)."""
    mu_ground, mu_bumper, mass_scale, car_mass_scale, tyre_friction = (float(v) for v in physics)
    return dataclasses.replace(
        scene,
        friction_block_ground=mu_ground,
        friction_block_bumper=mu_bumper,
        block_mass=scene.block_mass * mass_scale,
        chassis_mass=scene.chassis_mass * car_mass_scale,
        wheel_friction=tyre_friction,
    )


def with_leaves(model, idx, leaves):
    """``model`` with its flattened leaves at positions ``idx`` replaced by ``leaves``."""
    if not idx:
        return model
    flat, treedef = jax.tree_util.tree_flatten(model)
    for i, x in zip(idx, leaves):
        flat[i] = x
    return jax.tree_util.tree_unflatten(treedef, flat)


class PhysicsBatch:
    """Batches of MJX models of ``env``'s scene (a :class:`pushjax.sim.env.PushEnv`) with per-row
    values of :data:`PHYSICS`. Each distinct row is one MuJoCo compile, cached."""

    PHYSICS = PHYSICS

    def __init__(self, env):
        self.env = env
        self.defaults = physics_defaults(env.scene)
        self._base = [np.asarray(x) for x in jax.tree_util.tree_leaves(env.mjx_model)]
        self._treedef = jax.tree_util.tree_structure(env.mjx_model)
        self._leaves: dict[tuple[float, ...], tuple[np.ndarray, ...]] = {}  # row -> its varied leaves
        self._idx: tuple[int, ...] | None = None

    def _compile(self, physics) -> list[np.ndarray]:
        """Every leaf of the MJX model of the scene with these values (compiled by MuJoCo, so derived
        quantities such as inverse weights follow the new masses)."""
        scene = varied_scene(self.env.scene, *physics)
        model = mjx.put_model(mujoco.MjModel.from_xml_string(build_mjcf(scene)))
        leaves, treedef = jax.tree_util.tree_flatten(model)
        if treedef != self._treedef:
            raise RuntimeError("a physics variation changed the structure of the MJX model")
        return [np.asarray(x) for x in leaves]

    @property
    def idx(self) -> tuple[int, ...]:
        """Indices of the MJX model leaves that the physics values change: found once by probing a
        scene with all of them changed. Every batch passes exactly these leaves with a batch axis
        (copies of the scene's values where nothing varies), so one compiled program serves them all."""
        if self._idx is None:
            probe = self._compile([v * f + d for v, f, d in zip(self.defaults, _PROBE, _PROBE_ADD)])
            self._idx = tuple(i for i, b in enumerate(self._base) if not np.array_equal(probe[i], b))
        return self._idx

    def leaves(self, *physics: float) -> tuple[np.ndarray, ...]:
        """The leaves :attr:`idx` of the MJX model with these values of :data:`PHYSICS` (cached)."""
        key = tuple(float(v) for v in physics)
        if key not in self._leaves:
            idx = self.idx
            full = self._compile(key)
            if any(not np.array_equal(full[i], b) for i, b in enumerate(self._base) if i not in idx):
                raise RuntimeError(f"the physics variation {key} changed MJX model leaves outside the probed set {idx}")
            if len(self._leaves) >= _CACHE_SIZE:
                self._leaves.pop(next(iter(self._leaves)))
            self._leaves[key] = tuple(full[i] for i in idx)
        return self._leaves[key]

    def batch(self, values) -> tuple[tuple[int, ...], tuple[np.ndarray, ...]]:
        """(indices of the MJX model leaves that vary with the physics, those leaves per row,
        stacked (B, ...)) for ``values (B, 5)``, one row of :data:`PHYSICS` values per batch row."""
        keys = np.asarray(values, dtype=np.float64)
        if keys.ndim != 2 or keys.shape[1] != len(PHYSICS):
            raise ValueError(
                f"physics values must have shape (B, {len(PHYSICS)}) ({', '.join(PHYSICS)}), got {keys.shape}"
            )
        uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
        per = [self.leaves(*row) for row in uniq]
        inverse = np.asarray(inverse).reshape(-1)
        return self.idx, tuple(np.stack([per[u][k] for u in inverse]) for k in range(len(self.idx)))

    def with_leaves(self, model, idx, leaves):
        """``model`` with its flattened leaves at positions ``idx`` replaced by ``leaves``."""
        return with_leaves(model, idx, leaves)


Range = tuple[float, float] | None


def check_ranges(obj, names) -> None:
    """ConfigError unless every field ``names`` of ``obj`` is None or a finite ``[lo, hi]`` inside its
    :data:`BOUNDS`."""
    for name in names:
        r = getattr(obj, name)
        if r is None:
            continue
        lo, hi = r
        b_lo, lo_open, b_hi, what = BOUNDS[name]
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ConfigError(f"{name}={list(r)} must be finite ({what})")
        if lo > hi:
            raise ConfigError(f"{name}={list(r)}: lo={lo} exceeds hi={hi}")
        if lo < b_lo or (lo_open and lo == b_lo) or hi > b_hi:
            allowed = f"{'(' if lo_open else '['}{b_lo}, {b_hi}]"
            raise ConfigError(f"{name}={list(r)} is outside {allowed} ({what})")


def _range(name: str):
    lo, lo_open, hi, what = BOUNDS[name]
    within = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
    return param(None, doc=f"[lo, hi] within {within}, drawn per trajectory: {what}; None: the scene's / sim's value")


@dataclasses.dataclass(frozen=True)
class RandomizeConfig(Validated):
    """Domain randomization of generated data: each field a range ``[lo, hi]`` from which every
    trajectory draws its value uniformly (``command_delay`` in whole physics steps), or None (every
    trajectory keeps the scene's / sim's value). All None: no randomization, today's data exactly."""

    friction_block_ground: Range = _range("friction_block_ground")
    friction_block_bumper: Range = _range("friction_block_bumper")
    mass_scale: Range = _range("mass_scale")
    car_mass_scale: Range = _range("car_mass_scale")
    tyre_friction: Range = _range("tyre_friction")
    command_delay: Range = _range("command_delay")
    steer_rate: Range = _range("steer_rate")
    speed_time_constant: Range = _range("speed_time_constant")

    def _check(self):
        check_ranges(self, RANDOMIZED)

    @property
    def physics(self) -> bool:
        """Whether any of :data:`PHYSICS` is drawn."""
        return any_given(self, PHYSICS)

    @property
    def timing(self) -> bool:
        """Whether any of :data:`ACTUATION` is drawn."""
        return any_given(self, ACTUATION)

    @property
    def given(self) -> tuple[str, ...]:
        """The fields with a range, in :data:`RANDOMIZED` order."""
        return tuple(f for f in RANDOMIZED if getattr(self, f) is not None)

    def delay_steps(self, physics_dt: float) -> tuple[int, int]:
        """``command_delay``'s range in whole physics steps of ``physics_dt`` s."""
        lo, hi = self.command_delay
        return math.ceil(lo / physics_dt - 1e-6), math.floor(hi / physics_dt + 1e-6)

    def check(self, scene: SceneConfig, sim) -> None:
        """Raises ConfigError unless every range fits ``scene`` and ``sim`` (a SimConfig): the
        command delays hold a whole number of physics steps and stay within sim.max_command_delay,
        and the scaled masses within the scene's bounds."""
        if self.command_delay is not None:
            lo, hi = self.command_delay
            if hi > sim.max_command_delay + 1e-12:
                raise ConfigError(
                    f"data.randomize.command_delay={list(self.command_delay)}: hi={hi} s exceeds "
                    f"sim.max_command_delay={sim.max_command_delay} s (raise it: it sets the length of "
                    "the actuators' delay line)"
                )
            dt = scene.physics.timestep
            n_lo, n_hi = self.delay_steps(dt)
            if n_lo > n_hi:
                raise ConfigError(
                    f"data.randomize.command_delay={list(self.command_delay)} s holds no whole number of "
                    f"physics steps of scene.physics.timestep={dt} s"
                )
        for name, field in (("mass_scale", "block_mass"), ("car_mass_scale", "chassis_mass")):
            r = getattr(self, name)
            for v in r or ():
                try:
                    dataclasses.replace(scene, **{field: getattr(scene, field) * v})
                except ConfigError as e:
                    raise ConfigError(
                        f"data.randomize.{name}={list(r)} gives scene.{field}={getattr(scene, field) * v:g} kg "
                        f"outside the scene's bounds ({e})"
                    ) from None


def draw(cfg: RandomizeConfig, seed: int, index: int, physics_dt: float | None = None) -> dict[str, float]:
    """The values of trajectory ``index`` for the ranges ``cfg`` gives, from its own random stream
    ``numpy.random.default_rng((seed, index, 1))``: one uniform draw per parameter of :data:`RANDOMIZED`,
    in that order, whether or not its range is given (so one range's draws never depend on another's).
    ``command_delay`` is drawn in whole physics steps of ``physics_dt`` s (returned in s)."""
    u = np.random.default_rng((int(seed), int(index), 1)).random(len(RANDOMIZED))
    out = {}
    for name, x in zip(RANDOMIZED, u):
        r = getattr(cfg, name)
        if r is None:
            continue
        if name == "command_delay":
            if physics_dt is None:
                raise ValueError("a command_delay range needs physics_dt, the physics timestep (s)")
            n_lo, n_hi = cfg.delay_steps(physics_dt)
            out[name] = min(n_lo + int(x * (n_hi - n_lo + 1)), n_hi) * physics_dt
        else:
            out[name] = float(r[0] + x * (r[1] - r[0]))
    return out
