"""How an MPC step's K candidates are rolled out and scored, independent of the scheme.

* :class:`Robust` (``robust``): ``mpc.robust`` on: any model in M worlds, scored by a risk.
* :class:`XLA` (``xla``): any model, vectorised with ``vmap``; obstacles and split candidates.
* :class:`FusedGPU` (``fused_gpu``): the stable model's rollouts and cost in one Pallas kernel.
* :class:`FusedCPU` (``fused_cpu``): the same as one XLA loop over the horizon, for CPUs.

:func:`select` picks the first of :data:`EVALUATORS` that applies to a controller (its model,
``mpc.fused_kernel``, the backend); ``MPC(...).evaluator`` says which one it uses.
"""

from pushjax.mpc.evaluators.base import Evaluator, rollouts
from pushjax.mpc.evaluators.fused_cpu import FusedCPU
from pushjax.mpc.evaluators.fused_gpu import FusedGPU
from pushjax.mpc.evaluators.robust import Robust
from pushjax.mpc.evaluators.xla import XLA

EVALUATORS: tuple[type[Evaluator], ...] = (Robust, FusedGPU, FusedCPU, XLA)  # in order of preference


def select(mpc) -> type[Evaluator]:
    """The evaluator class for ``mpc``'s steps: the first of :data:`EVALUATORS` that applies."""
    return next(e for e in EVALUATORS if e.applies(mpc))


__all__ = ["EVALUATORS", "Evaluator", "FusedCPU", "FusedGPU", "Robust", "XLA", "rollouts", "select"]
