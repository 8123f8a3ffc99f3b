"""One sequence, end to end: resample, pose, set the floor, voxelize, negate.

Pure functions on plain data (no Dask, no Zarr): the pipeline maps them over sources and
the store writes what they return.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from mob_builder.body.base import DEFAULT_CHUNK, BodyModel, pose_chunks
from mob_builder.conventions import FOOT_JOINTS, MAX_SEQUENCE_SECONDS, TARGET_FPS
from mob_builder.errors import SourceError
from mob_builder.grid import VoxelGrid
from mob_builder.motion import MotionSequence
from mob_builder.record import SequenceRecord, VoxelSpec
from mob_builder.resample import resample
from mob_builder.voxelize import MotionVoxelizer

#: Posed vertices up to this many bytes are kept between the bounds pass and the voxel pass;
#: longer sequences are posed twice instead (posing is cheap next to holding gigabytes).
KEEP_POSED_BYTES = 512 * 1024 * 1024
#: ``progress(stage, frames_done, frames_total)``, called after each chunk of frames; stage is
#: "posing" (the bounds pass) or "voxelizing" (the occupancy pass).
Progress = Callable[[str, int, int], None]


def foot_rest_heights(body: BodyModel, seq: MotionSequence) -> np.ndarray:
    """Heights ``[4]`` (m) of the left/right ankle and foot joints above the sole when ``body``
    (with ``seq``'s shape) stands upright in its rest pose: the zero of foot contacts."""
    upright = np.zeros_like(seq.poses[:2])
    upright[:, 0] = [np.pi / 2, 0.0, 0.0]  # body y-up -> world z-up
    rest = body.pose(seq.replace(poses=upright, trans=np.zeros_like(seq.trans[:2])), 0, 1)
    return (rest.joints[0, list(FOOT_JOINTS), 2] - rest.vertices[0, :, 2].min()).astype(np.float32)


def check_length(seq: MotionSequence, max_seconds: float | None) -> None:
    """SourceError naming the source, its length and the limit when ``seq`` lasts over
    ``max_seconds`` (at its own frame rate); None: no limit."""
    if max_seconds is not None and seq.duration > max_seconds:
        raise SourceError(seq.source, f"sequence is {seq.duration:,.1f} s long ({seq.num_frames:,} frames at "
                                      f"{seq.fps:g} fps), over the limit of {max_seconds:g} s (--max-seconds)")


def process_sequence(seq: MotionSequence, body: BodyModel, spec: VoxelSpec = VoxelSpec(),
                     chunk: int = DEFAULT_CHUNK, *, max_seconds: float | None = MAX_SEQUENCE_SECONDS,
                     progress: Progress | None = None) -> SequenceRecord:
    """Resample ``seq`` to ``TARGET_FPS``, pose it with ``body`` and voxelize its occupancy.

    ``max_seconds``: refuse (SourceError) a sequence longer than this before any work
    (:func:`check_length`). ``progress``: see :data:`Progress`; frames are counted at ``TARGET_FPS``.
    """
    check_length(seq, max_seconds)
    seq = resample(seq, TARGET_FPS)
    faces = body.faces(seq)
    lower = np.full(3, np.inf)
    upper = np.full(3, -np.inf)
    joints = np.empty((seq.num_frames, 22, 3), dtype=np.float32)
    kept: list[np.ndarray] | None = []
    kept_bytes = 0
    num_vertices = 0
    for start, posed in pose_chunks(body, seq, chunk):
        flat = torch.from_numpy(posed.vertices).reshape(-1, 3)
        num_vertices = posed.vertices.shape[1]
        if not bool(torch.isfinite(flat).all()):
            raise SourceError(seq.source, f"posed body has non-finite vertices near frame {start}")
        lower = np.minimum(lower, flat.amin(dim=0).numpy())
        upper = np.maximum(upper, flat.amax(dim=0).numpy())
        joints[start:start + posed.joints.shape[0]] = posed.joints
        if kept is not None:
            kept_bytes += posed.vertices.nbytes
            kept = kept + [posed.vertices] if kept_bytes <= KEEP_POSED_BYTES else None
        if progress is not None:
            progress("posing", start + posed.joints.shape[0], seq.num_frames)
    floor_shift = -float(lower[2])
    shift = np.array([0.0, 0.0, floor_shift])
    grid = VoxelGrid.around(lower + shift, upper + shift, spec.unit, spec.padding,
                            max_voxels=spec.max_voxels, what=seq.source)
    vox = MotionVoxelizer(grid, faces)
    batches = kept if kept is not None else (p.vertices for _, p in pose_chunks(body, seq, chunk))
    done = 0
    for vertices in batches:
        vox.add(vertices + shift.astype(np.float32))
        done += vertices.shape[0]
        if progress is not None:
            progress("voxelizing", done, seq.num_frames)
    human = vox.result()
    motion = seq.replace(trans=seq.trans + shift.astype(np.float32))
    joints += shift.astype(np.float32)
    info = {
        "body_model": body.name,
        "num_vertices": int(num_vertices),
        "floor_shift": floor_shift,
        "unbalanced_columns": int(vox.unbalanced_columns),
        "human_voxels": int(human.sum()),
        "foot_rest_height": foot_rest_heights(body, seq).tolist(),
    }
    describe = getattr(body, "describe", None)
    if describe is not None:
        info.update(describe(seq))
    return SequenceRecord(motion=motion, joints=joints, grid=grid, scene=~human, info=info)
