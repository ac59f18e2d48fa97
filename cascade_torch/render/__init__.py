"""Synthetic depth: the capsule-body rasteriser (`raster`) and Kinect sensor noise (`noise`)."""
from .. import BACKGROUND
from .raster import DepthRenderer, render

__all__ = ["BACKGROUND", "DepthRenderer", "render"]
