"""nord scene v1 records (specs/scene_schema.md) and their storage."""

from nord_verl.scenes.scene import EgoState, Scene, SceneFormatError

__all__ = ["EgoState", "Scene", "SceneFormatError"]
