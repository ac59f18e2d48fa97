"""The depth sensor: pinhole intrinsics and projection (`pinhole`), depth frames on disk (`depth_io`)."""
from .pinhole import Camera, CameraConfigError, backproject_depth, pixel_rays, project_points

__all__ = ["Camera", "CameraConfigError", "backproject_depth", "pixel_rays", "project_points"]
