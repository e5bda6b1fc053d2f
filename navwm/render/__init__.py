"""Pinhole ray-cast renderer (RGB, metric z-depth, semantics) for benchmark scenes."""

from navwm.render.camera import CameraIntrinsics, camera_axes, camera_rays, pose_rays, project_points
from navwm.render.raycast import RayHits, RenderConfig, Renderer, RenderOutput

__all__ = [
    "CameraIntrinsics",
    "RayHits",
    "RenderConfig",
    "RenderOutput",
    "Renderer",
    "camera_axes",
    "camera_rays",
    "pose_rays",
    "project_points",
]
