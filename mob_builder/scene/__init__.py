"""Scenes for the controller: the world as occupancy (True = solid), at any time.

One type, :class:`~mob_builder.scene.base.Scene`, is what the rollout engine, ``hoi-generate``,
``hoi-eval`` and ``hoi-serve`` read: ``scene.occupancy_at(t)`` (t in seconds) returns a
one-volume :class:`~mob_builder.canonical.volumes.SceneVolumes` (origin m, unit m, shape,
world frame z up), the form ``canonical_occupancy`` and the field look up.

* :mod:`~mob_builder.scene.base`: the :class:`Scene` interface, :class:`StaticScene` (one
  volume: from a dense array, a saved ``.npz`` or a MOB sequence), saving and loading.
* :mod:`~mob_builder.scene.sources`: :func:`load_scene_source`, the one loader the command
  lines call (saved scene, mesh, point cloud, YAML scene or preset name).
* :mod:`~mob_builder.scene.mesh` (loading, units, up axis, cleaning), :mod:`~mob_builder.scene.raster`
  (surface voxels), :mod:`~mob_builder.scene.winding` (inside), :mod:`~mob_builder.scene.voxels`
  (meshes as scenes, floors, grid budget), :mod:`~mob_builder.scene.points` (scans),
  :mod:`~mob_builder.scene.dynamic` (moving parts), :mod:`~mob_builder.scene.yaml_scene`
  (YAML scenes, presets), :mod:`~mob_builder.scene.render` (pictures).
"""

from mob_builder.scene.base import MAX_SCENE_VOXELS, SCENE_FORMAT, Scene, SceneError, StaticScene, load_scene
from mob_builder.scene.sources import load_scene_source

__all__ = ["SCENE_FORMAT", "MAX_SCENE_VOXELS", "Scene", "SceneError", "StaticScene", "load_scene",
           "load_scene_source"]
