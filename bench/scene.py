"""Scene voxelization and dynamic-scene steps: the new path against the subdivision path, same run.

Run: ``python bench/scene.py [--unit 0.04] [--steps 50]``. Uses ``../shared/data/scenes``:

* a SAMP chair by both paths: the old one (``subdivide_to_unit`` to a tenth of a voxel, then
  the body voxelizer's vertex marking and column fill, what ``mob_builder.scene_mesh`` did) and
  the new one (exact triangle-box surface voxels, winding number per part);
* the TRUMANS room twice side by side (about 100 m2 of floor) by the new path, floor
  detected, with the process's peak memory (run first; the old path is out of reach there);
* the revolving-door preset (10 m x 10 m, three moving parts): milliseconds per
  ``occupancy_at`` step (distinct times) on the CPU, and on CUDA when present, against the
  previous step (:func:`previous_step`: a fresh copy of the whole padded base per step, samples
  posed component by component), which gives the same voxels.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np

from mob_builder.grid import VoxelGrid
from mob_builder.scene.mesh import clean_mesh, concatenate, load_mesh
from mob_builder.scene.voxels import mesh_scene, voxelize_mesh
from mob_builder.scene.yaml_scene import preset_scene
from mob_builder.voxelize import MotionVoxelizer, subdivide_to_unit

REPO = Path(__file__).resolve().parents[1]  # ../shared lies beside it
SCENES = REPO.parent / "shared/data/scenes"


def old_path(mesh, grid: VoxelGrid) -> np.ndarray:
    """The subdivision voxelizer as it was: triangles split to 0.1 voxel, vertices marked, columns filled."""
    vertices, faces = subdivide_to_unit(mesh.vertices, mesh.faces, grid.unit, fraction=0.1)
    vox = MotionVoxelizer(grid, faces, fill=True)
    vox.add(np.asarray(vertices, dtype=np.float32)[None])
    return vox.result()


def previous_state(door, device) -> dict:
    """What :func:`previous_step` reads, prepared once: the padded base, rest volumes, samples."""
    import torch

    return {"padded": torch.as_tensor(np.pad(door.base, 1, constant_values=True), device=device),
            "inside": [torch.as_tensor(np.pad(p.inside, 1), device=device) for p in door.parts],
            "samples": [torch.as_tensor(np.ascontiguousarray(p.samples.T), device=device) for p in door.parts]}


def previous_step(door, t: float, state: dict):
    """The dynamic step as it was: the whole padded base copied, then per part its samples posed
    by components and its posed box looked up voxel by voxel in its rest volume."""
    import torch

    grid, unit = door.grid, door.grid.unit
    origin, shape = np.asarray(grid.origin), np.asarray(grid.shape)
    out = state["padded"].clone()
    for part, inside, samples in zip(door.parts, state["inside"], state["samples"]):
        rotation, offset = part.motion.pose(float(t))
        scale = 1.0 / unit
        shift = (offset - origin) * scale
        ix, iy, iz = (torch.floor(samples[0] * float(rotation[k, 0] * scale) + samples[1] * float(rotation[k, 1] * scale)
                                  + samples[2] * float(rotation[k, 2] * scale) + float(shift[k] + 1.0))
                      .clamp_(0, int(shape[k]) + 1) for k in range(3))
        flat = (ix.mul_(float(shape[1] + 2)).add_(iy)).mul_(float(shape[2] + 2)).add_(iz)
        out.view(-1)[flat.to(torch.int64)] = True
        lo, hi = np.asarray(part.grid.origin), part.grid.upper
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        posed = corners @ rotation.T + offset
        first = np.clip(np.floor((posed.min(0) - origin) / unit).astype(np.int64), 0, shape)
        last = np.clip(np.ceil((posed.max(0) - origin) / unit).astype(np.int64), 0, shape)
        if (last <= first).any():
            continue
        axes = [torch.arange(int(first[a]), int(last[a]), dtype=torch.float32, device=out.device) for a in range(3)]
        fine = part.grid.unit
        local = torch.as_tensor(lo, dtype=torch.float32, device=out.device)
        rt = torch.as_tensor(rotation.T, dtype=torch.float32, device=out.device)
        base = torch.as_tensor(origin - offset, dtype=torch.float32, device=out.device)
        ci = [base[a] + (axes[a] + 0.5) * unit for a in range(3)]
        cx, cy, cz = torch.meshgrid(ci[0], ci[1], ci[2], indexing="ij")
        li = [torch.floor((rt[k, 0] * cx + rt[k, 1] * cy + rt[k, 2] * cz - local[k]) / fine + 1)
              .clamp_(0, inside.shape[k] - 1).to(torch.int64) for k in range(3)]
        out[1 + int(first[0]):1 + int(last[0]), 1 + int(first[1]):1 + int(last[1]),
            1 + int(first[2]):1 + int(last[2])] |= inside[li[0], li[1], li[2]]
    return out


CPU_SECONDS: dict[str, float] = {}


def timed(fn, name: str = ""):
    """(wall seconds, result); the process CPU seconds go to CPU_SECONDS[name] (on a shared
    machine wall time includes waiting for a core, CPU time does not)."""
    start, cpu = time.perf_counter(), time.process_time()
    out = fn()
    CPU_SECONDS[name] = time.process_time() - cpu
    return time.perf_counter() - start, out


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2  # kB on Linux


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--unit", type=float, default=0.04)
    parser.add_argument("--steps", type=int, default=50)
    args = parser.parse_args()
    unit = args.unit
    if not SCENES.is_dir():
        sys.exit(f"{SCENES} is missing")
    rows = []
    before = peak_rss_gb()

    def room():
        one = load_mesh(SCENES / "trumans_room/room.glb", up="y")
        width = one.bounds[1, 0] - one.bounds[0, 0]
        two = concatenate([one, one.transformed(translation=[width + 0.1, 0.0, 0.0])], "two rooms")
        return mesh_scene(two, unit, floor="auto", margin=0.2)

    t_room, scene = timed(room, "room")
    volume, room_grid = scene.grid_at()
    floor_area = room_grid.extent[0] * room_grid.extent[1]
    name = f"TRUMANS room x2 ({floor_area:.0f} m2), load + clean + voxelize + floor"
    CPU_SECONDS[name] = CPU_SECONDS.pop("room")
    rows.append((name, t_room,
                 f"{' x '.join(map(str, room_grid.shape))} voxels, peak RSS {peak_rss_gb():.2f} GB "
                 f"(before: {before:.2f} GB)"))
    reference = np.random.default_rng(0).random(4_000_000, dtype=np.float32)
    t_ref, _ = timed(lambda: [reference * 2.0 + 1.0 for _ in range(10)], "calibration")
    CPU_SECONDS["calibration: 10 x (4 M float32 multiply-add), numpy"] = CPU_SECONDS.pop("calibration")
    rows.append(("calibration: 10 x (4 M float32 multiply-add), numpy", t_ref, "how fast this machine is now"))
    chair = clean_mesh(load_mesh(next((SCENES / "samp").glob("StraightChairs_*.obj"))))
    lower, upper = chair.bounds
    grid = VoxelGrid.around(lower, upper, unit, padding=2 * unit)
    t_old, old = timed(lambda: old_path(chair, grid), "SAMP chair, subdivision path (old)")
    t_new, new = timed(lambda: voxelize_mesh(chair, grid), "SAMP chair, raster + winding (new)")
    agree = (old & new).sum() / (old | new).sum()
    rows.append(("SAMP chair, subdivision path (old)", t_old, f"{int(old.sum()):,} solid"))
    rows.append(("SAMP chair, raster + winding (new)", t_new, f"{int(new.sum()):,} solid, IoU with old {agree:.3f}, "
                                                             f"{t_old / t_new:.1f}x faster"))
    import torch

    door = preset_scene("revolving-door", unit=unit)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        state = previous_state(door, device)
        same = all(bool(torch.equal(previous_step(door, 0.37 * k, state).view(-1),
                                    door.occupancy_at(0.37 * k, device=device).solid)) for k in range(4))
        for label, step in (("previous", lambda t: previous_step(door, t, state)),
                            ("new", lambda t: door.occupancy_at(t, device=device))):
            for t in range(5):  # warm up: device state prepared once
                step(0.1 * t + 0.01)
            if device == "cuda":
                torch.cuda.synchronize()
            start, cpu = time.perf_counter(), time.process_time()
            for k in range(args.steps):
                step(0.1 * k + 0.05)  # a new time each step: nothing comes from the recent volumes
            if device == "cuda":
                torch.cuda.synchronize()
            per_step = (time.perf_counter() - start) / args.steps
            name = f"revolving door step ({device}), {len(door.parts)} moving parts, {label}"
            CPU_SECONDS[name] = (time.process_time() - cpu) / args.steps
            if label == "previous":
                before = per_step
                note = f"{' x '.join(map(str, door.grid.shape))} voxels, whole base copied per step"
            else:
                note = f"{before / per_step:.1f}x faster, same voxels: {same}"
            rows.append((name, per_step, note))
    width = max(len(r[0]) for r in rows)
    def shown(seconds: float) -> str:
        return f"{seconds * 1000:8.2f} ms" if seconds < 1 else f"{seconds:8.2f} s "

    print(f"scene bench at {unit} m ({torch.get_num_threads()} torch threads); wall time, then CPU time")
    for name, seconds, note in rows:
        print(f"  {name:<{width}}  {shown(seconds)}  {shown(CPU_SECONDS[name])} cpu  {note}")


if __name__ == "__main__":
    main()
