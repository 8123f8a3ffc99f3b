"""Batched linear blend skinning in torch (the hot path of posing)."""

from __future__ import annotations

import warnings

import numpy as np
import torch


class LinearBlendSkin:
    """LBS as one sparse matmul: ``v'_t = sum_j W[v, j] (R_tj (v - b_j) + t_tj)``.

    rest_vertices: ``[V, 3]`` skin vertices in the bind pose (metres).
    bind_positions: ``[J, 3]`` joint positions the skin was bound at.
    joint_indices, joint_weights: ``[V, K]`` sparse influences (rows sum to 1).

    Writing ``A_tj = [R_tj | t_tj - R_tj b_j]`` (3x4) and ``X[v, (j, b)] = W[v, j] [v; 1]_b``,
    every frame's vertices are ``X @ A`` with ``X`` a sparse ``[V, 4J]`` matrix of about
    ``4 * 1.3`` non-zeros a row (most mannequin vertices follow one joint). All frames of a
    batch go through one CSR matmul: no Python loop over frames or vertices.
    """

    def __init__(self, rest_vertices: np.ndarray, bind_positions: np.ndarray,
                 joint_indices: np.ndarray, joint_weights: np.ndarray) -> None:
        num_vertices = rest_vertices.shape[0]
        num_joints = bind_positions.shape[0]
        homogeneous = np.concatenate([rest_vertices, np.ones((num_vertices, 1))], axis=1)  # [V, 4]
        mixing = np.zeros((num_vertices, num_joints, 4), dtype=np.float32)
        rows = np.arange(num_vertices)
        for k in range(joint_indices.shape[1]):
            np.add.at(mixing, (rows, joint_indices[:, k]), joint_weights[:, k:k + 1] * homogeneous)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
            self._mixing = torch.from_numpy(mixing.reshape(num_vertices, num_joints * 4)).to_sparse_csr()
        self._bind = torch.from_numpy(np.ascontiguousarray(bind_positions, dtype=np.float32))  # [J, 3]
        self.num_vertices = num_vertices
        self.num_joints = num_joints

    def __call__(self, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
        """rotations ``[t, J, 3, 3]``, translations ``[t, J, 3]`` (world) -> vertices ``[t, V, 3]``."""
        rot = torch.as_tensor(np.ascontiguousarray(rotations), dtype=torch.float32)
        trn = torch.as_tensor(np.ascontiguousarray(translations), dtype=torch.float32)
        frames = rot.shape[0]
        offset = trn - torch.einsum("tjab,jb->tja", rot, self._bind)  # [t, J, 3]
        affine = torch.cat([rot, offset[..., None]], dim=-1)  # [t, J, 3, 4]
        stacked = affine.permute(1, 3, 0, 2).reshape(self.num_joints * 4, frames * 3)  # [(j,b), (t,a)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            flat = self._mixing @ stacked  # [V, t*3]
        # [V, (t, a)] -> [t, V, a] in two copies: a plain 2-D transpose, then [t, a, V] -> [t, V, a] one
        # frame at a time. The one-step permute gathers 12-byte runs at a stride of the whole frame
        # axis and was most of posing's time (3x slower for 24k vertices x 300 frames on CPU).
        by_frame = flat.t().contiguous().reshape(frames, 3, self.num_vertices)  # [t, a, V]
        return by_frame.transpose(1, 2).contiguous().numpy()
