"""Synthetic textured scenes with exact ground truth (see :mod:`casp_hloc.synthetic.scene`)."""
from .scene import (Quad, Scene, Tracks, View, backproject, intrinsics, look_at, make_scene,
                    make_texture, orbit_views, project, random_views, write_images)
from .hloc_files import write_tracks

__all__ = ["Quad", "Scene", "Tracks", "View", "backproject", "intrinsics", "look_at", "make_scene",
           "make_texture", "orbit_views", "project", "random_views", "write_images",
           "write_tracks"]
