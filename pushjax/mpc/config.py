"""The MPC's settings: common fields, the cost's section, then one small section per scheme.

    MPCConfig(scheme="mppi", samples=4096, mppi=MPPIConfig(temperature=0.1),
              cost=CostConfig(w_slide=2.0))

On the command line: ``--set mpc.samples=4096 --set mpc.mppi.temperature=0.1 --set mpc.cost.w_slide=2``.
The robust and adaptive options have sections of their own (``mpc.robust``, :mod:`pushjax.mpc.robust`;
``mpc.adapt``, :mod:`pushjax.mpc.adaptation`).
Every scheme reads its own section (``mpc.lattice``, ``mpc.mppi``, ``mpc.cem``) and checks it against
the common fields (:meth:`pushjax.mpc.schemes.Scheme.check`). The sections come from the scheme
registry: :class:`MPCConfig` is :class:`MPCCommon` plus one field per registered scheme that has a
``Config`` class, named like the scheme, so a scheme file of :mod:`pushjax.mpc.schemes` brings its
settings along.
"""

from __future__ import annotations

import dataclasses

from pushjax.config import ConfigError, Validated, param
from pushjax.mpc import schemes
from pushjax.mpc.adaptation import AdaptConfig
from pushjax.mpc.robust import RobustConfig


@dataclasses.dataclass(frozen=True)
class CostConfig(Validated):
    """The cost (thesis eq. 4.6 and the terms added to it) and the reference it tracks."""

    lookahead: float = param(0.6, lo=0.0, hi=10.0, doc="m")
    reference_mode: str = param("timed", choices=("lookahead", "timed"), doc="lookahead: the thesis' single waypoint")
    extend_reference: bool = param(
        True,
        doc="waypoints past the path's end continue along the goal's "
        "heading (False: they stop at the goal, as in the thesis; mpc.landing stops them there too)",
    )
    q_x: float = param(1.0, lo=0.0, doc="weight of |x error| (m) of the block against its reference")
    q_y: float = param(1.0, lo=0.0, doc="weight of |y error| (m)")
    q_theta: float = param(0.0, lo=0.0, doc="weight of |heading error| (rad)")
    w_slide: float = param(1.0, lo=0.0, doc="weight of |slide| (m) along the bumper")
    w_terminal: float = param(0.0, lo=0.0, doc="extra weight on the last step's tracking error")
    w_smooth: float = param(0.0, lo=0.0, doc="weight of |steer change| between horizon steps")
    w_obstacle: float = param(10.0, lo=0.0, doc="cost per horizon step with block or car centre in an occupied cell")


@dataclasses.dataclass(frozen=True)
class LandingConfig(Validated):
    """Slowing down to stop with the block on the goal (:mod:`pushjax.mpc.landing`): the block's
    speed along the reference follows ``min(speed, sqrt(2 a (L - s)))``, the timed waypoints stop at
    the goal and every planned speed is capped by the profile."""

    enabled: bool = param(
        True,
        doc="slow down and stop at the path's end: waypoints follow the stopping profile (not past the "
        "goal) and planned speeds are capped by it; a closed loop then reaches the goal only once stopped "
        "there (False: the nominal speed to the end and past it, the loop ending where the block enters "
        "run.goal_tolerance)",
    )
    deceleration: float = param(
        1.0,
        lo=0.0,
        hi=20.0,
        lo_open=True,
        doc="m/s^2, a: the most braking the plan asks for. Keep it below the block's friction on the floor "
        "(mu_g * g, 2.9 m/s^2 at mu_g = 0.3), or the block slides on ahead of the braking car; braking "
        "from speed takes speed^2 / (2 a) m (0.125 m from 0.5 m/s at 1 m/s^2)",
    )
    stop_speed: float = param(
        0.02,
        lo=0.0,
        hi=1.0,
        lo_open=True,
        doc="m/s: a closed loop with landing ends at the goal once car and block move slower than this "
        "(over a control period) with the block within run.goal_tolerance of the goal",
    )


@dataclasses.dataclass(frozen=True)
class MPCCommon(Validated):
    """The fields every scheme shares, and the cost; :class:`MPCConfig` adds the schemes' sections."""

    scheme: str = param(
        "mppi",
        doc="how candidates are chosen: a scheme of pushjax.mpc.schemes (" + ", ".join(schemes.names()) + "), "
        "set up by its own section",
    )
    samples: int = param(1024, lo=1, hi=1 << 20, doc="K for mppi and cem (lattice: the library size)")
    horizon: int = param(12, lo=1, hi=1000, doc="H, horizon steps")
    step_dt: float = param(
        0.12, lo=1e-3, hi=2.0, doc="s per horizon step, a whole number of model steps (original: 0.125)"
    )
    control_dt: float = param(
        0.02,
        lo=1e-3,
        hi=2.0,
        doc="s between calls (warm starts shift by this); in a closed "
        "loop a whole multiple of sim.control_dt holds each command that long",
    )
    speed: float = param(0.5, lo=0.0, hi=10.0, doc="nominal speed, m/s (lattice: the speed of every sequence)")
    speed_min: float = param(0.0, lo=-10.0, hi=10.0, doc="m/s")
    speed_max: float = param(1.0, lo=0.0, hi=10.0, doc="m/s")
    steer_set: str = param(
        "car",
        choices=("car", "ellipsoid", "stable"),
        doc="steering bounds: the car's limit, or the stable push set of the mechanics",
    )
    max_steer: float = param(0.38, lo=0.0, hi=1.2, lo_open=True, doc="rad, for steer_set='car'")
    seed: int = param(0, lo=0, hi=2**32 - 1, doc="random seed (32 bits: larger seeds would collide)")
    shard_candidates: bool = param(False, doc="split the K candidates over all local devices (K must divide evenly)")
    fused_kernel: str = param(
        "auto",
        choices=("auto", "off", "bf16", "tf32", "ieee"),
        doc="fused evaluators (pushjax.mpc.evaluators). auto: on a GPU the stable model's "
        "rollouts and cost run as one exact float32 kernel, the LSTM stays on XLA; on a "
        "CPU the stable model's run as one XLA loop over the horizon. bf16, tf32, "
        "ieee: the LSTM's rollout kernel in that precision too (H100: bf16 halves its "
        "time; tf32 and ieee are slower than XLA). off: vectorised XLA only. Off GPUs "
        "explicit modes run the kernels in Pallas' interpreter (slow, for tests)",
    )
    command_on_host: bool = param(
        False,
        doc="the step writes the command (2,) into pinned host memory, so reading it "
        "on the host is cheap (H100: 0.13 ms against 0.8 ms from device memory)",
    )
    donate_state: bool = param(
        True,
        doc="the step reuses the buffers of the state passed in for the state it "
        "returns, so the state passed in is consumed: keep using the returned "
        "one (a consumed state gets a clear error). On a GPU this saves re-pointing "
        "the step's CUDA graph at new buffers every call; false keeps every state "
        "usable",
    )
    pinned_observation: bool = param(
        False,
        doc="a host (NumPy) history is put in pinned host memory and copied to "
        "the device inside the step, instead of by a transfer call of its own "
        "(where the device offers pinned host memory)",
    )
    stream_history: bool = param(
        False,
        doc="carry the model's encoded history between calls and feed only the "
        "newest row (LSTM: one cell per call, not the window; each call "
        "must see the history one control period after the last)",
    )
    oracle_timestep: float | None = param(
        None,
        lo=1e-5,
        hi=0.05,
        doc="physics step (s) of the MJX controller's own rollouts; None: the "
        "scene's. Coarser steps trade the oracle's accuracy for speed "
        "(sim.control_dt must be a whole multiple of it)",
    )
    command_delay: float = param(
        0.0,
        lo=0.0,
        hi=1.0,
        doc="s from a command to its effect at the car (sim.command_delay): each step plans from the "
        "state at which its command will act, predicted with the commands already sent in flight (the car's "
        "kinematics, the block held on the bumper); 0: no compensation",
    )

    cost: CostConfig = param(CostConfig())
    robust: RobustConfig = param(RobustConfig())
    adapt: AdaptConfig = param(AdaptConfig())
    landing: LandingConfig = param(LandingConfig())

    # Fields of the flat config before its sections: an old name gets an error naming the new one.
    _moved = {
        **{
            f: f"cost.{f}"
            for f in (
                "lookahead",
                "reference_mode",
                "extend_reference",
                "q_x",
                "q_y",
                "q_theta",
                "w_slide",
                "w_terminal",
                "w_smooth",
                "w_obstacle",
            )
        },
        "temperature": "mppi.temperature",
        "speed_std": "mppi.speed_std (or cem.speed_std)",
        "steer_std": "mppi.steer_std (or cem.steer_std)",
        "cem_iterations": "cem.iterations",
        "cem_elites": "cem.elites",
        "steer_levels": "lattice.steer_levels",
        "lattice_blocks": "lattice.blocks",
        "lattice_keep": "lattice.keep",
    }

    def _check(self):
        if self.scheme not in schemes.names():
            raise ConfigError(
                f"scheme={self.scheme!r} is not allowed; expected one of " + ", ".join(repr(n) for n in schemes.names())
            )
        if self.speed_min > self.speed_max:
            raise ConfigError(f"speed_min={self.speed_min} exceeds speed_max={self.speed_max}")
        if not self.speed_min <= self.speed <= self.speed_max:
            raise ConfigError(
                f"speed={self.speed} must lie in [speed_min, speed_max] = [{self.speed_min}, {self.speed_max}]"
            )
        if self.landing.enabled and self.speed_min > 0:
            raise ConfigError(
                f"landing.enabled stops the car at the goal, below speed_min={self.speed_min} m/s: "
                "set speed_min <= 0 or landing.enabled=false"
            )
        schemes.get(self.scheme).check(self)


MPCConfig = dataclasses.make_dataclass(
    "MPCConfig",
    [(cls.name, cls.Config, param(cls.Config())) for cls in map(schemes.get, schemes.names()) if cls.Config],
    bases=(MPCCommon,),
    frozen=True,
    namespace={
        "__module__": __name__,
        "__doc__": "Controller settings; defaults follow the original work's controller where it had one. "
        "The common fields of :class:`MPCCommon`, then one section per registered scheme.",
    },
)
