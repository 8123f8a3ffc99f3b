"""The paper's metrics on hand-made clips: one that reaches, one that penetrates, one that skates,
one that never arrives (numbers worked out by hand in the comments)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hoi_controller.metrics import aggregate, body_penetration, clip_metrics, erp, foot_skate, pose_distance
from mob_builder.canonical.volumes import SceneVolumes

FPS = 10.0
FRAMES = 40
# A hand-made standing skeleton (m, facing +y): pelvis at 0.9 m, the 22 SMPL joints in their order.
SKELETON = np.array([
    [0.00, 0, 0.90], [0.09, 0, 0.85], [-0.09, 0, 0.85], [0, 0, 1.05], [0.10, 0, 0.48], [-0.10, 0, 0.48],
    [0, 0, 1.20], [0.10, 0, 0.08], [-0.10, 0, 0.08], [0, 0, 1.25], [0.10, 0.12, 0.03], [-0.10, 0.12, 0.03],
    [0, 0, 1.45], [0.08, 0, 1.38], [-0.08, 0, 1.38], [0, 0, 1.60], [0.18, 0, 1.40], [-0.18, 0, 1.40],
    [0.20, 0, 1.12], [-0.20, 0, 1.12], [0.22, 0, 0.85], [-0.22, 0, 0.85],
])
#: rest heights above the sole of left/right ankle and foot (m): the skeleton's own feet stand on z = 0.
FOOT_REST = np.array([0.08, 0.08, 0.03, 0.03])
ALL_GOAL_JOINTS = np.ones(5, bool)


def clip(xs: np.ndarray, lift: float = 0.0) -> np.ndarray:
    """The skeleton translated to ``x = xs[t]`` (m) and raised by ``lift`` m, ``[T, 22, 3]``."""
    joints = np.repeat(SKELETON[None], len(xs), axis=0).copy()
    joints[:, :, 0] += xs[:, None]
    joints[:, :, 2] += lift
    return joints


def goal_at(x: float) -> np.ndarray:
    """Targets ``[5, 3]`` of the skeleton standing at ``x``: root, wrists, feet (GOAL_JOINTS)."""
    return clip(np.array([x]))[0, [0, 20, 21, 10, 11]]


def test_pose_distance_is_the_mean_over_masked_goal_joints():
    joints = clip(np.zeros(1))[None]  # [1, 1, 22, 3]
    targets = goal_at(0.0)[None].copy()
    targets[0, 1, 2] += 0.3  # the left-wrist goal 30 cm higher
    both = pose_distance(joints, targets, ALL_GOAL_JOINTS[None])
    wrist_only = pose_distance(joints, targets, np.array([[False, True, False, False, False]]))
    assert both[0, 0] == pytest.approx(0.3 / 5) and wrist_only[0, 0] == pytest.approx(0.3)


def four_clips():
    """reach: walks 1 m/s from x = 0 and stops at 2.05 m (the goal); penetrate: the same walk
    but 60 solid voxels every frame; skate: starts at its goal x = 0.4 m and slides its feet
    on the floor at 0.5 m/s for 10 frames; never: walks away from a goal at x = -3 m."""
    t = np.arange(FRAMES) / FPS
    walk = np.minimum(t * 1.0, 2.05)
    slide = 0.4 + np.clip(t - 1.0, 0.0, 1.0) * 0.5  # slides from 1.0 s to 2.0 s
    joints = np.stack([clip(walk), clip(walk), clip(slide), clip(walk)])
    targets = np.stack([goal_at(2.05), goal_at(2.05), goal_at(0.4), goal_at(-3.0)])
    penetration = np.zeros((4, FRAMES), np.int64)
    penetration[1] = 60
    return joints, targets, penetration


def metrics_of(joints, targets, penetration, lengths=None):
    n = joints.shape[0]
    lengths = np.full(n, joints.shape[1]) if lengths is None else lengths
    return clip_metrics(joints, FPS, lengths, targets, np.ones((n, 5), bool), penetration, FOOT_REST,
                        joints, FPS, lengths)


def test_reaching_clip_succeeds_at_the_first_frame_within_20_cm():
    joints, targets, penetration = four_clips()
    m = metrics_of(joints, targets, penetration)
    # every goal joint moves with the root: d(t) = 2.05 - 0.1 f, first below 0.2 m at f = 19 (0.15 m)
    assert m["reached"][0] and m["time"][0] == pytest.approx(1.9)
    assert m["dt"][0] == pytest.approx(0.0, abs=1e-9) and m["pen"][0] == 0
    # feet on the floor moving for the 21 steps to x = 2.05 (1 m/s, then 0.5 m/s), of 39 steps
    assert m["fs"][0] == pytest.approx(100.0 * 21 / 39)


def test_penetrating_clip_fails_despite_reaching():
    joints, targets, penetration = four_clips()
    m = metrics_of(joints, targets, penetration)
    assert not m["reached"][1] and math.isnan(m["time"][1])
    assert m["dt"][1] == pytest.approx(0.0, abs=1e-9) and m["pen"][1] == 60
    below = penetration.copy()
    below[1] = 49  # 49 voxels: still "fewer than 50"
    assert metrics_of(joints, targets, below)["reached"][1]


def test_skating_clip_counts_grounded_sliding_frames_only():
    joints, targets, penetration = four_clips()
    m = metrics_of(joints, targets, penetration)
    # slides 0.05 m per 0.1 s step (0.5 m/s > 7.5 cm/s) over frames 10..20: 10 of 39 steps
    assert m["fs"][2] == pytest.approx(100.0 * 10 / 39)
    t = np.arange(FRAMES) / FPS
    lengths = np.full(1, FRAMES)
    slow = clip(t * 0.05)[None]  # 5 cm/s: under GAMMA's threshold
    lifted = clip(t * 0.5, lift=0.2)[None]  # 0.5 m/s, feet 20 cm up: not on the ground
    assert foot_skate(slow, FPS, lengths, FOOT_REST)[0] == 0.0
    assert foot_skate(lifted, FPS, lengths, FOOT_REST)[0] == 0.0
    assert foot_skate(clip(t * 0.5)[None], FPS, lengths, FOOT_REST)[0] == pytest.approx(1.0)
    # the same motion stated at 30 FPS is three times as fast per second
    assert foot_skate(clip(t * 0.05)[None], 3 * FPS, lengths, FOOT_REST)[0] == pytest.approx(1.0)


def test_never_arriving_clip():
    joints, targets, penetration = four_clips()
    m = metrics_of(joints, targets, penetration)
    assert not m["reached"][3] and math.isnan(m["time"][3])
    assert m["dt"][3] == pytest.approx(300.0)  # closest at the start, 3 m from the goal
    assert m["start_distance"][3] == pytest.approx(3.0)


def test_aggregate_is_the_table_row():
    joints, targets, penetration = four_clips()
    row = aggregate(metrics_of(joints, targets, penetration))
    assert row["clips"] == 4
    assert row["suc"] == pytest.approx(50.0)  # reach and skate
    assert row["time"] == pytest.approx((1.9 + 0.0) / 2)  # the skate clip starts within 20 cm of its goal
    assert row["pen"] == pytest.approx(15.0)


def test_padding_frames_are_never_read():
    joints, targets, penetration = four_clips()
    padded = np.concatenate([joints, np.full((4, 7, 22, 3), 1e6)], axis=1)
    pen = np.concatenate([penetration, np.full((4, 7), 10**6)], axis=1)
    lengths = np.full(4, FRAMES)
    a = metrics_of(joints, targets, penetration)
    b = clip_metrics(padded, FPS, lengths, targets, np.ones((4, 5), bool), pen, FOOT_REST, padded, FPS, lengths)
    for key in a:
        np.testing.assert_allclose(a[key], b[key], equal_nan=True)


def test_erp_by_hand():
    def track(values):  # 1-D positions along x as [1, T, 1, 3]
        out = np.zeros((1, len(values), 1, 3))
        out[0, :, 0, 0] = values
        return out

    origin = np.zeros((1, 3))
    one = np.array([1])
    two = np.array([2])
    # a = (0, 5), b = (5): delete a's 0 (its distance to the gap, 0) and match 5 with 5
    assert erp(track([0, 5]), two, track([5]), one, origin)[0] == pytest.approx(0.0)
    # a = (1, 2), b = (1): match 1-1 (0), delete 2 (2)
    assert erp(track([1, 2]), two, track([1]), one, origin)[0] == pytest.approx(2.0)
    # with the gap at x = 2 the deletion is free
    assert erp(track([1, 2]), two, track([1]), one, np.array([[2.0, 0, 0]]))[0] == pytest.approx(0.0)
    # symmetric, and lengths pick the real part
    a, b = track([0.3, 1.0, 2.5, 9.0]), track([0.0, 1.2, 9.0])
    la, lb = np.array([3]), np.array([2])
    assert erp(a, la, b, lb, origin)[0] == pytest.approx(erp(b, lb, a, la, origin)[0])
    assert erp(a, la, b, lb, origin)[0] == pytest.approx(erp(a[:, :3], la, b[:, :2], lb, origin)[0])


def test_body_penetration_counts_distinct_solid_voxels():
    volume = np.zeros((10, 10, 10), bool)
    volume[5:] = True  # x >= 0.5 m is solid (unit 0.1 m, origin 0)
    scenes = SceneVolumes.from_dense([volume, np.zeros_like(volume)], [(0.0, 0.0, 0.0)] * 2, [0.1, 0.1])
    body = np.array([
        [0.12, 0.12, 0.12],  # free voxel (1, 1, 1)
        [0.55, 0.15, 0.15],  # solid (5, 1, 1)
        [0.58, 0.12, 0.18],  # the same solid voxel again
        [0.75, 0.45, 0.35],  # solid (7, 4, 3)
        [0.25, 0.25, -0.05],  # below the volume: the world's edge is solid
    ], np.float32)
    counts = body_penetration(torch.from_numpy(np.stack([body, body])), scenes)
    assert counts.tolist() == [3, 1]  # the empty second scene: only the outside point
    assert body_penetration(body[None], scenes, volume_index=np.array([1])).tolist() == [1]


def test_body_penetration_ignores_vertices_on_a_free_voxels_face():
    volume = np.zeros((4, 4, 4), bool)
    volume[2:] = True  # x >= 0.2 m solid
    scenes = SceneVolumes.from_dense([volume], [(0.0, 0.0, 0.0)], [0.1])
    on_face = np.array([[[0.2 + 2e-5, 0.15, 0.15], [0.2 + 5e-3, 0.25, 0.15]]], np.float32)
    assert body_penetration(on_face, scenes).tolist() == [1]  # the first is 0.02 mm from free space
