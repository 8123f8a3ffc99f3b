"""Scenes a ``hoi-serve`` session can ask for, and the coarse copy the viewer draws.

A session's ``scene`` frame names a server preset, a sequence of a store the server was started
with, or uploads a mesh. :class:`SceneCatalog` turns each into a
:class:`~mob_builder.scene.base.Scene` within the server's limits (upload bytes, scene voxels),
or raises :class:`~hoi_controller.serve.protocol.ProtocolError` naming the field.

Built-in presets (world z up, metres; the floor's top at z = 0, everything outside a volume is
solid to the controller, so each covers the space agents walk in):

* ``floor``: an open 12 m x 12 m floor;
* ``pillars``: the same floor with a ring of six 40 cm x 40 cm x 2 m pillars 2.5 m from the centre.

The scene sources of ``mob_builder.scene.load_scene_source`` (its presets, meshes) are used
when that loader is present.
"""

from __future__ import annotations

import base64
import binascii
import tempfile
from pathlib import Path

import numpy as np

from hoi_controller.serve.protocol import MeshUpload, ProtocolError, SetScene
from mob_builder.errors import MobError
from mob_builder.grid import VoxelGrid
from mob_builder.scene import Scene, StaticScene

#: Voxel edge (m) of the built-in presets.
PRESET_UNIT = 0.05
#: Most cells per axis of the viewer's coarse copy of a scene.
VIEW_CELLS_PER_AXIS = 96
#: Most solid cells sent to the viewer (surface cells first; the rest are left out).
MAX_VIEW_CELLS = 40_000


def _floor_grid(half: float = 6.0, top: float = 2.4, unit: float = PRESET_UNIT) -> VoxelGrid:
    n = int(round(2 * half / unit))
    below = 4  # solid layers under z = 0
    return VoxelGrid((-half, -half, -below * unit), unit, (n, n, below + int(round(top / unit))))


def floor_scene(name: str = "floor") -> StaticScene:
    """An open floor: solid below z = 0, free above, 12 m x 12 m centred on the origin."""
    grid = _floor_grid()
    volume = np.zeros(grid.shape, dtype=bool)
    volume[:, :, :4] = True
    return StaticScene(volume, grid, name=name)


def pillars_scene() -> StaticScene:
    """:func:`floor_scene` with six 0.4 m x 0.4 m x 2 m pillars on a 2.5 m ring about the origin."""
    scene = floor_scene("pillars")
    volume, grid = scene.volume, scene.grid
    origin, unit = np.asarray(grid.origin), grid.unit

    def cells(lo: float, hi: float, axis: int) -> slice:  # voxels whose centres lie in [lo, hi)
        return slice(int(np.ceil((lo - origin[axis]) / unit - 0.5)), int(np.ceil((hi - origin[axis]) / unit - 0.5)))

    for angle in np.arange(6) * np.pi / 3:
        cx, cy = 2.5 * np.cos(angle), 2.5 * np.sin(angle)
        volume[cells(cx - 0.2, cx + 0.2, 0), cells(cy - 0.2, cy + 0.2, 1), cells(0.0, 2.0, 2)] = True
    return StaticScene(volume, grid, name="pillars")


BUILTIN_PRESETS = {"floor": floor_scene, "pillars": pillars_scene}


def _source_loader():
    """``mob_builder.scene.load_scene_source`` when this build has it, else None."""
    import mob_builder.scene as scene_package

    return getattr(scene_package, "load_scene_source", None)


class SceneCatalog:
    """Resolves a session's ``scene`` frame to a :class:`~mob_builder.scene.base.Scene`.

    ``store``: the MOB store (path or URL) whose sequence ids sessions may name, or None;
    ``max_mesh_bytes``: largest uploaded mesh file; ``max_scene_voxels``: largest scene volume.
    Built-in presets are made once and shared by every session (scenes are read-only).
    """

    def __init__(self, store: str | None = None, max_mesh_bytes: int = 8 << 20,
                 max_scene_voxels: int = 64 << 20) -> None:
        self.store, self.max_mesh_bytes, self.max_scene_voxels = store, max_mesh_bytes, max_scene_voxels
        self._cache: dict[str, Scene] = {}
        self._store = None

    def presets(self) -> list[str]:
        """The built-in presets, then :mod:`mob_builder.scene`'s (dynamic ones among them)."""
        names = list(BUILTIN_PRESETS)
        try:
            from mob_builder.scene.yaml_scene import PRESETS
        except ImportError:  # a build without the scene sources
            return names
        return names + sorted(n for n in PRESETS if n not in names)

    def resolve(self, request: SetScene) -> Scene:
        """The scene ``request`` asks for (blocking: callers run it off the event loop)."""
        if request.preset is not None:
            return self._preset(request.preset)
        if request.sequence is not None:
            return self._sequence(request.sequence)
        return self._mesh(request.mesh)

    def _preset(self, name: str) -> Scene:
        if name in self._cache:
            return self._cache[name]
        if name in BUILTIN_PRESETS:
            scene = BUILTIN_PRESETS[name]()
        else:
            loader = _source_loader()
            if loader is None or name not in self.presets():
                raise ProtocolError("preset", f"unknown preset {name!r}; this server has {', '.join(self.presets())}")
            try:
                scene = loader(name, max_voxels=self.max_scene_voxels)  # refused before allocating
            except MobError as exc:
                raise ProtocolError("preset", str(exc)) from None
        self._check_size(scene, "preset")
        self._cache[name] = scene
        return scene

    def _sequence(self, sequence_id: str) -> Scene:
        if self.store is None:
            raise ProtocolError("sequence", "this server was started without a store (--store)")
        try:
            if self._store is None:
                from mob_builder.store.reader import MobStore

                self._store = MobStore(str(self.store))
            scene = StaticScene.from_store(self._store, sequence_id)
        except (MobError, KeyError) as exc:
            raise ProtocolError("sequence", f"{sequence_id!r}: {exc}") from None
        self._check_size(scene, "sequence")
        return scene

    def _mesh(self, mesh: MeshUpload) -> Scene:
        # base64 is 4 characters per 3 bytes: refuse before decoding anything too large
        if len(mesh.data) > (self.max_mesh_bytes + 2) // 3 * 4:
            raise ProtocolError("mesh.data", f"mesh over the {self.max_mesh_bytes:,}-byte upload limit")
        try:
            raw = base64.b64decode(mesh.data, validate=True)
        except (binascii.Error, ValueError):
            raise ProtocolError("mesh.data", "not valid base64") from None
        loader = _source_loader()
        if loader is None:
            raise ProtocolError("mesh", "this server cannot voxelize meshes (mob_builder.scene.load_scene_source "
                                "is missing from this build)")
        with tempfile.TemporaryDirectory(prefix="hoi-serve-mesh-") as folder:
            path = Path(folder) / f"upload.{mesh.format}"
            path.write_bytes(raw)
            try:
                # the loader refuses a grid over the server's limit before allocating it
                scene = loader(str(path), unit=mesh.unit, max_voxels=self.max_scene_voxels)
            except MobError as exc:
                raise ProtocolError("mesh", str(exc).replace(str(path), "uploaded mesh")) from None
            except Exception as exc:  # a parser's own error on a hostile file: named, never raised on
                raise ProtocolError("mesh", f"uploaded mesh cannot be read ({type(exc).__name__})") from None
        self._check_size(scene, "mesh")
        return scene

    def _check_size(self, scene: Scene, field: str) -> None:
        _, grid = scene.grid_at(0.0)
        if grid.num_voxels > self.max_scene_voxels:
            raise ProtocolError(field, f"scene of {grid.num_voxels:,} voxels is over this server's limit of "
                                f"{self.max_scene_voxels:,}")


def scene_view(scene: Scene, t: float = 0.0, max_cells: int = MAX_VIEW_CELLS) -> dict:
    """What the viewer draws of ``scene`` at ``t`` (s): the grid's ``origin``/``unit``/``shape``
    and a coarse copy (each axis at most :data:`VIEW_CELLS_PER_AXIS` cells, a cell solid when
    any of its voxels is) as the ``[i, j, k]`` indices of its solid cells that touch free space,
    at most ``max_cells`` of them (lowest z last to go)."""
    volume, grid = scene.grid_at(t)
    factor = max(1, int(np.ceil(max(volume.shape) / VIEW_CELLS_PER_AXIS)))
    pad = [(0, (-s) % factor) for s in volume.shape]
    padded = np.pad(volume, pad, constant_values=False)
    sx, sy, sz = (s // factor for s in padded.shape)
    coarse = padded.reshape(sx, factor, sy, factor, sz, factor).any(axis=(1, 3, 5))
    free = ~coarse
    exposed = np.zeros_like(coarse)
    for axis in range(3):  # a solid cell with a free face-neighbour inside the grid
        for shift in (1, -1):
            neighbour = np.roll(free, shift, axis=axis)
            edge = [slice(None)] * 3
            edge[axis] = 0 if shift == 1 else -1
            neighbour[tuple(edge)] = False
            exposed |= neighbour
    cells = np.argwhere(coarse & exposed)
    truncated = len(cells) > max_cells
    if truncated:  # keep the highest cells: the floor's underside matters least
        cells = cells[np.argsort(-cells[:, 2], kind="stable")[:max_cells]]
    return {"name": scene.name, "origin": [float(v) for v in grid.origin], "unit": float(grid.unit),
            "shape": [int(v) for v in grid.shape], "dynamic": bool(scene.dynamic),
            "view_origin": [float(v) for v in grid.origin], "view_unit": float(grid.unit * factor),
            "view_cells": cells.astype(int).tolist(), "view_truncated": bool(truncated)}
