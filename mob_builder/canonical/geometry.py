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
