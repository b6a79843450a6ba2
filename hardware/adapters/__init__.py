"""Actuator adapters of the car side, built by name from a config mapping.

``{"kind": "log", "path": ...}``, ``{"kind": "mushr", "bridge_host": ..., "bridge_port": ...,
"mapping": {...}}``, ``{"kind": "sim_link", "host": ..., "port": ...}``,
``{"kind": "mujoco", "mjcf": ..., "mocap_port": ...}``, ``{"kind": "ros", "publish": "vesc", ...}``
(ROS 1 topics through the actuator node), ``{"kind": "vesc_serial", "port": "/dev/ttyACM0", ...}``
(the VESC's serial line, no ROS). The modules are imported on demand, so the log and MuSHR adapters
never load MuJoCo, and only ``vesc_serial`` needs pyserial.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Mapping
from typing import Any

from hardware.adapters.base import Adapter, guarded_apply
from hardware.confio import ConfigError

KINDS = {
    "log": ("hardware.adapters.log", "LogAdapter"),
    "mushr": ("hardware.adapters.mushr", "MushrAdapter"),
    "sim_link": ("hardware.adapters.sim", "SimLinkAdapter"),
    "mujoco": ("hardware.adapters.sim", "MujocoAdapter"),
    "ros": ("hardware.adapters.ros", "RosAdapter"),
    "vesc_serial": ("hardware.adapters.vesc_serial", "VescSerialAdapter"),
}

__all__ = ["Adapter", "KINDS", "guarded_apply", "make_adapter"]


def make_adapter(spec: Mapping[str, Any], path: str = "adapter") -> Adapter:
    """Builds the adapter ``spec["kind"]`` with the other keys as its arguments; unknown kinds or
    arguments raise ConfigError naming the field."""
    spec = dict(spec)
    kind = spec.pop("kind", None)
    if kind not in KINDS:
        raise ConfigError(f"{path}.kind={kind!r} is not an adapter; expected one of {', '.join(KINDS)}")
    module, name = KINDS[kind]
    cls = getattr(importlib.import_module(module), name)
    params = inspect.signature(cls.__init__).parameters
    for key in spec:
        if key not in params or key == "self":
            allowed = ", ".join(p for p in params if p != "self")
            raise ConfigError(f"{path}.{key}: unknown field for adapter '{kind}'; expected one of {allowed}")
    missing = [
        p.name
        for p in params.values()
        if p.name != "self" and p.default is inspect.Parameter.empty and p.name not in spec
    ]
    if missing:
        raise ConfigError(f"{path}.{missing[0]}: required for adapter '{kind}'")
    return cls(**spec)
