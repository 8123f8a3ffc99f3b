"""Batched rotation and frame math in torch (the controller side of :mod:`mob_builder.rotations`).

Shapes use ``...`` for any batch dims. Rotation matrices act on column vectors. The 6D form is
Zhou et al.'s: the first two columns of the matrix, ``[..., 6] = [r00, r10, r20, r01, r11, r21]``.
"""

from __future__ import annotations

import math

import torch


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """``[..., 3]`` axis-angle (rad) -> ``[..., 3, 3]`` (Rodrigues, exact near zero)."""
    angle = torch.linalg.norm(aa, dim=-1, keepdim=True)  # [..., 1]
    small = angle < 1e-6
    safe = torch.where(small, torch.ones_like(angle), angle)
    axis = aa / safe
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).unflatten(-1, (3, 3))
    sin = torch.sin(angle)[..., None]
    cos = torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(k.shape)
    rot = eye + sin * k + (1 - cos) * (k @ k)
    # first-order expansion for tiny angles: I + [aa]x
    ax, ay, az = aa.unbind(-1)
    k_small = torch.stack([zero, -az, ay, az, zero, -ax, -ay, ax, zero], dim=-1).unflatten(-1, (3, 3))
    return torch.where(small[..., None], eye + k_small, rot)


def matrix_to_rot6d(m: torch.Tensor) -> torch.Tensor:
    """``[..., 3, 3]`` -> ``[..., 6]`` (first two columns, column-major)."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def rot6d_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """``[..., 6]`` -> ``[..., 3, 3]`` by Gram-Schmidt (any 6 numbers give a rotation)."""
    a, b = r[..., :3], r[..., 3:]
    x = torch.nn.functional.normalize(a, dim=-1)
    b = b - (x * b).sum(-1, keepdim=True) * x
    y = torch.nn.functional.normalize(b, dim=-1)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def rotation_z(angle: torch.Tensor) -> torch.Tensor:
    """``[...]`` radians -> ``[..., 3, 3]`` counter-clockwise rotations about +z."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([c, -s, zero, s, c, zero, zero, zero, one], dim=-1).unflatten(-1, (3, 3))


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Map radians to ``[-pi, pi)``."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def matrix_to_axis_angle(m: torch.Tensor) -> torch.Tensor:
    """``[..., 3, 3]`` rotation matrices -> ``[..., 3]`` axis-angle (rad, angle in ``[0, pi]``).

    Through the unit quaternion by Shepperd's method (the largest of the four candidate
    denominators per element, stable at every angle, 180 degrees included), as
    :func:`mob_builder.rotations.matrix_to_axis_angle` does in numpy.
    """
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    candidates = torch.stack([1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22,
                              1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22], dim=-1)
    best = candidates.argmax(dim=-1, keepdim=True)
    r = torch.sqrt(torch.gather(candidates, -1, best).clamp(min=1e-12))[..., 0]
    s = 0.5 / r
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s01, s02, s12 = m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1]
    options = torch.stack([
        torch.stack([0.5 * r, d21 * s, d02 * s, d10 * s], dim=-1),
        torch.stack([d21 * s, 0.5 * r, s01 * s, s02 * s], dim=-1),
        torch.stack([d02 * s, s01 * s, 0.5 * r, s12 * s], dim=-1),
        torch.stack([d10 * s, s02 * s, s12 * s, 0.5 * r], dim=-1),
    ], dim=-2)  # [..., 4 candidates, 4 (w, x, y, z)]
    q = torch.gather(options, -2, best[..., None].expand(*best.shape[:-1], 1, 4))[..., 0, :]
    q = torch.where(q[..., :1] < 0, -q, q)
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    xyz = q[..., 1:]
    sin_half = torch.linalg.norm(xyz, dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, q[..., :1])
    small = sin_half < 1e-7
    k = torch.where(small, 2.0 / q[..., :1].clamp(min=1e-8), angle / torch.where(small, torch.ones_like(sin_half),
                                                                               sin_half))
    return xyz * k
