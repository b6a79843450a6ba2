"""The control loop's motion-capture source kinds, built from their ``source`` config mappings."""

from __future__ import annotations

from collections.abc import Mapping

from hardware.confio import ConfigError
from hardware.mocap import motioncapture_source, natnet, ros

BUILDERS = {"natnet": natnet, "ros": ros, "motioncapture": motioncapture_source}
MOCAP_KINDS = tuple(BUILDERS)


def build_mocap_source(spec: Mapping):
    """The source of ``spec["kind"]`` (one of :data:`MOCAP_KINDS`); an unknown field is a
    :class:`hardware.confio.ConfigError` naming it."""
    module = BUILDERS[spec["kind"]]
    allowed = module.FIELDS
    extra = sorted(set(spec) - set(allowed) - {"kind"})
    if extra:
        raise ConfigError(
            f"source.{extra[0]}: unknown field for kind {spec['kind']}; expected one of {', '.join(allowed)}"
        )
    return module.build(spec)
