"""One loader for every kind of scene a command line names: :func:`load_scene_source`."""

from __future__ import annotations

import os
from pathlib import Path

from mob_builder.conventions import DEFAULT_UNIT
from mob_builder.scene.base import MAX_SCENE_VOXELS, Scene, SceneError, load_scene

#: Suffixes read as YAML scene descriptions.
YAML_SUFFIXES = (".yaml", ".yml")


def load_scene_source(source: str | os.PathLike, unit: float | None = None, up: str = "z", units: str = "m",
                      floor=None, max_voxels: int = MAX_SCENE_VOXELS, margin: float | None = None) -> Scene:
    """A :class:`~mob_builder.scene.base.Scene` from any of:

    * a saved scene (``.npz`` written by :meth:`Scene.save`; ``unit`` and the rest are ignored);
    * a mesh (``.obj``, ``.glb``/``.gltf``, ``.ply``, ``.stl``, ``.off``) voxelized at ``unit`` m
      (file units ``units``, up axis ``up``);
    * a point cloud (``.ply`` without faces, ``.npz`` with ``points``);
    * a YAML scene (:mod:`~mob_builder.scene.yaml_scene`; ``unit`` overrides the file's);
    * a preset name (``revolving-door``, ``sliding-obstacle``).

    ``unit`` (m): the voxel edge; None: a YAML scene's or preset's own, else ``DEFAULT_UNIT`` (4 cm).

    ``floor``: None (none; a YAML scene's or a scan's own default), ``"auto"`` or a height (m).
    Raises :class:`SceneError` naming the source and the problem.
    """
    from mob_builder.scene.mesh import MESH_SUFFIXES, SceneMeshError, load_mesh
    from mob_builder.scene.points import load_points, points_scene
    from mob_builder.scene.voxels import DEFAULT_MARGIN, mesh_scene
    from mob_builder.scene.yaml_scene import PRESETS, load_scene_yaml, preset_scene

    margin = DEFAULT_MARGIN if margin is None else margin
    own_unit, unit = unit, DEFAULT_UNIT if unit is None else unit  # YAML scenes and presets have their own
    text = str(source)
    if text in PRESETS and not Path(text).exists():
        return preset_scene(text, unit=own_unit, max_voxels=max_voxels)
    path = Path(source)
    if not path.is_file():
        raise SceneError(f"{path}: no such scene file, and not a preset ({', '.join(sorted(PRESETS))})")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        import numpy as np

        try:
            with np.load(path, allow_pickle=False) as data:
                members = set(data.files)
        except (OSError, ValueError) as exc:
            raise SceneError(f"{path}: not a readable scene, mesh or point cloud ({exc})") from None
        if "points" in members and "format" not in members:
            return points_scene(load_points(path, units, up), unit, floor=floor or "auto", margin=margin,
                                max_voxels=max_voxels, name=path.stem)
        return load_scene(path, max_voxels=max_voxels)
    if suffix in YAML_SUFFIXES:
        return load_scene_yaml(path, unit=own_unit, floor=floor, max_voxels=max_voxels)
    if suffix in MESH_SUFFIXES:
        try:
            mesh = load_mesh(path, units=units, up=up)
        except SceneMeshError as exc:
            if suffix == ".ply" and "holds no triangles" in str(exc):  # a scan's vertices only
                return points_scene(load_points(path, units, up), unit, floor=floor or "auto", margin=margin,
                                    max_voxels=max_voxels, name=path.stem)
            raise
        return mesh_scene(mesh, unit, floor=floor, margin=margin, max_voxels=max_voxels, name=path.stem)
    raise SceneError(f"{path}: {suffix or 'no suffix'} is not a scene (.npz), mesh ({', '.join(MESH_SUFFIXES)}), "
                     f"point cloud (.ply, .npz) or YAML scene")
