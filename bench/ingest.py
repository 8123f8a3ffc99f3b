"""Whole-path ingest throughput (posing + voxelizing + writing), 1 and 2 workers, same run.

Run: ``python bench/ingest.py [--n 12] [--keep DIR]``. Builds the embedded demo corpus (AMASS
format, mixed frame rates), then ingests it into fresh stores: in this process (stage by stage,
to show where the time goes), on a LocalCluster of 1 worker and of 2 workers. The baseline is
the naive path a first implementation takes: mannequin-x's own ``vertices()`` frame by frame
and ``trimesh.contains`` per frame, timed on the first frames of one sequence.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from voxelize import baseline_voxelize  # bench/voxelize.py: a script's folder is first on its path

from mob_builder.body import load_body_model
from mob_builder.corpora import get_corpus
from mob_builder.demo import write_demo_corpus
from mob_builder.grid import VoxelGrid
from mob_builder.record import VoxelSpec
from mob_builder.resample import resample
from mob_builder.voxelize import MotionVoxelizer
from pipeline.ingest import ingest


def stage_profile(corpus: Path) -> dict:
    """Seconds spent resampling+posing, voxelizing, and total, over every demo sequence, in-process."""
    adapter, body = get_corpus("amass"), load_body_model()
    totals = {"pose": 0.0, "voxelize": 0.0, "frames": 0}
    for path in adapter.discover(corpus):
        try:
            seq = resample(adapter.read(path, corpus)[0])
        except Exception:  # shape.npz files
            continue
        start = time.perf_counter()
        frames = body.pose(seq, 0, seq.num_frames).vertices
        totals["pose"] += time.perf_counter() - start
        flat = frames.reshape(-1, 3)
        grid = VoxelGrid.around(flat.min(0), flat.max(0), 0.04, 0.08)
        start = time.perf_counter()
        vox = MotionVoxelizer(grid, body.faces(seq))
        for s in range(0, len(frames), 64):
            vox.add(frames[s:s + 64])
        vox.result()
        totals["voxelize"] += time.perf_counter() - start
        totals["frames"] += seq.num_frames
    return totals


def naive_baseline(corpus: Path, frames: int = 24) -> float:
    """Frames/s of mannequin-x's own per-frame posing plus trimesh.contains per frame."""
    from mannequin import Mannequin

    from mob_builder.rotations import axis_angle_to_matrix

    adapter = get_corpus("amass")
    path = next(p for p in adapter.discover(corpus) if "walk" in p.name)
    seq = resample(adapter.read(path, corpus)[0])
    model = Mannequin("wooden", flat_hand_mean=True)
    j0 = model.joint_transforms(model.rest_pose())[0, :3, 3]
    start = time.perf_counter()
    verts = []
    for t in range(frames):
        pose = model.rest_pose()
        pose["body_pose"] = seq.poses[t, 1:22].astype(np.float64)
        pose["hand_pose"] = seq.poses[t, 22:].astype(np.float64)
        pose["global_rotation"] = seq.poses[t, 0].astype(np.float64)
        rot = axis_angle_to_matrix(seq.poses[t, 0].astype(np.float64))
        pose["global_translation"] = seq.trans[t] + j0 - rot @ j0
        verts.append(model.vertices(pose))
    verts = np.stack(verts).astype(np.float32)
    flat = verts.reshape(-1, 3)
    baseline_voxelize(verts, np.asarray(model.faces), VoxelGrid.around(flat.min(0), flat.max(0), 0.04, 0.08))
    return frames / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=12, help="demo sequences")
    parser.add_argument("--keep", type=Path, default=None, help="keep the corpus and stores in this folder")
    args = parser.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="mob-bench-"))
    corpus = work / "demo"
    write_demo_corpus(corpus, n=args.n, seed=0)
    rows = []
    profile = stage_profile(corpus)
    for name, workers in (("in-process", 0), ("LocalCluster 1 worker", 1), ("LocalCluster 2 workers", 2)):
        out = work / f"store-{workers}.zarr"
        shutil.rmtree(out, ignore_errors=True)
        start = time.perf_counter()
        summary = ingest(corpus, out, "amass", workers=workers, progress=False, spec=VoxelSpec(), shard_size=4)
        seconds = time.perf_counter() - start
        rows.append((name, summary.sequences, summary.frames, seconds, summary.frames / seconds))
    naive = naive_baseline(corpus)
    print(f"ingest of the demo corpus ({args.n} files; frames counted at 30 FPS), whole path: read, resample, "
          "pose, voxelize at 0.04 m, write Zarr (wall time includes cluster start)")
    print(f"| {'configuration':<40} | {'sequences':>9} | {'frames':>7} | {'seconds':>7} | {'frames/s':>8} |")
    print(f"|{'-' * 42}|{'-' * 11}|{'-' * 9}|{'-' * 9}|{'-' * 10}|")
    for name, seqs, frames, seconds, fps in rows:
        print(f"| {name:<40} | {seqs:>9} | {frames:>7} | {seconds:>7.1f} | {fps:>8.1f} |")
    print(f"| {'naive baseline (per-frame skin + contains)':<40} | {1:>9} | {24:>7} | {24 / naive:>7.1f} | {naive:>8.1f} |")
    print(f"2 workers vs 1: {rows[2][4] / rows[1][4]:.2f}x; 2 workers vs the naive baseline: {rows[2][4] / naive:.1f}x")
    share = profile["pose"] / (profile["pose"] + profile["voxelize"])
    print(f"in-process stages over {profile['frames']} frames: posing {profile['frames'] / profile['pose']:.0f} frames/s, "
          f"voxelizing {profile['frames'] / profile['voxelize']:.0f} frames/s (posing is {share:.0%} of the two)")
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
