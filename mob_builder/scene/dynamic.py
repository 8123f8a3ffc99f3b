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
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mob_builder.canonical.volumes import SceneVolumes, grid_coordinates
from mob_builder.grid import VoxelGrid
from mob_builder.rotations import quat_slerp, quat_to_matrix
from mob_builder.scene.base import SCENE_FORMAT, Scene, SceneError
from mob_builder.scene.spec import finite_number, finite_vector, spec_keys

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
#: A dynamic scene keeps the volumes of its latest this many distinct times (per device), at most
#: RECENT_BYTES of them (at least one).
RECENT_TIMES = 4
RECENT_BYTES = 256 * 2 ** 20


# --- motions ------------------------------------------------------------------------------------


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
        spec = spec_keys(spec, {"rotate", "slide", "keyframes"}, where)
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
        spec = spec_keys(spec, {"axis", "center", "deg_per_s", "phase_deg"}, where, ("deg_per_s",))
        axis = finite_vector(spec.get("axis", [0, 0, 1]), 3, f"{where}.axis")
        if np.linalg.norm(axis) == 0:
            raise SceneError(f"{where}.axis: must not be zero")
        speed = finite_number(spec["deg_per_s"], f"{where}.deg_per_s")
        # a tiny non-zero speed makes the period 360 / speed overflow to inf (and the swept grid NaN)
        if speed != 0 and not MIN_DEG_PER_S <= abs(speed) <= MAX_DEG_PER_S:
            raise SceneError(f"{where}.deg_per_s: must be 0 (still) or between {MIN_DEG_PER_S:g} and "
                             f"{MAX_DEG_PER_S:g} in magnitude, got {speed!r}")
        return cls(axis / np.linalg.norm(axis), finite_vector(spec.get("center", [0, 0, 0]), 3, f"{where}.center"),
                   speed, finite_number(spec.get("phase_deg", 0), f"{where}.phase_deg"))

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        # Rodrigues, R = cos I + sin [a]x + (1 - cos) a a^T: called for every part at every step
        angle = math.radians(self.phase_deg + self.deg_per_s * t)
        cos, sin = math.cos(angle), math.sin(angle)
        (x, y, z), c = self.axis.tolist(), 1.0 - cos
        rotation = np.array([[cos + c * x * x, c * x * y - sin * z, c * x * z + sin * y],
                             [c * x * y + sin * z, cos + c * y * y, c * y * z - sin * x],
                             [c * x * z - sin * y, c * y * z + sin * x, cos + c * z * z]])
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
        spec = spec_keys(spec, {"path", "speed", "mode"}, where, ("path", "speed"))
        try:
            path = np.asarray(spec["path"], dtype=np.float64)
        except (TypeError, ValueError):
            raise SceneError(f"{where}.path: expected a list of [x, y, z] points") from None
        if path.ndim != 2 or path.shape[1] != 3 or len(path) < 2 or not np.isfinite(path).all():
            raise SceneError(f"{where}.path: expected two or more finite [x, y, z] points")
        mode = spec.get("mode", "pingpong")
        if mode not in ("pingpong", "loop"):
            raise SceneError(f"{where}.mode: {mode!r} is not 'pingpong' or 'loop'")
        speed = finite_number(spec["speed"], f"{where}.speed")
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
            key = spec_keys(key, {"t", "translate", "rotate_z_deg", "quat"}, at, ("t",))
            times.append(finite_number(key["t"], f"{at}.t"))
            moves.append(finite_vector(key.get("translate", [0, 0, 0]), 3, f"{at}.translate"))
            if "quat" in key and "rotate_z_deg" in key:
                raise SceneError(f"{at}: give quat or rotate_z_deg, not both")
            if "quat" in key:
                q = finite_vector(key["quat"], 4, f"{at}.quat")
                if np.linalg.norm(q) == 0:
                    raise SceneError(f"{at}.quat: must not be zero")
                quats.append(q / np.linalg.norm(q))
            else:
                angle = math.radians(finite_number(key.get("rotate_z_deg", 0), f"{at}.rotate_z_deg"))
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

    def __post_init__(self) -> None:
        # the rest grid's box as centre and half extents (m): posed per step as |R| half about R centre
        lo, hi = np.asarray(self.grid.origin, dtype=np.float64), np.asarray(self.grid.upper, dtype=np.float64)
        self.grid_centre, self.grid_half = 0.5 * (lo + hi), 0.5 * (hi - lo)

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


def _storage_uses(tensor: torch.Tensor) -> int:
    """How many tensors share ``tensor``'s storage (views included); -1 when torch cannot say
    (then a pooled volume is never reused)."""
    count = getattr(torch._C, "_storage_Use_Count", None)
    return -1 if count is None else int(count(tensor.untyped_storage()._cdata))


def _sample_groups(parts: list[MovingPart], device) -> list[tuple[list[int], torch.Tensor]]:
    """The parts' surface samples as batches ``(part indices, [G, 3, S] float32)`` posed together.

    One batch of all parts when padding each to the most samples (with copies of its own first
    sample, which mark a voxel it marks anyway) costs at most a quarter more work; else one
    batch per part. Parts without samples are left out."""
    counts = [len(p.samples) for p in parts]
    members = [n for n, c in enumerate(counts) if c > 0]
    if not members:
        return []
    most = max(counts)
    batches = [members] if most * len(members) <= 1.25 * sum(counts) else [[n] for n in members]
    groups = []
    for batch in batches:
        size = max(counts[n] for n in batch)
        stacked = np.stack([np.concatenate([parts[n].samples, np.repeat(parts[n].samples[:1], size - counts[n], 0)]).T
                            for n in batch]).astype(np.float32)
        groups.append((batch, torch.as_tensor(stacked, device=device)))
    return groups


class DynamicScene(Scene):
    """Static volume ``base [X, Y, Z]`` bool on ``grid`` plus moving parts, re-sampled per call.

    A step touches only the parts' posed boxes: the volume it returns is a pooled copy of the
    padded base in which the boxes the previous use of that copy marked are first restored from
    the base (a copy is reused only once nothing outside this scene holds it: its storage has no
    other user). The volumes of the latest :data:`RECENT_TIMES` distinct times are kept, so the
    rollout's second call at a step's time (its penetration count) costs nothing.
    """

    dynamic = True

    def __init__(self, base: np.ndarray, grid: VoxelGrid, parts: list[MovingPart], name: str = "") -> None:
        base = np.asarray(base, dtype=bool)
        if tuple(base.shape) != tuple(grid.shape):
            raise SceneError(f"scene {name or '(unnamed)'}: base shape {base.shape} != grid shape {grid.shape}")
        for part in parts:
            if abs(part.grid.unit * INSIDE_REFINE - grid.unit) > 1e-9 * grid.unit:
                raise SceneError(f"scene {name}: part {part.name!r} was voxelized at {part.grid.unit} m, "
                                 f"not {grid.unit / INSIDE_REFINE} m")
            # a step restores only the parts' posed boxes: a sample must lie in its part's box
            lo, hi = np.asarray(part.grid.origin), part.grid.upper
            if len(part.samples) and ((part.samples < lo - part.grid.unit).any()
                                      or (part.samples > hi + part.grid.unit).any()):
                raise SceneError(f"scene {name}: part {part.name!r} has surface samples outside its box "
                                 f"{lo.tolist()} - {hi.tolist()} m")
        # flat indices are formed in float32 when exact (below 2**24 padded voxels)
        self._exact32 = int(np.prod(np.asarray(grid.shape) + 2)) < 2 ** 24
        self.base, self.grid, self.parts, self.name, self.unit = base, grid, parts, name, grid.unit
        self._device: dict[str, dict] = {}
        self._lock = threading.Lock()

    def _on(self, device) -> dict:
        key = str(torch.device(device or "cpu"))
        state = self._device.get(key)
        if state is None:
            dev = torch.device(key)
            shape = self.grid.shape
            padded = np.pad(self.base, 1, constant_values=True)  # the solid border the lookups expect
            recent = max(1, min(RECENT_TIMES, RECENT_BYTES // padded.size))
            inside = [np.pad(p.inside, 1) for p in self.parts]  # a free border: lookups clamp onto it, unmasked
            state = self._device[key] = {
                "device": dev,
                "padded": torch.as_tensor(padded, device=dev),
                "inside": [torch.as_tensor(v, device=dev) for v in inside],
                # the same split by layer phase (rest layers INSIDE_REFINE apart), for turns about z
                "layers": [[torch.as_tensor(np.ascontiguousarray(v[:, :, r::INSIDE_REFINE]), device=dev)
                            for r in range(INSIDE_REFINE)] for v in inside],
                "groups": _sample_groups(self.parts, dev),
                # padded voxel index -> flat index
                "weights": torch.tensor([[(shape[1] + 2) * (shape[2] + 2), shape[2] + 2, 1]],
                                        dtype=torch.float32 if self._exact32 else torch.float64, device=dev),
                "ranges": [torch.arange(n, dtype=torch.float32, device=dev) for n in shape],
                "host_ranges": [np.arange(n, dtype=np.float64) for n in shape],
                "shapes": torch.tensor([shape], dtype=torch.int64, device=dev),
                "origins": torch.tensor([self.grid.origin], dtype=torch.float64, device=dev),
                "units": torch.tensor([self.grid.unit], dtype=torch.float64, device=dev),
                "starts": torch.zeros(1, dtype=torch.int64, device=dev),
                "pool": [],  # [padded copy, its storage's use count when only the pool holds it, dirty boxes]
                "recent": OrderedDict(),  # t -> SceneVolumes, latest last
                "recent_size": recent,
            }
        return state

    def _buffer(self, state: dict) -> list:
        """A pooled padded copy of the base nobody else holds, its dirty boxes restored."""
        for entry in state["pool"]:
            buffer, own, dirty = entry
            if own > 0 and _storage_uses(buffer) == own:
                for box in dirty:
                    buffer[box] = state["padded"][box]
                dirty.clear()
                return entry
        buffer = state["padded"].clone()
        entry = [buffer, _storage_uses(buffer), []]
        if len(state["pool"]) < state["recent_size"] + 2:  # the recent volumes and two in flight
            state["pool"].append(entry)
        return entry

    def _solid(self, t: float, state: dict) -> torch.Tensor:
        """Padded dense ``[X + 2, Y + 2, Z + 2]`` bool at ``t`` (border solid), from the pool."""
        padded, _, dirty = self._buffer(state)
        unit, origin, shape = self.grid.unit, np.asarray(self.grid.origin), np.asarray(self.grid.shape)
        poses, boxes = [], []
        for part in self.parts:
            rotation, offset = part.motion.pose(t)
            # the posed box of the part's rest grid in world voxels [below, above), not clipped
            centre, half = rotation @ part.grid_centre + offset, np.abs(rotation) @ part.grid_half
            boxes.append((np.floor((centre - half - origin) / unit).astype(np.int64),
                          np.ceil((centre + half - origin) / unit).astype(np.int64)))
            poses.append((rotation, offset))
        for members, samples in state["groups"]:
            self._mark_samples(padded, samples, [poses[n] for n in members],
                               any((boxes[n][0] < 0).any() or (boxes[n][1] > shape).any() for n in members), state)
        for n, ((rotation, offset), (below, above)) in enumerate(zip(poses, boxes)):
            first, last = np.clip(below, 0, shape), np.clip(above, 0, shape)
            if (last <= first).any():
                continue  # wholly outside the grid: its samples all fell onto the solid border
            dirty.append(tuple(slice(int(a), int(b) + 2) for a, b in zip(first, last)))  # a voxel more each side
            self._mark_inside(padded, n, state, rotation, offset, first, last)
        return padded

    def _mark_samples(self, padded: torch.Tensor, samples: torch.Tensor, poses: list, clamp: bool,
                      state: dict) -> None:
        """Surface samples ``[G, 3, S]`` (rest frame, m) of ``G`` parts posed by ``poses`` into the
        padded voxels they fall in, floor(R x / u + (offset - o) / u + 1): one batched [3, 3] x [3, S]
        product. Outside the grid they are clamped onto the solid border (no mask, no compaction),
        needed only when a posed box leaves the grid (``clamp``)."""
        unit, origin, shape = self.grid.unit, np.asarray(self.grid.origin), self.grid.shape
        affine = np.stack([np.concatenate([rotation / unit, ((offset - origin) / unit + 1.0)[:, None]], axis=1)
                           for rotation, offset in poses]).astype(np.float32)
        affine = torch.from_numpy(affine).to(state["device"])
        voxel = torch.baddbmm(affine[:, :, 3:], affine[:, :, :3], samples).floor_()
        if clamp:
            for a in range(3):
                voxel[:, a].clamp_(0, int(shape[a]) + 1)
        flat = state["weights"] @ (voxel if self._exact32 else voxel.double())  # [G, 1, S], exact
        padded.view(-1).index_fill_(0, flat.view(-1).to(torch.int64), True)

    def _mark_inside(self, padded: torch.Tensor, n: int, state: dict, rotation: np.ndarray, offset: np.ndarray,
                     first: np.ndarray, last: np.ndarray) -> None:
        """Mark the world voxels ``[first, last)`` whose centre c = o + (ijk + 1/2) u lies inside part
        ``n`` posed by ``x -> rotation x + offset``: rest padded index floor((R^T (c - offset) - o_rest)
        / fine + 1), looked up in the part's rest volume (whose border is free)."""
        part = self.parts[n]
        unit, fine = self.grid.unit, part.grid.unit
        lo = np.asarray(part.grid.origin)
        centre = np.asarray(self.grid.origin) + 0.5 * unit - offset
        rt = rotation.T
        device = state["device"]
        (x0, y0, z0), (x1, y1, z1) = first.tolist(), last.tolist()
        if abs(rotation[2, 2] - 1.0) < 1e-9:  # about z: a 2-D map of columns (on the host) and a run of layers
            layers = state["layers"][n]
            la, lb = layers[0].shape[:2]
            # z: with fine = u / INSIDE_REFINE, layer k of the box is rest layer INSIDE_REFINE k + m: a
            # contiguous run of the rest layers of one phase; box layers falling outside are free
            m = math.floor((centre[2] - lo[2]) / fine + 1.0)
            phase, skip = m % INSIDE_REFINE, m // INSIDE_REFINE
            count = layers[phase].shape[2]
            k0, k1 = max(z0, -skip), min(z1, count - skip)
            if k1 <= k0:
                return
            g = rt[:2, :2] * (unit / fine)
            h = (rt[:2, :2] @ centre[:2] - lo[:2]) / fine + 1.0
            i, j = state["host_ranges"][0][x0:x1], state["host_ranges"][1][y0:y1]
            index = g[:, 0, None, None] * i[None, :, None] + (g[:, 1, None, None] * j[None, None, :] + h[:, None, None])
            np.clip(np.floor(index, out=index), 0, [[[la - 1]], [[lb - 1]]], out=index)
            column = torch.from_numpy((index[0] * lb + index[1]).astype(np.int64).reshape(-1)).to(device)
            rows = layers[phase].view(la * lb, count).index_select(0, column)
            padded[1 + x0:1 + x1, 1 + y0:1 + y1, 1 + k0:1 + k1] |= rows.view(x1 - x0, y1 - y0, count)[
                :, :, k0 + skip:k1 + skip]
            return
        inside = state["inside"][n]
        la, lb, lc = inside.shape
        exact = la * lb * lc < 2 ** 24
        g = rt * (unit / fine)
        h = (rt @ centre - lo) / fine + 1.0
        i, j, k = (state["ranges"][a][int(first[a]):int(last[a])] for a in range(3))
        index = None
        for a, size, stride in ((0, la, lb * lc), (1, lb, lc), (2, lc, 1)):
            axis = ((i * float(g[a, 0]))[:, None, None] + (j * float(g[a, 1]))[None, :, None]
                    + (k * float(g[a, 2]) + float(h[a]))).floor_().clamp_(0, size - 1)
            axis = axis.mul_(stride) if exact else axis.to(torch.int64).mul_(stride)
            index = axis if index is None else index.add_(axis)
        padded[1 + x0:1 + x1, 1 + y0:1 + y1, 1 + z0:1 + z1] |= inside.view(-1)[index.to(torch.int64)]

    def occupancy_at(self, t: float = 0.0, device=None) -> SceneVolumes:
        t = float(t)
        with self._lock:  # the pool and the recent volumes are shared by every caller
            state = self._on(device)
            recent = state["recent"]
            volumes = recent.get(t)
            if volumes is not None:
                recent.move_to_end(t)
                return volumes
            solid = self._solid(t, state)
            # built in the padded dense form the lookups read: no packing and unpacking per step
            volumes = recent[t] = SceneVolumes._padded(solid.view(-1), state["starts"], state["shapes"],
                                                       state["origins"], state["units"])
            while len(recent) > state["recent_size"]:
                recent.popitem(last=False)
            return volumes

    def grid_at(self, t: float = 0.0) -> tuple[np.ndarray, VoxelGrid]:
        with self._lock:
            solid = self._solid(float(t), self._on("cpu"))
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
    try:
        return DynamicScene(base, grid, parts, name=name)
    except SceneError as exc:
        raise SceneError(f"{path}: {exc}") from None
