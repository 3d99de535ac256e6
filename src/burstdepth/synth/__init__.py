"""Synthetic hand-held bursts with exact depth, poses and exposures, for tests and benchmarks."""

from .burst import (
    EV_CYCLE,
    SyntheticBurst,
    exposure_offsets,
    generate_burst,
    hand_shake,
    project_reference_points,
    reference_point_visibility,
    simulate_capture,
    synthetic_intrinsics,
)
from .scene import SCENE_KINDS, Box, Rectangle, Scene, Sphere, random_scene
from .textures import Texture, random_texture

__all__ = [
    "EV_CYCLE",
    "SCENE_KINDS",
    "Box",
    "Rectangle",
    "Scene",
    "Sphere",
    "SyntheticBurst",
    "Texture",
    "exposure_offsets",
    "generate_burst",
    "hand_shake",
    "project_reference_points",
    "random_scene",
    "random_texture",
    "reference_point_visibility",
    "simulate_capture",
    "synthetic_intrinsics",
]
