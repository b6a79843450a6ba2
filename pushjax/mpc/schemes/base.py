"""What every sampling scheme shares, and the registry that finds a scheme by name.

A scheme decides how one MPC step turns rolled-out candidates into the plan it sends: a fixed
library searched by its best member (:mod:`~pushjax.mpc.schemes.lattice`), Gaussian samples
weighted by their cost (:mod:`~pushjax.mpc.schemes.mppi`), or a refitted distribution
(:mod:`~pushjax.mpc.schemes.cem`). It never rolls out a model itself: it hands candidates to an
:class:`~pushjax.mpc.evaluators.Evaluator`, which knows how K rollouts run on this device.

A new scheme is one file in this package: a :class:`Scheme` subclass decorated with
:func:`register`, with its settings as a small frozen config class (``Config``), which becomes the
section of :class:`~pushjax.mpc.MPCConfig` named like the scheme. The package imports every module
in it, so nothing else needs an edit. Like hydrax's algorithms, a scheme writes ``init`` (the state
it carries from step to step; most carry none beyond the warm start) and ``update``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp


class Plan(NamedTuple):
    """One step's choice. ``plan (H, 2)``: the control sequence to send (speed m/s, steer rad),
    before the controller clips it; ``costs (N,)``: the costs of the candidates it was chosen from
    (``inf`` where a rollout was not finite); ``best ()``: the index of the cheapest of them;
    ``pick(i)``: world poses (car (H, 3), block (H, 3)) of candidate ``i``; ``state``: the scheme's
    state for the next step (a pytree of the structure :meth:`Scheme.init` gave)."""

    plan: jax.Array
    costs: jax.Array
    best: jax.Array
    pick: Callable[[jax.Array], tuple[jax.Array, jax.Array]]
    state: Any = None


class Scheme:
    """A sampling scheme, built once per :class:`~pushjax.mpc.MPC` (outside the jitted step).

    ``config``: the MPC's :class:`~pushjax.mpc.MPCConfig`; ``bounds``: (min, max) steering, rad.
    Subclasses set :attr:`name` (and :attr:`Config`, the class of their config section), and write
    :meth:`update` (and :meth:`init` for a state of their own, :meth:`check` for settings that
    depend on each other, :attr:`num_candidates` where it is not ``config.samples``).
    """

    name: ClassVar[str]
    Config: ClassVar[type | None] = None  # its section of MPCConfig (a frozen Validated dataclass)

    def __init__(self, config, bounds: tuple[float, float]):
        self.config, self.bounds = config, bounds
        self.settings: Any = getattr(config, self.name, None)  # this scheme's config section

    @classmethod
    def check(cls, config) -> None:
        """Raises :class:`~pushjax.config.ConfigError` for settings this scheme cannot run."""

    @property
    def num_candidates(self) -> int:
        """K, the candidates one step rolls out."""
        return self.config.samples

    def init(self) -> Any:
        """The state this scheme carries between steps (a pytree of arrays; None: nothing)."""
        return None

    def update(self, evaluator, nominal: jax.Array, key: jax.Array, state: Any) -> Plan:
        """The plan for this step from the warm start ``nominal (H, 2)``, a fresh PRNG ``key`` and
        the scheme's ``state`` (from :meth:`init`, then from the last step's :class:`Plan`)."""
        raise NotImplementedError

    @property
    def fixed_speed(self) -> bool:
        """Whether this scheme never changes the warm start's speeds itself (no speed noise): with
        ``mpc.landing`` its warm start then drives at the landing profile's speeds, which follow the
        block's progress (rather than at the last plan's, which would only ever slow down)."""
        return False

    @staticmethod
    def cap_speeds(u: jax.Array, cap: jax.Array | None) -> jax.Array:
        """Controls ``u (..., H, 2)`` with each step's speed at most ``cap (H,)`` m/s (``mpc.landing``'s
        profile, :attr:`pushjax.mpc.evaluators.Evaluator.speed_cap`); ``u`` itself where ``cap`` is None.
        A scheme that builds its own candidates applies it to them."""
        return u if cap is None else u.at[..., 0].set(jnp.minimum(u[..., 0], cap))

    def clip(self, u: jax.Array) -> jax.Array:
        """Controls ``u (..., 2)`` clipped to the speed range and the steering bounds."""
        c = self.config
        return jnp.stack(
            [jnp.clip(u[..., 0], c.speed_min, c.speed_max), jnp.clip(u[..., 1], self.bounds[0], self.bounds[1])],
            axis=-1,
        )


_SCHEMES: dict[str, type[Scheme]] = {}


def register(cls: type[Scheme]) -> type[Scheme]:
    """Class decorator: makes ``cls`` the scheme named ``cls.name`` (``mpc.scheme``)."""
    if not isinstance(getattr(cls, "name", None), str) or not cls.name:
        raise ValueError(f"scheme class {cls.__name__} needs a non-empty string name")
    _SCHEMES[cls.name] = cls
    return cls


def get(name: str) -> type[Scheme]:
    """The scheme class registered as ``name``; a ValueError naming the registered ones otherwise."""
    try:
        return _SCHEMES[name]
    except KeyError:
        raise ValueError(
            f"mpc.scheme={name!r} is not a registered scheme; expected one of " + ", ".join(repr(n) for n in names())
        ) from None


def names() -> tuple[str, ...]:
    """The registered schemes' names, in registration order."""
    return tuple(_SCHEMES)
