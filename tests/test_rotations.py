"""Rotation math: conversions agree with each other and with known rotations."""

import numpy as np
import pytest

from mob_builder import rotations as rot


def random_axis_angle(n, seed=0, max_angle=np.pi):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0, max_angle, size=(n, 1))


def test_axis_angle_matrix_round_trip():
    aa = random_axis_angle(500, max_angle=np.pi - 1e-3)
    back = rot.matrix_to_axis_angle(rot.axis_angle_to_matrix(aa))
    np.testing.assert_allclose(back, aa, atol=1e-7)


def test_matrix_is_rotation_and_matches_known_case():
    m = rot.axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(m @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-12)  # x -> y about +z
    ms = rot.axis_angle_to_matrix(random_axis_angle(50))
    np.testing.assert_allclose(ms @ np.swapaxes(ms, -1, -2), np.broadcast_to(np.eye(3), ms.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(ms), 1.0, atol=1e-12)


def test_small_and_half_turn_angles():
    tiny = np.array([[1e-9, 0, 0], [0, 0, 0]])
    np.testing.assert_allclose(rot.quat_to_axis_angle(rot.axis_angle_to_quat(tiny)), tiny, atol=1e-15)
    half = np.array([[0, np.pi, 0]])
    m = rot.axis_angle_to_matrix(half)
    np.testing.assert_allclose(rot.axis_angle_to_matrix(rot.matrix_to_axis_angle(m)), m, atol=1e-9)


def test_slerp_endpoints_midpoint_and_short_arc():
    q0 = rot.axis_angle_to_quat(np.array([0, 0, 0.0]))
    q1 = rot.axis_angle_to_quat(np.array([0, 0, 1.0]))
    mid = rot.quat_to_axis_angle(rot.quat_slerp(q0, q1, 0.5))
    np.testing.assert_allclose(mid, [0, 0, 0.5], atol=1e-12)
    np.testing.assert_allclose(rot.quat_slerp(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(rot.quat_slerp(q0, -q1, 1.0) * np.sign(q1[0]), q1 * np.sign(q1[0]), atol=1e-12)
    # -q1 is the same rotation: slerp must take the short way (angle 0.5, not pi - 0.5)
    mid_neg = rot.quat_to_axis_angle(rot.quat_slerp(q0, -q1, 0.5))
    np.testing.assert_allclose(mid_neg, [0, 0, 0.5], atol=1e-12)


def test_mirror_axis_angle_is_reflection_conjugation():
    aa = random_axis_angle(100, seed=3)
    m = np.diag([-1.0, 1.0, 1.0])
    expected = m @ rot.axis_angle_to_matrix(aa) @ m
    np.testing.assert_allclose(rot.axis_angle_to_matrix(rot.mirror_axis_angle(aa)), expected, atol=1e-12)
    np.testing.assert_allclose(rot.mirror_axis_angle(rot.mirror_axis_angle(aa)), aa)


@pytest.mark.parametrize("angle", [0.0, 0.7, -2.0])
def test_rotation_about_z(angle):
    m = rot.rotation_about_z(angle)
    np.testing.assert_allclose(m, rot.axis_angle_to_matrix(np.array([0, 0, angle])), atol=1e-12)


def test_y_up_to_z_up():
    np.testing.assert_allclose(rot.Y_UP_TO_Z_UP @ [0, 1, 0], [0, 0, 1])
    np.testing.assert_allclose(np.linalg.det(rot.Y_UP_TO_Z_UP), 1.0)


def test_axis_rotation_is_right_handed_about_each_axis():
    # a quarter turn about x takes y to z, about y takes z to x, about z takes x to y
    for axis, (src, dst) in {"x": (1, 2), "y": (2, 0), "z": (0, 1)}.items():
        m = rot.axis_rotation(axis, np.pi / 2)
        np.testing.assert_allclose(m @ np.eye(3)[src], np.eye(3)[dst], atol=1e-12)
    angles = np.linspace(-3.0, 3.0, 7).reshape(7, 1)
    m = rot.axis_rotation("z", angles)
    assert m.shape == (7, 1, 3, 3)
    np.testing.assert_allclose(m, rot.rotation_about_z(angles), atol=1e-12)
    with pytest.raises(ValueError, match="axis"):
        rot.axis_rotation("w", 1.0)


def test_rotation_between_is_the_smallest_rotation():
    rng = np.random.default_rng(4)
    for a, b in rng.normal(size=(50, 2, 3)):
        m = rot.rotation_between(a, 3.0 * b)  # lengths do not matter
        unit_a, unit_b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        np.testing.assert_allclose(m @ unit_a, unit_b, atol=1e-12)
        np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
        # smallest: the angle is the one between a and b, the axis is perpendicular to both
        aa = rot.matrix_to_axis_angle(m)
        np.testing.assert_allclose(np.linalg.norm(aa), np.arccos(np.clip(unit_a @ unit_b, -1, 1)), atol=1e-9)
        np.testing.assert_allclose([aa @ unit_a, aa @ unit_b], 0.0, atol=1e-9)
    np.testing.assert_array_equal(rot.rotation_between(np.array([0.0, 2.0, 0.0]), np.array([0.0, 1.0, 0.0])), np.eye(3))
    for a in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.3, -0.5, 0.8])):
        m = rot.rotation_between(a, -a)  # half turn about some axis perpendicular to a
        np.testing.assert_allclose(m @ a, -a, atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-12)


def test_body_root_rotation_faces_heading():
    # body +z (facing) -> world (cos h, sin h, 0); body +y (up) -> world +z; body +x (left) -> left
    for heading in (0.0, 1.0, -2.5):
        r = rot.body_root_rotation(np.array([heading]))[0]
        np.testing.assert_allclose(r @ [0, 0, 1], [np.cos(heading), np.sin(heading), 0], atol=1e-12)
        np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(r @ [1, 0, 0], [-np.sin(heading), np.cos(heading), 0], atol=1e-12)
    # pitch leans the body's facing axis down toward the floor, yaw turns the left side back
    lean = rot.body_root_rotation(0.0, pitch=0.3)
    np.testing.assert_allclose(lean @ [0, 0, 1], [np.cos(0.3), 0, -np.sin(0.3)], atol=1e-12)
    twist = rot.body_root_rotation(0.0, yaw=0.3)
    assert (twist @ [1, 0, 0])[0] < 0  # the left side (world +y at heading 0) moves toward -x
