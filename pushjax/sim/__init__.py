"""The MJX simulator of the MuSHR car, its bumper and the block; policies and data generation."""

from pushjax.sim.scene import PhysicsConfig, SceneConfig, build_mjcf, preset, PRESETS

__all__ = ["PhysicsConfig", "SceneConfig", "build_mjcf", "preset", "PRESETS"]
