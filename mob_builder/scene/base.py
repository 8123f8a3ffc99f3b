"""The :class:`Scene` interface and the static scene: one occupancy volume for all time.

A scene volume is a boolean ``[X, Y, Z]`` array, ``True`` = solid, on a
:class:`~mob_builder.grid.VoxelGrid` (origin: world position in metres of voxel ``(0, 0, 0)``'s
min corner; unit: voxel edge in metres; z up). Everything outside the volume is solid to every
lookup (:mod:`mob_builder.canonical.volumes`), so a scene must cover the space agents move in.

Saved scenes are ``.npz`` files read with ``allow_pickle=False``: ``format`` (int), ``kind``
(``"static"``, or ``"dynamic"``: :mod:`mob_builder.scene.dynamic` adds the moving parts), ``bits`` (``np.packbits`` of the C-order volume), ``shape [3]`` int64,
``origin [3]`` float64 (m), ``unit`` float64 (m) and ``name``. They load without the meshes or
the store they were made from.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from mob_builder.canonical.volumes import SceneVolumes
from mob_builder.errors import MobError
from mob_builder.grid import VoxelGrid

#: Version of the saved-scene ``.npz`` layout.
SCENE_FORMAT = 1
#: Largest scene volume made or loaded (voxels): 512 M bools are 512 MB dense, 64 MB packed.
MAX_SCENE_VOXELS = 512 * 1024 * 1024


class SceneError(MobError, ValueError):
    """A scene that cannot be made or read; the message names the file or field and the problem."""


class Scene:
    """The world as occupancy, possibly changing with time.

    Subclasses implement :meth:`occupancy_at`. ``unit`` (m) is the voxel edge of every volume
    the scene returns; ``dynamic`` is False when every time gives the same volume (callers may
    then sample it once).
    """

    name: str = ""
    unit: float
    dynamic: bool = False

    def occupancy_at(self, t: float = 0.0, device=None) -> SceneVolumes:
        """The scene at time ``t`` (s) as one volume (``len() == 1``), on ``device``."""
        raise NotImplementedError

    def grid_at(self, t: float = 0.0) -> tuple[np.ndarray, VoxelGrid]:
        """The scene at ``t`` (s) as a dense ``[X, Y, Z]`` bool volume and its grid."""
        raise NotImplementedError

    def save(self, path: str | os.PathLike) -> Path:
        """Write the scene to ``path`` (``.npz``) so that :func:`load_scene` reads it back."""
        raise NotImplementedError


class StaticScene(Scene):
    """One volume for all time: ``volume [X, Y, Z]`` bool (True = solid) on ``grid``."""

    def __init__(self, volume: np.ndarray, grid: VoxelGrid, name: str = "") -> None:
        volume = np.asarray(volume)
        if volume.dtype != bool:
            raise SceneError(f"scene {name or '(unnamed)'}: volume must be bool, got {volume.dtype}")
        if tuple(volume.shape) != tuple(grid.shape):
            raise SceneError(f"scene {name or '(unnamed)'}: volume shape {volume.shape} != grid shape {grid.shape}")
        self.volume, self.grid, self.name, self.unit = volume, grid, name, grid.unit
        self._volumes: dict[str, SceneVolumes] = {}

    def occupancy_at(self, t: float = 0.0, device=None) -> SceneVolumes:
        key = str(device or "cpu")
        volumes = self._volumes.get(key)
        if volumes is None:  # prepared once per device; the lookups keep their dense forms on it
            volumes = self._volumes[key] = SceneVolumes.from_dense([self.volume], [self.grid.origin],
                                                                  [self.grid.unit], device=device)
        return volumes

    def grid_at(self, t: float = 0.0) -> tuple[np.ndarray, VoxelGrid]:
        return self.volume, self.grid

    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:  # written beside and renamed: a reader never sees half a file
            np.savez_compressed(f, format=np.int64(SCENE_FORMAT), kind=np.str_("static"),
                                bits=np.packbits(self.volume.reshape(-1)),
                                shape=np.asarray(self.grid.shape, dtype=np.int64),
                                origin=np.asarray(self.grid.origin, dtype=np.float64),
                                unit=np.float64(self.grid.unit), name=np.str_(self.name))
        os.replace(tmp, path)
        return path

    @classmethod
    def from_store(cls, store, sequence_id: str) -> StaticScene:
        """The scene volume of MOB sequence ``sequence_id`` of ``store`` (a path, URL or ``MobStore``)."""
        from mob_builder.store.reader import MobStore

        if not isinstance(store, MobStore):
            store = MobStore(str(store))
        shard, row = store.find(sequence_id)
        sequence = store.read(shard, row)
        return cls(np.asarray(sequence.scene, dtype=bool), sequence.grid, name=sequence_id)


#: Largest member of a saved scene besides its volumes and samples (bytes): format, shape,
#: origin, names, a part's motion JSON.
MAX_SCENE_FIELD_BYTES = 16 * 1024**2
#: Room an npy header takes besides its data (bytes; numpy pads headers to 64 or 4096).
NPY_HEADER_BYTES = 4096


def read_scene_members(path: Path, names: tuple[str, ...], max_bytes: int, first: bool = False) -> dict:
    """The members ``names`` of the saved scene ``path`` (an npz), each of at most ``max_bytes``
    of data: read through :func:`mob_builder.corpora.readers.read_npz`, which checks every
    member's uncompressed size and npy header before decompressing it (no zip bomb is unpacked).
    A missing member or an unreadable file raises :class:`SceneError` naming the file
    (``first``: the first read of the file, "not a readable scene file")."""
    from mob_builder.corpora.readers import read_npz
    from mob_builder.errors import SourceError

    limit = max_bytes + NPY_HEADER_BYTES
    try:
        data = read_npz(path, optional=names, max_member_bytes=limit, max_file_bytes=limit * len(names))
    except SourceError as exc:
        what = "not a readable scene file" if first else "damaged scene file"
        raise SceneError(f"{path}: {what} ({exc.reason})") from None
    for name in names:
        if name not in data:
            raise SceneError(f"{path}: not a saved scene (no {name!r} member)")
    return data


def load_scene(path: str | os.PathLike, max_voxels: int = MAX_SCENE_VOXELS) -> Scene:
    """A scene saved by :meth:`Scene.save` (``.npz``, read without unpickling; every member's
    size is checked against what its fields allow before it is decompressed)."""
    path = Path(path)
    data = read_scene_members(path, ("format", "kind"), MAX_SCENE_FIELD_BYTES, first=True)
    try:
        version = int(data["format"])
        if version != SCENE_FORMAT:
            raise SceneError(f"{path}: scene format {version}; this reader knows {SCENE_FORMAT}")
        kind = str(data["kind"])
        if kind not in ("static", "dynamic"):
            raise SceneError(f"{path}: scene kind {kind!r} is not one this reader knows")
        data = read_scene_members(path, ("shape", "origin", "unit"), MAX_SCENE_FIELD_BYTES)
        shape = tuple(int(v) for v in np.asarray(data["shape"]).reshape(-1))
        origin = np.asarray(data["origin"], dtype=np.float64).reshape(-1)
        unit = float(data["unit"])
        if len(shape) != 3 or min(shape) < 1 or origin.shape != (3,):
            raise SceneError(f"{path}: shape {shape} / origin {origin.tolist()} are not a 3-D grid")
        if not (math.isfinite(unit) and unit > 0) or not np.isfinite(origin).all():
            raise SceneError(f"{path}: unit {unit} / origin {origin.tolist()} must be finite (unit > 0)")
        count = shape[0] * shape[1] * shape[2]
        if count > max_voxels:
            raise SceneError(f"{path}: a {shape} volume is {count:,} voxels (limit {max_voxels:,})")
        bits = np.asarray(read_scene_members(path, ("bits",), (count + 7) // 8)["bits"])
        if bits.dtype != np.uint8 or bits.size != (count + 7) // 8:
            raise SceneError(f"{path}: 'bits' holds {bits.size} {bits.dtype} values; a {shape} volume needs "
                             f"{(count + 7) // 8} uint8")
        from mob_builder.corpora.readers import read_npz

        names = read_npz(path, optional=("name",), max_member_bytes=MAX_SCENE_FIELD_BYTES).get("name")
        name = str(names) if names is not None else path.stem
        volume = np.unpackbits(bits, count=count).astype(bool).reshape(shape)
        grid = VoxelGrid(tuple(origin), unit, shape)
        if kind == "dynamic":
            from mob_builder.scene.dynamic import read_dynamic

            return read_dynamic(path, volume, grid, name, max_voxels)
    except (ValueError, TypeError, KeyError, OSError) as exc:
        if isinstance(exc, SceneError):
            raise
        raise SceneError(f"{path}: damaged scene file ({type(exc).__name__}: {exc})") from None
    return StaticScene(volume, grid, name=name)
