"""Sampling model predictive control for pushing: thousands of (speed, steer) sequences per jitted call.

    mpc = MPC(MPCConfig(scheme="mppi"), model, params, scene)
    state = mpc.init()
    command, state, info = mpc.step(state, history, reference)   # one jitted call, never recompiles

or, in functional form (the state knows the controller that made it):

    state = pushjax.mpc.init(MPCConfig(), model, params, scene)
    command, state, info = pushjax.mpc.step(state, history, reference)

Each step consumes the state passed in (``donate_state``, on by default: its buffers hold the new
state, which on a GPU keeps the step's CUDA graph pointed at the same memory); keep the returned one.

The package, in the order a step uses it:

* :mod:`~pushjax.mpc.config`: :class:`MPCConfig`, common fields and one section per scheme and the cost.
* :mod:`~pushjax.mpc.schemes`: how candidates ``(K, H, 2)`` are chosen: the original work's fixed
  lattice library, Gaussian samples around the warm-started plan weighted by MPPI (counter-based,
  :mod:`pushjax.noise`), or CEM iterations; one small module each, found by name.
* :mod:`~pushjax.mpc.evaluators`: how the K candidates are rolled out and scored: ``vmap`` over any
  model in XLA, or, for the stable model, one fused Pallas kernel on a GPU and one XLA loop over the
  horizon with polynomial trigonometry on a CPU.
* :mod:`~pushjax.mpc.cost`: the one cost (thesis eq. 4.6), summed over the horizon: ``|p_block -
  p_ref|`` weighted by ``Q = diag(q_x, q_y, q_theta)`` (default diag(1, 1, 0)) plus ``w_slide *
  |slide|``, the block's offset along the bumper; optional terminal, smoothness and obstacle terms.
  ``p_ref`` is the lookahead waypoint ``lookahead`` m ahead of the block's progress along the
  reference (``reference_mode="lookahead"``, the thesis), or one waypoint per horizon step, where
  the block would be at the nominal speed (``"timed"``, default: it tracks a semicircle of 3 m with
  a third of the thesis' error in the kinematic model).
* :mod:`~pushjax.mpc.landing`: with ``landing.enabled``, the stopping profile along the reference
  (cruise at ``speed``, brake at ``landing.deceleration``, stop at the goal): the timed waypoints
  follow it and it caps each horizon step's planned speed.
* :mod:`~pushjax.mpc.controller`: :class:`MPC`, :func:`init` and :func:`step`; input checks in
  :mod:`~pushjax.mpc.checks`, the host-to-device path of observations in :mod:`~pushjax.mpc.observation`.
"""

from pushjax.mpc import cost, evaluators, schemes
from pushjax.mpc.checks import check_history, check_model_params, check_not_consumed, check_reference
from pushjax.mpc.config import CostConfig, LandingConfig, MPCConfig
from pushjax.mpc.controller import MPC, MPCInfo, MPCState, init, steer_bounds, step
from pushjax.mpc.cost import CostTerms, ObstacleMap
from pushjax.mpc.observation import pack_history, pinned_host_shardings, unpack_history
from pushjax.mpc.schemes import CEMConfig, LatticeConfig, MPPIConfig, lattice_library

__all__ = [
    "CEMConfig",
    "CostConfig",
    "CostTerms",
    "LandingConfig",
    "LatticeConfig",
    "MPC",
    "MPCConfig",
    "MPCInfo",
    "MPCState",
    "MPPIConfig",
    "ObstacleMap",
    "check_history",
    "check_model_params",
    "check_not_consumed",
    "check_reference",
    "cost",
    "evaluators",
    "init",
    "lattice_library",
    "pack_history",
    "pinned_host_shardings",
    "schemes",
    "steer_bounds",
    "step",
    "unpack_history",
]
