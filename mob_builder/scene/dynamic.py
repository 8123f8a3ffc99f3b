"""Dynamic scenes: static geometry plus rigid moving parts, occupancy re-sampled at any time.

Paper section 3.5: dynamic scenes work because occupancy is re-sampled every step. A
:class:`DynamicScene` holds the static geometry as one voxel volume and each moving part
voxelized **once** in its own rest frame: ``inside`` (a bool volume at half the scene unit, True
where the voxel centre is inside the part) and ``samples`` (points on its surface, at most
:data:`SAMPLE_SPACING` voxels apart). At time ``t`` a part's pose ``x -> R(t) x + p(t)``
(:class:`Motion`) maps the world voxel centres of its posed box back into the rest frame (a
nearest lookup in ``inside``) and its surface samples forward into the world voxels they fall
in; both are array operations on the scene's device, so a step costs no re-meshing.

Motions: ``rotate`` (about an axis through a centre at a constant rate), ``slide`` (along a
polyline at a constant speed, looping or back and forth) and ``keyframes`` (translations
interpolated linearly, rotations by slerp, held before the first and after the last key).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mob_builder.canonical.volumes import SceneVolumes, grid_coordinates
from mob_builder.grid import VoxelGrid
from mob_builder.rotations import axis_angle_to_quat, quat_slerp, quat_to_matrix
from mob_builder.scene.base import SCENE_FORMAT, Scene, SceneError

#: Largest spacing (voxels of the scene unit) of a moving part's surface samples.
SAMPLE_SPACING = 0.4
#: A moving part's rest-frame ``inside`` volume is this many times finer than the scene unit.
INSIDE_REFINE = 2
#: Most surface samples a moving part may need (12 bytes each, posed every step).
MAX_SAMPLES = 20_000_000
#: Bounds on a rotating part's speed (degrees per second; 0 = still).
MIN_DEG_PER_S = 1e-6
MAX_DEG_PER_S = 3600.0
#: Most moving parts a saved dynamic scene may have.
MAX_SAVED_PARTS = 256


# --- motions ------------------------------------------------------------------------------------


def _vector(value, n: int, where: str) -> np.ndarray:
    try:
        out = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: expected {n} numbers, got {value!r}") from None
    if out.shape != (n,) or not np.isfinite(out).all():
        raise SceneError(f"{where}: expected {n} finite numbers, got {value!r}")
    return out


def _number(value, where: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: expected a number, got {value!r}") from None
    if not math.isfinite(out):
        raise SceneError(f"{where}: expected a finite number, got {value!r}")
    return out


def _keys(spec, allowed: set[str], where: str, required: tuple[str, ...] = ()) -> dict:
    if not isinstance(spec, dict):
        raise SceneError(f"{where}: expected a mapping, got {type(spec).__name__}")
    unknown = sorted(set(spec) - allowed)
    if unknown:
        raise SceneError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    missing = [k for k in required if k not in spec]
    if missing:
        raise SceneError(f"{where}: missing key(s) {missing}")
    return spec


class Motion:
    """A rigid motion: :meth:`pose` gives ``(R [3, 3], p [3])`` with ``x(t) = R x_rest + p`` (m, s)."""

    kind = ""

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def to_dict(self) -> dict:
        raise NotImplementedError

    def sample_times(self) -> np.ndarray:
        """Times (s) whose poses bound where the part can go (for sizing the grid)."""
        raise NotImplementedError

    @staticmethod
    def from_dict(spec, where: str) -> Motion:
        spec = _keys(spec, {"rotate", "slide", "keyframes"}, where)
        if len(spec) != 1:
            raise SceneError(f"{where}: give exactly one of rotate, slide or keyframes")
        (kind, body), = spec.items()
        return {"rotate": Rotate, "slide": Slide, "keyframes": Keyframes}[kind].parse(body, f"{where}.{kind}")


@dataclass
class Rotate(Motion):
    """Rotation about ``axis`` through ``center`` (m) at ``deg_per_s``, starting at ``phase_deg``."""

    axis: np.ndarray
    center: np.ndarray
    deg_per_s: float
    phase_deg: float = 0.0
    kind = "rotate"

    @classmethod
    def parse(cls, spec, where: str) -> Rotate:
        spec = _keys(spec, {"axis", "center", "deg_per_s", "phase_deg"}, where, ("deg_per_s",))
        axis = _vector(spec.get("axis", [0, 0, 1]), 3, f"{where}.axis")
        if np.linalg.norm(axis) == 0:
            raise SceneError(f"{where}.axis: must not be zero")
        speed = _number(spec["deg_per_s"], f"{where}.deg_per_s")
        # a tiny non-zero speed makes the period 360 / speed overflow to inf (and the swept grid NaN)
        if speed != 0 and not MIN_DEG_PER_S <= abs(speed) <= MAX_DEG_PER_S:
            raise SceneError(f"{where}.deg_per_s: must be 0 (still) or between {MIN_DEG_PER_S:g} and "
                             f"{MAX_DEG_PER_S:g} in magnitude, got {speed!r}")
        return cls(axis / np.linalg.norm(axis), _vector(spec.get("center", [0, 0, 0]), 3, f"{where}.center"),
                   speed, _number(spec.get("phase_deg", 0), where))

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        angle = math.radians(self.phase_deg + self.deg_per_s * t)
        rotation = quat_to_matrix(axis_angle_to_quat(self.axis * angle))
        return rotation, self.center - rotation @ self.center

    def to_dict(self) -> dict:
        return {"rotate": {"axis": self.axis.tolist(), "center": self.center.tolist(), "deg_per_s": self.deg_per_s,
                           "phase_deg": self.phase_deg}}

    def sample_times(self) -> np.ndarray:
        if self.deg_per_s == 0:
            return np.zeros(1)
        return np.linspace(0, 360.0 / abs(self.deg_per_s), 73)


@dataclass
class Slide(Motion):
    """Translation along the polyline ``path [K, 3]`` (m, offsets from the rest pose; the first
    point is usually 0) at ``speed`` m/s; ``mode`` ``pingpong`` (back and forth) or ``loop``."""

    path: np.ndarray
    speed: float
    mode: str = "pingpong"
    kind = "slide"

    @classmethod
    def parse(cls, spec, where: str) -> Slide:
        spec = _keys(spec, {"path", "speed", "mode"}, where, ("path", "speed"))
        try:
            path = np.asarray(spec["path"], dtype=np.float64)
        except (TypeError, ValueError):
            raise SceneError(f"{where}.path: expected a list of [x, y, z] points") from None
        if path.ndim != 2 or path.shape[1] != 3 or len(path) < 2 or not np.isfinite(path).all():
            raise SceneError(f"{where}.path: expected two or more finite [x, y, z] points")
        mode = spec.get("mode", "pingpong")
        if mode not in ("pingpong", "loop"):
            raise SceneError(f"{where}.mode: {mode!r} is not 'pingpong' or 'loop'")
        speed = _number(spec["speed"], f"{where}.speed")
        if speed <= 0:
            raise SceneError(f"{where}.speed: must be positive")
        return cls(path, speed, mode)

    def _arc(self) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.path, axis=0), axis=1))])

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        arc = self._arc()
        length = arc[-1]
        s = (self.speed * t) % (2 * length if self.mode == "pingpong" else length) if length > 0 else 0.0
        if self.mode == "pingpong" and s > length:
            s = 2 * length - s
        offset = np.array([np.interp(s, arc, self.path[:, k]) for k in range(3)])
        return np.eye(3), offset

    def to_dict(self) -> dict:
        return {"slide": {"path": self.path.tolist(), "speed": self.speed, "mode": self.mode}}

    def sample_times(self) -> np.ndarray:
        return self._arc() / self.speed


@dataclass
class Keyframes(Motion):
    """Poses at ``times [K]`` (s, increasing): ``translations [K, 3]`` (m) and unit quaternions
    ``rotations [K, 4]`` (w, x, y, z) about the world origin; linear / slerp between keys."""

    times: np.ndarray
    translations: np.ndarray
    rotations: np.ndarray
    kind = "keyframes"

    @classmethod
    def parse(cls, spec, where: str) -> Keyframes:
        if not isinstance(spec, list) or not spec:
            raise SceneError(f"{where}: expected a list of keys {{t, translate, rotate_z_deg | quat}}")
        times, moves, quats = [], [], []
        for n, key in enumerate(spec):
            at = f"{where}[{n}]"
            key = _keys(key, {"t", "translate", "rotate_z_deg", "quat"}, at, ("t",))
            times.append(_number(key["t"], f"{at}.t"))
            moves.append(_vector(key.get("translate", [0, 0, 0]), 3, f"{at}.translate"))
            if "quat" in key and "rotate_z_deg" in key:
                raise SceneError(f"{at}: give quat or rotate_z_deg, not both")
            if "quat" in key:
                q = _vector(key["quat"], 4, f"{at}.quat")
                if np.linalg.norm(q) == 0:
                    raise SceneError(f"{at}.quat: must not be zero")
                quats.append(q / np.linalg.norm(q))
            else:
                angle = math.radians(_number(key.get("rotate_z_deg", 0), f"{at}.rotate_z_deg"))
                quats.append(np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]))
        times = np.asarray(times)
        if (np.diff(times) <= 0).any():
            raise SceneError(f"{where}: key times must increase, got {times.tolist()}")
        return cls(times, np.stack(moves), np.stack(quats))

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        k = int(np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 1))
        if k == len(self.times) - 1 or t <= self.times[0]:
            k2, w = (k, 0.0)
        else:
            k2, w = k + 1, (t - self.times[k]) / (self.times[k + 1] - self.times[k])
        q = quat_slerp(self.rotations[k], self.rotations[k2], w)
        return quat_to_matrix(q), (1 - w) * self.translations[k] + w * self.translations[k2]

    def to_dict(self) -> dict:
        return {"keyframes": [{"t": float(t), "translate": m.tolist(), "quat": q.tolist()}
                              for t, m, q in zip(self.times, self.translations, self.rotations)]}

    def sample_times(self) -> np.ndarray:
        return np.linspace(self.times[0], self.times[-1], 4 * len(self.times) + 1)


# --- moving parts -------------------------------------------------------------------------------


@dataclass
class MovingPart:
    """A part voxelized once in its rest frame (world frame at pose identity).

    ``inside [a, b, c]`` bool on ``grid`` (rest frame, unit = scene unit / INSIDE_REFINE): voxel
    centres inside the part; ``samples [S, 3]`` float32 m: points on its surface.
    """

    name: str
    inside: np.ndarray
    grid: VoxelGrid
    samples: np.ndarray
    motion: Motion

    @classmethod
    def from_mesh(cls, name: str, mesh, motion: Motion, unit: float) -> MovingPart:
        from mob_builder.scene.mesh import clean_mesh
        from mob_builder.scene.voxels import mesh_grid
        from mob_builder.scene.winding import inside_voxels

        mesh = clean_mesh(mesh, name)
        fine = unit / INSIDE_REFINE
        lower, upper = mesh.bounds
        grid = mesh_grid(lower, upper, fine, name, margin=fine, floor=None)
        grid = VoxelGrid(grid.origin, fine, (grid.shape[0], grid.shape[1],
                                             int(math.ceil((upper[2] + fine - grid.origin[2]) / fine))))
        coords = grid_coordinates(mesh.vertices, np.asarray(grid.origin), fine)
        inside = inside_voxels(coords, mesh.faces, mesh.part, grid.shape)
        from mob_builder.scene.raster import surface_points

        area = 0.5 * np.linalg.norm(np.cross(*(mesh.vertices[mesh.faces[:, k]] - mesh.vertices[mesh.faces[:, 0]]
                                               for k in (1, 2))), axis=1).sum()
        if area / (SAMPLE_SPACING * unit) ** 2 > MAX_SAMPLES:
            raise SceneError(f"{name}: a moving part of {area:.1f} m^2 needs more than {MAX_SAMPLES:,} surface "
                             f"samples at {unit} m; use a coarser unit or a simpler part")
        samples = surface_points(mesh.vertices[mesh.faces], SAMPLE_SPACING * unit)
        return cls(name, inside, grid, samples.astype(np.float32), motion)

    def posed_bounds(self) -> np.ndarray:
        """``[2, 3]`` box (m) holding the part at every pose of :meth:`Motion.sample_times`."""
        lo, hi = np.asarray(self.grid.origin), self.grid.upper
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        posed = []
        for t in self.motion.sample_times():
            rotation, offset = self.motion.pose(float(t))
            posed.append(corners @ rotation.T + offset)
        posed = np.concatenate(posed)
        return np.stack([posed.min(0), posed.max(0)])


# --- the scene ----------------------------------------------------------------------------------


class DynamicScene(Scene):
    """Static volume ``base [X, Y, Z]`` bool on ``grid`` plus moving parts, re-sampled per call."""

    dynamic = True

    def __init__(self, base: np.ndarray, grid: VoxelGrid, parts: list[MovingPart], name: str = "") -> None:
        base = np.asarray(base, dtype=bool)
        if tuple(base.shape) != tuple(grid.shape):
            raise SceneError(f"scene {name or '(unnamed)'}: base shape {base.shape} != grid shape {grid.shape}")
        for part in parts:
            if abs(part.grid.unit * INSIDE_REFINE - grid.unit) > 1e-9 * grid.unit:
                raise SceneError(f"scene {name}: part {part.name!r} was voxelized at {part.grid.unit} m, "
                                 f"not {grid.unit / INSIDE_REFINE} m")
        # flat sample indices are formed in float32 when exact (below 2**24 padded voxels)
        self._index_dtype = torch.float32 if int(np.prod(np.asarray(grid.shape) + 2)) < 2 ** 24 else torch.float64
        self.base, self.grid, self.parts, self.name, self.unit = base, grid, parts, name, grid.unit
        self._device: dict[str, dict] = {}

    def _on(self, device) -> dict:
        key = str(device or "cpu")
        state = self._device.get(key)
        if state is None:
            dev = torch.device(key)
            padded = np.pad(self.base, 1, constant_values=True)  # the solid border the lookups expect
            state = self._device[key] = {
                "device": dev,
                "padded": torch.as_tensor(padded, device=dev),
                # a free border around each part's rest volume: lookups clamp onto it, unmasked
                "inside": [torch.as_tensor(np.pad(p.inside, 1), device=dev) for p in self.parts],
                "samples": [torch.as_tensor(np.ascontiguousarray(p.samples.T), device=dev) for p in self.parts],
                "shapes": torch.tensor([self.grid.shape], dtype=torch.int64, device=dev),
                "origins": torch.tensor([self.grid.origin], dtype=torch.float64, device=dev),
                "units": torch.tensor([self.grid.unit], dtype=torch.float64, device=dev),
                "starts": torch.zeros(1, dtype=torch.int64, device=dev),
            }
        return state

    def _solid(self, t: float, device) -> tuple[torch.Tensor, dict]:
        """Padded dense ``[X + 2, Y + 2, Z + 2]`` bool at ``t`` (border solid)."""
        state = self._on(device)
        out = state["padded"].clone()
        for part, inside, samples in zip(self.parts, state["inside"], state["samples"]):
            rotation, offset = part.motion.pose(float(t))
            self._mark_part(out, part, inside, samples, rotation, offset, state["device"])
        return out, state

    def _mark_part(self, padded: torch.Tensor, part: MovingPart, inside: torch.Tensor, samples: torch.Tensor,
                   rotation: np.ndarray, offset: np.ndarray, device) -> None:
        grid, unit = self.grid, self.grid.unit
        origin = np.asarray(grid.origin)
        shape = np.asarray(grid.shape)
        # surface: samples posed into the world voxels they fall in
        # posed by components (a [S, 3] @ [3, 3] matmul is slow on CPU for so thin a matrix)
        scale = 1.0 / unit
        shift = (offset - origin) * scale
        # an index outside the grid is clamped onto the padded volume's border, solid anyway:
        # no mask and no compaction per step. The flat index is formed in floating point (exact:
        # see __init__) and converted once.
        ix, iy, iz = (torch.floor(samples[0] * float(rotation[k, 0] * scale) + samples[1] * float(rotation[k, 1] * scale)
                                  + samples[2] * float(rotation[k, 2] * scale) + float(shift[k] + 1.0))
                      .clamp_(0, int(shape[k]) + 1).to(self._index_dtype) for k in range(3))
        flat = (ix.mul_(float(shape[1] + 2)).add_(iy)).mul_(float(shape[2] + 2)).add_(iz)
        padded.view(-1)[flat.to(torch.int64)] = True
        # inside: world centres of the posed box looked up in the rest frame
        lo, hi = np.asarray(part.grid.origin), part.grid.upper
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        posed = corners @ rotation.T + offset
        first = np.clip(np.floor((posed.min(0) - origin) / unit).astype(np.int64), 0, shape)
        last = np.clip(np.ceil((posed.max(0) - origin) / unit).astype(np.int64), 0, shape)
        if (last <= first).any():
            return
        axes = [torch.arange(int(first[a]), int(last[a]), device=device, dtype=torch.float32) for a in range(3)]
        fine = part.grid.unit
        local_origin = torch.as_tensor(np.asarray(part.grid.origin), dtype=torch.float32, device=device)
        rt = torch.as_tensor(rotation.T, dtype=torch.float32, device=device)
        # centre c = origin + (i + 0.5) unit; rest point = R^T (c - p); local index = floor((x - o_l) / fine)
        base = torch.as_tensor(origin - offset, dtype=torch.float32, device=device)
        ci = [base[a] + (axes[a] + 0.5) * unit for a in range(3)]
        lshape = inside.shape  # padded by one free voxel: rest index i is padded index i + 1
        if abs(rotation[2, 2] - 1.0) < 1e-9:  # rotation about z: one 2-D map per column, one per layer
            cx, cy = torch.meshgrid(ci[0], ci[1], indexing="ij")
            lx = torch.floor((rt[0, 0] * cx + rt[0, 1] * cy - local_origin[0]) / fine + 1).clamp_(0, lshape[0] - 1)
            ly = torch.floor((rt[1, 0] * cx + rt[1, 1] * cy - local_origin[1]) / fine + 1).clamp_(0, lshape[1] - 1)
            lz = torch.floor((ci[2] - local_origin[2]) / fine + 1).clamp_(0, lshape[2] - 1).to(torch.int64)
            columns = inside.view(lshape[0] * lshape[1], lshape[2])
            picked = columns[(lx * lshape[1] + ly).to(torch.int64).reshape(-1)]
            hit = picked[:, lz].view(*lx.shape, -1)
        else:
            cx, cy, cz = torch.meshgrid(ci[0], ci[1], ci[2], indexing="ij")
            rest = [rt[k, 0] * cx + rt[k, 1] * cy + rt[k, 2] * cz for k in range(3)]
            li = [torch.floor((rest[k] - local_origin[k]) / fine + 1).clamp_(0, lshape[k] - 1).to(torch.int64)
                  for k in range(3)]
            hit = inside[li[0], li[1], li[2]]
        box = padded[1 + int(first[0]):1 + int(last[0]), 1 + int(first[1]):1 + int(last[1]),
                     1 + int(first[2]):1 + int(last[2])]
        box |= hit

    def occupancy_at(self, t: float = 0.0, device=None) -> SceneVolumes:
        solid, state = self._solid(t, device)
        # built in the padded dense form the lookups read: no packing and unpacking per step
        return SceneVolumes._padded(solid.view(-1), state["starts"], state["shapes"], state["origins"],
                                    state["units"])

    def grid_at(self, t: float = 0.0) -> tuple[np.ndarray, VoxelGrid]:
        solid, _ = self._solid(t, "cpu")
        return solid[1:-1, 1:-1, 1:-1].numpy().copy(), self.grid

    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        members = {"format": np.int64(SCENE_FORMAT), "kind": np.str_("dynamic"), "name": np.str_(self.name),
                   "bits": np.packbits(self.base.reshape(-1)), "shape": np.asarray(self.grid.shape, dtype=np.int64),
                   "origin": np.asarray(self.grid.origin, dtype=np.float64), "unit": np.float64(self.grid.unit),
                   "parts": np.int64(len(self.parts))}
        for n, part in enumerate(self.parts):
            members.update({
                f"part{n}_name": np.str_(part.name), f"part{n}_bits": np.packbits(part.inside.reshape(-1)),
                f"part{n}_shape": np.asarray(part.grid.shape, dtype=np.int64),
                f"part{n}_origin": np.asarray(part.grid.origin, dtype=np.float64),
                f"part{n}_samples": np.asarray(part.samples, dtype=np.float32),
                f"part{n}_motion": np.str_(json.dumps(part.motion.to_dict())),
            })
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:  # written beside and renamed: a reader never sees half a file
            np.savez_compressed(f, **members)
        os.replace(tmp, path)
        return path


def read_dynamic(path: Path, base: np.ndarray, grid: VoxelGrid, name: str, max_voxels: int) -> DynamicScene:
    """The moving parts of the saved dynamic scene ``path`` (base volume and grid already read).

    Every member's size is checked before it is decompressed: a part's ``inside`` bits against
    its shape, its samples against :data:`MAX_SAMPLES`. The base volume and the parts together
    hold at most ``max_voxels`` voxels, the parts at most :data:`MAX_SAMPLES` samples, and there
    are at most :data:`MAX_SAVED_PARTS` parts."""
    from mob_builder.scene.base import MAX_SCENE_FIELD_BYTES, read_scene_members

    count_parts = int(read_scene_members(path, ("parts",), MAX_SCENE_FIELD_BYTES)["parts"])
    if not 0 <= count_parts <= MAX_SAVED_PARTS:
        raise SceneError(f"{path}: {count_parts} moving parts (0 to {MAX_SAVED_PARTS} allowed)")
    parts, voxels, total_samples = [], base.size, 0
    for n in range(count_parts):
        fields = read_scene_members(path, tuple(f"part{n}_{k}" for k in ("name", "shape", "origin", "motion")),
                                    MAX_SCENE_FIELD_BYTES)
        shape = tuple(int(v) for v in np.asarray(fields[f"part{n}_shape"]).reshape(-1))
        origin = np.asarray(fields[f"part{n}_origin"], dtype=np.float64).reshape(-1)
        if len(shape) != 3 or min(shape) < 1 or origin.shape != (3,) or not np.isfinite(origin).all():
            raise SceneError(f"{path}: part {n} has shape {shape} / origin {origin.tolist()}, not a 3-D grid")
        count = shape[0] * shape[1] * shape[2]
        voxels += count
        if voxels > max_voxels:
            raise SceneError(f"{path}: the volume and parts 0-{n} are {voxels:,} voxels together "
                             f"(limit {max_voxels:,})")
        bits = np.asarray(read_scene_members(path, (f"part{n}_bits",), (count + 7) // 8)[f"part{n}_bits"])
        if bits.dtype != np.uint8 or bits.size != (count + 7) // 8:
            raise SceneError(f"{path}: part {n} bits do not fill a {shape} volume")
        samples = np.asarray(read_scene_members(path, (f"part{n}_samples",), 12 * MAX_SAMPLES)[f"part{n}_samples"])
        if samples.dtype != np.float32 or samples.ndim != 2 or samples.shape[1] != 3 \
                or not np.isfinite(samples).all():
            raise SceneError(f"{path}: part {n} samples must be finite float32 [S, 3]")
        total_samples += len(samples)
        if total_samples > MAX_SAMPLES:
            raise SceneError(f"{path}: parts 0-{n} have {total_samples:,} surface samples (limit {MAX_SAMPLES:,})")
        try:
            motion_spec = json.loads(str(fields[f"part{n}_motion"]))
        except json.JSONDecodeError as exc:
            raise SceneError(f"{path}: part {n} motion is not JSON ({exc})") from None
        motion = Motion.from_dict(motion_spec, f"{path}: part {n} motion")
        inside = np.unpackbits(bits, count=count).astype(bool).reshape(shape)
        part_grid = VoxelGrid(tuple(origin), grid.unit / INSIDE_REFINE, shape)
        parts.append(MovingPart(str(fields[f"part{n}_name"]), inside, part_grid, samples, motion))
    return DynamicScene(base, grid, parts, name=name)
