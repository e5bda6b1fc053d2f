"""Procedural trimesh worlds with semantic classes and procedural materials (DESIGN.md section 2)."""

from navwm.scenes.builder import BuilderConfig, SceneBuilder, display_mesh, scene_digest
from navwm.scenes.families import FAMILIES, FamilyInfo, build_scene
from navwm.scenes.scene import Material, OccupancyGrid, Scene

__all__ = [
    "FAMILIES",
    "BuilderConfig",
    "FamilyInfo",
    "Material",
    "OccupancyGrid",
    "Scene",
    "SceneBuilder",
    "build_scene",
    "display_mesh",
    "scene_digest",
]
