"""Scenes: cameras, images and initial points from COLMAP models and transforms.json files."""

from genls_cli.scenes.camera import Camera, make_camera, target_size
from genls_cli.scenes.scene import Scene, load_scene

__all__ = ["Camera", "Scene", "load_scene", "make_camera", "target_size"]
