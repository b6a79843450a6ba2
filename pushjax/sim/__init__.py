"""The MJX simulator of the MuSHR car, its bumper and the block; policies and data generation."""

from pushjax.sim.scene import PRESETS, PhysicsConfig, SceneConfig, build_mjcf, preset

__all__ = ["PhysicsConfig", "SceneConfig", "build_mjcf", "preset", "PRESETS"]
