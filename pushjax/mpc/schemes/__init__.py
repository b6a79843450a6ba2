"""Sampling schemes of the MPC, found by name (``mpc.scheme``): lattice, mppi, cem, and any other
module of this package (each is imported here, and registers itself).

    from pushjax.mpc import schemes
    schemes.names()         # ('cem', 'lattice', 'mppi')
    schemes.get("mppi")     # the MPPI class

See :mod:`pushjax.mpc.schemes.base` for what a scheme writes and how a new one registers.
"""

import importlib
import pkgutil

from pushjax.mpc.schemes.base import Plan, Scheme, get, names, register
from pushjax.mpc.schemes.cem import CEM, CEMConfig
from pushjax.mpc.schemes.lattice import Lattice, LatticeConfig, lattice_library
from pushjax.mpc.schemes.mppi import MPPI, MPPIConfig

# Every module of this package is a scheme that registers itself on import: a new one is one file.
for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")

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
