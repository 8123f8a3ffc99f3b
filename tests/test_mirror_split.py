"""Mirror augmentation and the leakage-free train/test split."""

import numpy as np
import pytest

from mob_builder.conventions import (
    BODY_JOINT_NAMES,
    BODY_MIRROR_PERMUTATION,
    MIRROR_PERMUTATION,
)
from mob_builder.corpora import get_corpus
from mob_builder.mirror import mirror_joints, mirror_motion, mirror_poses, mirror_record
from mob_builder.process import process_sequence
from mob_builder.record import VoxelSpec
from mob_builder.splits import DEFAULT_TEST_FRACTION, held_out_fraction, split_of
from mob_builder.store.reader import MobStore
from mob_builder.voxelize import MotionVoxelizer
from pipeline.ingest import ingest
from tests.factories import amass_npz


def test_mirror_permutation_swaps_left_and_right():
    for i, j in enumerate(BODY_MIRROR_PERMUTATION):
        a, b = BODY_JOINT_NAMES[i], BODY_JOINT_NAMES[j]
        assert a.replace("left_", "right_") == b or a.replace("right_", "left_") == b or a == b
    assert sorted(MIRROR_PERMUTATION) == list(range(52))
    assert MIRROR_PERMUTATION[22] == 37 and MIRROR_PERMUTATION[37] == 22  # left/right index1


def test_mirrored_pose_joints_are_the_reflected_joints_with_labels_swapped():
    from mob_builder.motion import MotionSequence
    from tests.factories import StickBody

    body = StickBody()  # forward kinematics on an exactly symmetric skeleton, root at trans
    rng = np.random.default_rng(0)
    poses = rng.normal(scale=0.5, size=(6, 52, 3))
    trans = np.cumsum(rng.normal(scale=0.05, size=(6, 3)), axis=0)
    plane = 0.37
    seq = MotionSequence(poses=poses, trans=trans, betas=np.zeros(0), gender="neutral", fps=30, family="smplh",
                         source="t")
    original = body.pose(seq, 0, 6).joints.astype(np.float64)
    mirrored = body.pose(mirror_motion(seq, plane, body.rest_pelvis(seq)), 0, 6).joints
    np.testing.assert_allclose(mirrored, mirror_joints(original, plane), atol=1e-5)
    np.testing.assert_allclose(mirror_poses(mirror_poses(poses)), poses)


def test_mirroring_twice_is_the_identity(tmp_path, mannequin):
    path = amass_npz(tmp_path / "a_poses.npz", num_frames=60, fps=60.0, seed=4)
    seq = get_corpus("amass").read(path, tmp_path)[0]
    record = process_sequence(seq, mannequin, VoxelSpec())
    record.info.update(sequence_id="amass/a#0")
    j0 = mannequin.rest_pelvis(seq)
    twice = mirror_record(mirror_record(record, j0), j0)
    np.testing.assert_allclose(twice.motion.poses, record.motion.poses, atol=1e-6)
    np.testing.assert_allclose(twice.motion.trans, record.motion.trans, atol=1e-5)
    np.testing.assert_allclose(twice.joints, record.joints, atol=1e-5)
    np.testing.assert_array_equal(twice.scene, record.scene)
    once = mirror_record(record, j0)
    assert once.info["mirrored"] and once.info["mirror_of"] == "amass/a#0"
    assert once.info["sequence_id"] == "amass/a#0~mirror"


def flip_against_revoxelized(tmp_path, body):
    """IoU of the flipped volume against voxelizing the mirrored motion posed for real."""
    path = amass_npz(tmp_path / "b_poses.npz", num_frames=90, fps=60.0, seed=5, walk=1.5)
    seq = get_corpus("amass").read(path, tmp_path)[0]
    record = process_sequence(seq, body, VoxelSpec())
    record.info.update(sequence_id="amass/b#0")
    j0 = body.rest_pelvis(seq)
    flipped = mirror_record(record, j0)
    motion = mirror_motion(record.motion, record.grid.mirror_plane_x(), j0)
    vox = MotionVoxelizer(record.grid, body.faces(motion))
    posed = body.pose(motion, 0, motion.num_frames)
    vox.add(posed.vertices)
    human_flip, human_re = ~flipped.scene, vox.result()
    iou = (human_flip & human_re).sum() / (human_flip | human_re).sum()
    return iou, float(np.abs(posed.joints - flipped.joints).max())


def test_flipped_volume_equals_voxelizing_the_mirrored_motion(tmp_path):
    """On an exactly symmetric body, flipping the volume is a faithful mirror (< 1 % IoU loss)."""
    from tests.factories import StickBody

    iou, joint_error = flip_against_revoxelized(tmp_path, StickBody())
    assert iou > 0.99, iou
    assert joint_error < 1e-4


def test_flipped_volume_on_the_default_mannequin(tmp_path, mannequin):
    """The mannequin's skeleton is symmetrized but its torso and leg skin are not, by ~4 mm on
    average: that costs about 2 % IoU at 4 cm voxels (README), never more than 3 %."""
    iou, joint_error = flip_against_revoxelized(tmp_path, mannequin)
    assert iou > 0.97, iou
    assert joint_error < 1e-4  # the skeleton is exactly symmetric


def test_split_is_deterministic_and_near_the_requested_fraction():
    captures = [f"subject{i}/take{i % 7}.npz" for i in range(20000)]
    splits = [split_of("amass", c) for c in captures]
    assert splits == [split_of("amass", c) for c in captures]
    share = splits.count("test") / len(splits)
    assert 0.010 < share < 0.018
    assert split_of("amass", "x", 0.0) == "train" and split_of("amass", "x", 1.0) == "test"
    with pytest.raises(ValueError):
        split_of("amass", "x", 1.5)


def test_mirrored_copies_stay_in_their_originals_split(tmp_path):
    root = tmp_path / "amass"
    for i in range(8):
        amass_npz(root / f"s{i}_poses.npz", num_frames=40, fps=60.0, seed=10 + i)
    out = tmp_path / "mob.zarr"
    ingest(root, out, workers=0, progress=False, mirror=True)  # the paper's 1.4 % alone would hold out none
    table = MobStore(str(out)).table
    split = dict(zip(table["sequence_id"], table["split"]))
    mirrored = [i for i in range(len(split)) if table["mirrored"][i]]
    assert len(mirrored) == 8 and len(split) == 16
    test = sorted(str(s) for s, part in split.items() if part == "test")
    assert len(test) == 2 and test[1] == test[0] + "~mirror"  # one capture of 8, with its mirrored copy
    for i in mirrored:
        assert split[table["mirror_of"][i]] == table["split"][i]


def test_small_corpora_keep_a_few_test_captures():
    def held_out(n: int, fraction: float = DEFAULT_TEST_FRACTION) -> list[str]:
        captures = [f"DemoSubject{i % 4}/take_{i:03d}.npz" for i in range(n)]
        threshold = held_out_fraction("amass", captures, fraction)
        return [c for c in captures if split_of("amass", c, threshold) == "test"]

    # one test capture per 8 captures, at most 3; 7 or fewer hold nothing out
    assert [len(held_out(n)) for n in (7, 8, 16, 24, 64)] == [0, 1, 2, 3, 3]
    assert held_out(24) == held_out(24)  # deterministic
    assert held_out(24, 0.0) == []  # nothing held out when asked for none
    large = [f"s{i}/t.npz" for i in range(20000)]  # a real corpus keeps the requested fraction
    assert held_out_fraction("amass", large) == DEFAULT_TEST_FRACTION
    many = held_out(24, 0.5)
    assert 3 < len(many) < 24  # a larger fraction is not lowered

