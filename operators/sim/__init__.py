"""Synthetic office scenes with exact ground truth (issue 3)."""

from operators.sim.scene import RENDERER_VERSION, RenderedFrame, Scene, load_scene
from operators.sim.spec import SceneError

__all__ = ["RENDERER_VERSION", "RenderedFrame", "Scene", "SceneError", "load_scene"]
