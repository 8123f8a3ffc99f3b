"""Voxelizer throughput: ours vs the trimesh-contains baseline, same frames, same run.

Run: ``python bench/voxelize.py [--unit 0.04] [--baseline-frames 30]``. Uses the real AMASS walk
from ``../shared`` (SMPL-H, 120 fps -> 125 frames at 30 FPS) posed with the embedded mannequin.
The baseline is what the paper authors' code does: per frame, mark the voxels holding a vertex,
then ``trimesh.Trimesh.contains`` on every voxel centre inside that frame's vertex bounding box.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from mob_builder.body import load_body_model
from mob_builder.corpora import get_corpus
from mob_builder.grid import VoxelGrid
from mob_builder.resample import resample
from mob_builder.voxelize import MotionVoxelizer

REPO = Path(__file__).resolve().parents[1]  # ../shared lies beside it
WALK = REPO.parent / "shared/data/motion/amass/walk_female_120fps.npz"


def baseline_voxelize(frames: np.ndarray, faces: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    import trimesh

    occupied = np.zeros(grid.shape, dtype=bool)
    centres = grid.centres()
    for verts in frames:
        index = np.floor((verts - grid.origin) / grid.unit).astype(np.int64)
        occupied[tuple(index.T)] = True
        lo = np.floor((verts.min(0) - grid.origin) / grid.unit).astype(int)
        hi = np.ceil((verts.max(0) - grid.origin) / grid.unit).astype(int)
        box = centres[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        inside = trimesh.Trimesh(verts, faces, process=False).contains(box.reshape(-1, 3))
        occupied[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] |= inside.reshape(box.shape[:3])
    return occupied


def ours_voxelize(frames: np.ndarray, faces: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    vox = MotionVoxelizer(grid, faces)
    for start in range(0, len(frames), 64):
        vox.add(frames[start:start + 64])
    return vox.result()


def best_of(fn, repeats: int) -> tuple[float, np.ndarray]:
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--unit", type=float, default=0.04)
    parser.add_argument("--baseline-frames", type=int, default=30, help="frames timed for the (slow) baseline")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if not WALK.is_file():
        sys.exit(f"{WALK} not found: this bench needs ../shared beside the repository")
    import torch
    import trimesh

    seq = resample(get_corpus("amass").read(WALK, WALK.parent)[0])
    body = load_body_model("mannequin")
    frames = body.pose(seq, 0, seq.num_frames).vertices
    faces = body.faces(seq)
    flat = frames.reshape(-1, 3)
    grid = VoxelGrid.around(flat.min(0), flat.max(0), args.unit, 0.08)
    subset = frames[: args.baseline_frames]

    ours_all_t, _ = best_of(lambda: ours_voxelize(frames, faces, grid), args.repeats)
    ours_sub_t, ours_sub = best_of(lambda: ours_voxelize(subset, faces, grid), args.repeats)
    base_t, base_sub = best_of(lambda: baseline_voxelize(subset, faces, grid), 1)
    engine = "embree" if trimesh.ray.has_embree else "triangle"
    rows = [
        ("trimesh.contains per frame (baseline)", len(subset), len(subset) / base_t),
        ("ours, same frames", len(subset), len(subset) / ours_sub_t),
        ("ours, whole walk", len(frames), len(frames) / ours_all_t),
    ]
    print(f"voxelizing the AMASS walk with the mannequin ({frames.shape[1]} vertices, {len(faces)} faces) "
          f"at {args.unit} m, grid {grid.shape}, torch threads {torch.get_num_threads()}, trimesh ray engine {engine}")
    print(f"| {'method':<40} | {'frames':>6} | {'frames/s':>9} |")
    print(f"|{'-' * 42}|{'-' * 8}|{'-' * 11}|")
    for name, count, fps in rows:
        print(f"| {name:<40} | {count:>6} | {fps:>9.1f} |")
    print(f"speed-up over the baseline on the same frames: {base_t / ours_sub_t:.1f}x")
    print(f"occupied voxels, union of those frames: ours {int(ours_sub.sum())}, baseline {int(base_sub.sum())} "
          f"(ours only {int((ours_sub & ~base_sub).sum())}, baseline only {int((base_sub & ~ours_sub).sum())})")
    # per frame, centres alone: parity (contains) against signed crossings on the overlapping parts
    centres = grid.centres().reshape(-1, 3)
    parity = trimesh.Trimesh(frames[0], faces, process=False).contains(centres).sum()
    vox = MotionVoxelizer(grid, faces)
    vox.add(frames[:1])
    signed = int(vox.inside().sum())
    print(f"one frame, voxel centres inside the body: signed crossings {signed}, trimesh.contains {parity} "
          f"({100 * (1 - parity / signed):.1f}% fewer: parity hollows overlapping parts)")


if __name__ == "__main__":
    main()
