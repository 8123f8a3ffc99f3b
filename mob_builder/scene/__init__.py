"""Scenes for the controller: the world as occupancy (True = solid), at any time.

One type, :class:`~mob_builder.scene.base.Scene`, is what the rollout engine, ``hoi-generate``,
``hoi-eval`` and ``hoi-serve`` read: ``scene.occupancy_at(t)`` (t in seconds) returns a
one-volume :class:`~mob_builder.canonical.volumes.SceneVolumes` (origin m, unit m, shape,
world frame z up), the form ``canonical_occupancy`` and the field look up.

* :mod:`~mob_builder.scene.base`: the :class:`Scene` interface, :class:`StaticScene` (one
  volume: from a dense array, a saved ``.npz`` or a MOB sequence), saving and loading.
"""

from mob_builder.scene.base import SCENE_FORMAT, MAX_SCENE_VOXELS, Scene, SceneError, StaticScene, load_scene

__all__ = ["SCENE_FORMAT", "MAX_SCENE_VOXELS", "Scene", "SceneError", "StaticScene", "load_scene"]
