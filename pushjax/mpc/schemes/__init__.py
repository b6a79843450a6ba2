"""Sampling schemes of the MPC, found by name (``mpc.scheme``): lattice, mppi, cem.

    from pushjax.mpc import schemes
    schemes.names()         # ('lattice', 'mppi', 'cem')
    schemes.get("mppi")     # the MPPI class

See :mod:`pushjax.mpc.schemes.base` for what a scheme writes and how a new one registers.
"""

from pushjax.mpc.schemes.base import Plan, Scheme, get, names, register
from pushjax.mpc.schemes.cem import CEM, CEMConfig
from pushjax.mpc.schemes.lattice import Lattice, LatticeConfig, lattice_library
from pushjax.mpc.schemes.mppi import MPPI, MPPIConfig

__all__ = [
    "CEM",
    "CEMConfig",
    "Lattice",
    "LatticeConfig",
    "MPPI",
    "MPPIConfig",
    "Plan",
    "Scheme",
    "get",
    "lattice_library",
    "names",
    "register",
]
