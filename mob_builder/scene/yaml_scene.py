"""Scenes described in YAML (static meshes plus moving parts) and the presets.

::

    name: lobby                 # optional
    unit: 0.04                  # m (default 0.04; a --unit on the command line overrides it)
    floor: 0.0                  # auto | none | a height in m (default none)
    bounds: [[-5, -5, -0.1], [5, 5, 2.6]]   # optional, m; else the geometry's reach + margin
    margin: 1.0                 # m of free space around the geometry when bounds is not given
    static:                     # geometry that never moves
      - mesh: room.glb          # relative to the YAML file
        up: y                   # z (default) | y
        units: m                # m | cm | mm
        translate: [0, 0, 0]    # m, after rotate_z_deg
        rotate_z_deg: 0
      - box: {min: [1, 1, 0], max: [2, 2, 1]}
    moving:
      - name: door
        box: {min: [0, -0.175, 0], max: [1.5, 0.175, 2.2]}   # or mesh: ... (as above)
        motion:                 # exactly one of:
          rotate: {axis: [0, 0, 1], center: [0, 0, 0], deg_per_s: 15, phase_deg: 0}
          # slide: {path: [[0, 0, 0], [4, 0, 0]], speed: 0.5, mode: pingpong}   # or loop
          # keyframes: [{t: 0, translate: [0, 0, 0], rotate_z_deg: 0}, {t: 2, translate: [1, 0, 0]}]

Unknown keys, a part without geometry and unreadable meshes are refused with the file and the
key named. Presets (:data:`PRESETS`): ``revolving-door`` (the paper's demo: three doors 35 cm
thick reaching 1.5 m from the axis, turning at 15 deg/s about z, in a wall, on a floor, in a
10 m x 10 m scene) and ``sliding-obstacle`` (a 1 m x 0.5 m x 1 m box sliding 6 m back and forth
at 0.5 m/s across a 10 m x 10 m floor).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from mob_builder.conventions import DEFAULT_UNIT
from mob_builder.scene.base import MAX_SCENE_VOXELS, SceneError, StaticScene
from mob_builder.scene.dynamic import DynamicScene, Motion, MovingPart
from mob_builder.scene.mesh import SceneMesh, SceneMeshError, concatenate, load_mesh
from mob_builder.scene.spec import finite_number, finite_vector, spec_keys
from mob_builder.scene.voxels import DEFAULT_MARGIN, fill_floor, floor_height, mesh_grid, voxelize_mesh

_TOP_KEYS = {"name", "unit", "floor", "bounds", "margin", "static", "moving"}
_GEOMETRY_KEYS = {"mesh", "box", "up", "units", "translate", "rotate_z_deg"}

PRESETS: dict[str, dict] = {
    "revolving-door": {
        "name": "revolving-door", "unit": 0.04, "floor": 0.0, "bounds": [[-5, -5, -0.08], [5, 5, 2.6]],
        "static": [{"box": {"min": [-5.0, -0.1, 0.0], "max": [-1.6, 0.1, 2.4]}},
                   {"box": {"min": [1.6, -0.1, 0.0], "max": [5.0, 0.1, 2.4]}}],
        "moving": [{"name": f"door{n}", "box": {"min": [0.0, -0.175, 0.0], "max": [1.5, 0.175, 2.2]},
                    "motion": {"rotate": {"axis": [0, 0, 1], "center": [0, 0, 0], "deg_per_s": 15.0,
                                          "phase_deg": 120.0 * n + 90.0}}} for n in range(3)],
    },
    "sliding-obstacle": {
        "name": "sliding-obstacle", "unit": 0.04, "floor": 0.0, "bounds": [[-5, -5, -0.08], [5, 5, 2.6]],
        "moving": [{"name": "box", "box": {"min": [-3.5, -0.25, 0.0], "max": [-2.5, 0.25, 1.0]},
                    "motion": {"slide": {"path": [[0, 0, 0], [6, 0, 0]], "speed": 0.5, "mode": "pingpong"}}}],
    },
}


def box_mesh(lower, upper, name: str = "box") -> SceneMesh:
    """A closed box (m), faces pointing outward."""
    import trimesh

    mesh = trimesh.creation.box(bounds=np.array([lower, upper], dtype=np.float64))
    return SceneMesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64), name)


def _geometry(spec: dict, where: str, folder: Path) -> SceneMesh:
    if ("mesh" in spec) == ("box" in spec):
        raise SceneError(f"{where}: a part needs exactly one of 'mesh' or 'box' (its geometry)")
    if "box" in spec:
        body = spec_keys(spec["box"], {"min", "max"}, f"{where}.box", ("min", "max"))
        lower, upper = finite_vector(body["min"], 3, f"{where}.box.min"), finite_vector(body["max"], 3, f"{where}.box.max")
        if (upper <= lower).any():
            raise SceneError(f"{where}.box: max {upper.tolist()} must exceed min {lower.tolist()} on every axis")
        mesh = box_mesh(lower, upper)
    else:
        path = Path(str(spec["mesh"]))
        path = path if path.is_absolute() else folder / path
        try:
            mesh = load_mesh(path, units=str(spec.get("units", "m")), up=str(spec.get("up", "z")))
        except SceneMeshError as exc:
            raise SceneError(f"{where}: {exc}") from None
    angle = math.radians(finite_number(spec.get("rotate_z_deg", 0.0), f"{where}.rotate_z_deg"))
    rotation = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]])
    return mesh.transformed(rotation, finite_vector(spec.get("translate", [0, 0, 0]), 3, f"{where}.translate"))


def scene_from_spec(spec, where: str, folder: Path = Path("."), unit: float | None = None, floor=None,
                    max_voxels: int = MAX_SCENE_VOXELS):
    """A :class:`DynamicScene` (or a :class:`StaticScene` when nothing moves) from a parsed YAML mapping.

    ``unit`` / ``floor`` override the file's. ``where`` (the file) prefixes every message.
    """
    spec = spec_keys(spec, _TOP_KEYS, where)
    unit = finite_number(unit if unit is not None else spec.get("unit", DEFAULT_UNIT), f"{where}: unit")
    if unit <= 0:
        raise SceneError(f"{where}: unit must be positive, got {unit}")
    static_specs = spec.get("static") or []
    moving_specs = spec.get("moving") or []
    if not isinstance(static_specs, list) or not isinstance(moving_specs, list):
        raise SceneError(f"{where}: 'static' and 'moving' must be lists")
    if not static_specs and not moving_specs:
        raise SceneError(f"{where}: no geometry (neither 'static' nor 'moving' parts)")
    statics = []
    for n, part in enumerate(static_specs):
        at = f"{where}: static[{n}]"
        statics.append(_geometry(spec_keys(part, _GEOMETRY_KEYS, at), at, folder))
    static = concatenate(statics, "static") if statics else None
    from mob_builder.scene.mesh import clean_mesh

    static = clean_mesh(static, f"{where}: static") if static is not None else None
    parts = []
    for n, part in enumerate(moving_specs):
        at = f"{where}: moving[{n}]"
        part = spec_keys(part, _GEOMETRY_KEYS | {"name", "motion"}, at, ("motion",))
        name = str(part.get("name", f"part{n}"))
        geometry = _geometry({k: v for k, v in part.items() if k not in ("name", "motion")}, at, folder)
        parts.append(MovingPart.from_mesh(name, geometry, Motion.from_dict(part["motion"], f"{at}.motion"), unit))
    floor_spec = floor if floor is not None else spec.get("floor")
    height = floor_height(floor_spec, static if static is not None else concatenate([]), unit, where) \
        if not (floor_spec == "auto" and static is None) else None
    if "bounds" in spec:
        try:
            bounds = np.asarray(spec["bounds"], dtype=np.float64)
        except (TypeError, ValueError):
            bounds = None
        if bounds is None or bounds.shape != (2, 3) or not np.isfinite(bounds).all() or (bounds[1] <= bounds[0]).any():
            raise SceneError(f"{where}: bounds must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with max > min")
        origin = np.floor(bounds[0] / unit) * unit
        shape = np.maximum(np.ceil((bounds[1] - origin) / unit - 1e-9), 1).astype(np.int64)
        count = float(np.prod(shape))
        if count > max_voxels:
            raise SceneError(f"{where}: bounds at {unit} m are {count:,.0f} voxels (limit {max_voxels:,})")
        from mob_builder.grid import VoxelGrid

        grid = VoxelGrid(tuple(origin), unit, tuple(int(v) for v in shape))
    else:
        reach = [p.posed_bounds() for p in parts] + ([static.bounds] if static is not None else [])
        reach = np.concatenate(reach)
        grid = mesh_grid(reach.min(0), reach.max(0), unit, where,
                         margin=finite_number(spec.get("margin", DEFAULT_MARGIN), f"{where}: margin"), floor=height,
                         max_voxels=max_voxels)
    base = voxelize_mesh(static, grid) if static is not None else np.zeros(grid.shape, dtype=bool)
    if height is not None:
        fill_floor(base, grid, height)
    name = str(spec.get("name", Path(where).stem))
    if not parts:
        return StaticScene(base, grid, name=name)
    return DynamicScene(base, grid, parts, name=name)


def load_scene_yaml(path: str | os.PathLike, unit: float | None = None, floor=None,
                    max_voxels: int = MAX_SCENE_VOXELS):
    """A scene from a YAML file (see the module docstring)."""
    import yaml

    path = Path(path)
    try:
        spec = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise SceneError(f"{path}: not a readable YAML scene ({type(exc).__name__}: {exc})") from None
    return scene_from_spec(spec, str(path), path.parent, unit=unit, floor=floor, max_voxels=max_voxels)


def preset_scene(name: str, unit: float | None = None, max_voxels: int = MAX_SCENE_VOXELS):
    """One of :data:`PRESETS` by name."""
    if name not in PRESETS:
        raise SceneError(f"no scene preset {name!r}; presets: {sorted(PRESETS)}")
    return scene_from_spec(PRESETS[name], f"preset {name}", unit=unit, max_voxels=max_voxels)
