"""Rotation math on numpy arrays (axis-angle, matrices, unit quaternions).

Quaternions are ``[..., 4]`` in ``(w, x, y, z)`` order. Axis-angle vectors are ``[..., 3]``
radians (direction = axis, norm = angle). Matrices are ``[..., 3, 3]`` and act on column
vectors (``p_world = R @ p_local``). The controller's 6D form and the batched torch versions
live in :mod:`mob_builder.canonical.geometry`.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-8


def axis_angle_to_quat(aa: np.ndarray) -> np.ndarray:
    """``[..., 3]`` axis-angle (rad) -> ``[..., 4]`` unit quaternion (w, x, y, z)."""
    aa = np.asarray(aa, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a, with its Taylor series near 0 so tiny angles stay exact
    small = angle < 1e-6
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half), aa * k], axis=-1)


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """``[..., 4]`` unit quaternion -> ``[..., 3]`` axis-angle with angle in ``[0, pi]``."""
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0, -q, q)  # w >= 0 gives the shortest rotation
    xyz = q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-7
    k = np.where(small, 2.0 / np.maximum(q[..., :1], _EPS), angle / np.where(small, 1.0, s))
    return xyz * k


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of ``[..., 4]`` quaternions (apply b first, then a)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc.

    ``q0, q1``: ``[..., 4]`` unit quaternions; ``t``: weights broadcastable to ``[...]``
    (0 gives q0, 1 gives q1). Returns ``[..., 4]`` unit quaternions.
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6  # nearly identical: linear blend is exact to first order
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """``[..., 3]`` axis-angle (rad) -> ``[..., 3, 3]`` rotation matrix (Rodrigues)."""
    return quat_to_matrix(axis_angle_to_quat(aa))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``[..., 4]`` unit quaternion -> ``[..., 3, 3]`` rotation matrix."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(w.shape + (3, 3))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` rotation matrix -> ``[..., 4]`` unit quaternion (w >= 0).

    Shepperd's method: picks the largest of the four candidate denominators per element, so
    it is stable for every rotation including 180 degrees.
    """
    m = np.asarray(m, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    candidates = np.stack([
        1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22,
        1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22,
    ], axis=-1)
    best = np.argmax(candidates, axis=-1)
    r = np.sqrt(np.maximum(np.take_along_axis(candidates, best[..., None], -1)[..., 0], _EPS))
    s = 0.5 / r
    qs = [
        np.stack([0.5 * r, (m[..., 2, 1] - m[..., 1, 2]) * s, (m[..., 0, 2] - m[..., 2, 0]) * s,
                  (m[..., 1, 0] - m[..., 0, 1]) * s], -1),
        np.stack([(m[..., 2, 1] - m[..., 1, 2]) * s, 0.5 * r, (m[..., 0, 1] + m[..., 1, 0]) * s,
                  (m[..., 0, 2] + m[..., 2, 0]) * s], -1),
        np.stack([(m[..., 0, 2] - m[..., 2, 0]) * s, (m[..., 0, 1] + m[..., 1, 0]) * s, 0.5 * r,
                  (m[..., 1, 2] + m[..., 2, 1]) * s], -1),
        np.stack([(m[..., 1, 0] - m[..., 0, 1]) * s, (m[..., 0, 2] + m[..., 2, 0]) * s,
                  (m[..., 1, 2] + m[..., 2, 1]) * s, 0.5 * r], -1),
    ]
    q = np.choose(best[..., None], qs)
    q = np.where(q[..., :1] < 0, -q, q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def matrix_to_axis_angle(m: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` rotation matrix -> ``[..., 3]`` axis-angle (rad)."""
    return quat_to_axis_angle(matrix_to_quat(m))


def rotation_about_z(angle: float | np.ndarray) -> np.ndarray:
    """Rotation matrix ``[..., 3, 3]`` of ``angle`` radians counter-clockwise about +z."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    zero, one = np.zeros_like(c), np.ones_like(c)
    return np.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).reshape(c.shape + (3, 3))


_AXES = {"x": 0, "y": 1, "z": 2}


def axis_rotation(axis: str, angle: float | np.ndarray) -> np.ndarray:
    """Rotation matrix ``[..., 3, 3]`` of ``angle`` radians (right-handed) about coordinate
    axis ``"x"``, ``"y"`` or ``"z"`` of the frame it acts in; ``angle`` is ``[...]``.

    Computed as :func:`axis_angle_to_matrix` of ``angle * e_axis``, so it is bit-for-bit the
    matrix a body model makes of the same axis-angle parameter (:func:`rotation_about_z` is the
    closed form and agrees to rounding).
    """
    if axis not in _AXES:
        raise ValueError(f"axis must be one of {tuple(_AXES)}, got {axis!r}")
    angle = np.asarray(angle, dtype=np.float64)
    aa = np.zeros(angle.shape + (3,))
    aa[..., _AXES[axis]] = angle
    return axis_angle_to_matrix(aa)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation ``[3, 3]`` taking direction ``a`` ``[3]`` to direction ``b`` ``[3]``.

    Neither needs unit length. Opposite directions have no unique smallest rotation: the half
    turn is then taken about an axis perpendicular to ``a`` (built from ``a x y``, or ``a x x``
    when ``a`` is nearly along y).
    """
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    c = float(np.dot(a, b))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [0.0, 1.0, 0.0] if abs(a[1]) < 0.9 else [1.0, 0.0, 0.0])
        return axis_angle_to_matrix(perp / np.linalg.norm(perp) * np.pi)
    return axis_angle_to_matrix(axis / s * np.arctan2(s, c))


def body_root_rotation(heading: float | np.ndarray, pitch: float | np.ndarray = 0.0,
                       yaw: float | np.ndarray = 0.0) -> np.ndarray:
    """Root orientation ``[..., 3, 3]`` of an SMPL-family body facing world ``(cos h, sin h, 0)``.

    The rest body faces +z of its own frame with y up and its left side at +x;
    ``Rz(h + pi/2) @ Rx(pi/2)`` carries it to the z-up world facing ``heading`` (rad, ``[...]``).
    ``pitch`` (positive leans forward, about body x) and ``yaw`` (about body y, positive turns
    the left side backward) tilt the pelvis in the body frame first; both broadcast to
    ``heading``'s shape.
    """
    heading = np.asarray(heading, dtype=np.float64)
    shape = heading.shape
    pitch = np.broadcast_to(np.asarray(pitch, dtype=np.float64), shape)
    yaw = np.broadcast_to(np.asarray(yaw, dtype=np.float64), shape)
    up = axis_rotation("x", np.full(shape, np.pi / 2))
    return rotation_about_z(heading + np.pi / 2) @ up @ axis_rotation("y", yaw) @ axis_rotation("x", pitch)


#: Rotation taking a y-up world to the z-up world: +90 degrees about +x (y -> z, z -> -y).
Y_UP_TO_Z_UP: np.ndarray = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def mirror_axis_angle(aa: np.ndarray) -> np.ndarray:
    """Reflect rotations across the x = 0 plane: ``R -> M R M`` with ``M = diag(-1, 1, 1)``.

    In axis-angle this keeps the x component and negates y and z (a reflection maps a
    rotation about axis a by angle t to a rotation about ``-M a`` by ``t``).
    """
    return np.asarray(aa) * np.array([1.0, -1.0, -1.0], dtype=np.asarray(aa).dtype)
