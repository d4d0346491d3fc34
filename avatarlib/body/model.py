"""A generic SMPL-shaped body model (SMPL paper, Eq. 1-4).

Legend: ``B`` batch, ``V`` vertices, ``J`` joints, ``K`` shape parameters, ``F`` faces.

    T(beta, theta) = v_template + S beta + P(theta)            shape and pose blend shapes
    J(beta)        = J_regressor (v_template + S beta)         rest joints
    M(beta, theta) = LBS(T, J(beta), theta, weights)           posed mesh

The same class holds the course's stick figure (built by ``data_synth``) and a real SMPL model
read from its official file (see :mod:`avatarlib.body.smpl_io`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from .._checks import check_device, check_index, check_same, check_tensor, check_weights
from .kinematics import axis_angle_to_matrix, forward_kinematics
from .lbs import lbs
from .smpl_io import read_smpl_file, write_smpl_file


class BodyOutput(NamedTuple):
    vertices: torch.Tensor  # (B, V, 3) posed vertices
    joints: torch.Tensor  # (B, J, 3) posed joints
    bones: torch.Tensor  # (B, J, 4, 4) bone transforms A_j


class BodyModel(nn.Module):
    """SMPL-format body model: template, shape directions, regressor, weights, tree, faces.

    The arrays are checked when the model is built: their sizes agree, the weights are skinning
    weights (non-negative, rows summing to one) and the faces index the vertices.
    """

    def __init__(self, v_template, shapedirs, J_regressor, weights, parents, faces, posedirs=None):
        """Store the arrays (array-likes, converted to float32 or int64 buffers) and check them.

        Args:
            v_template: (V, 3) the template mesh's vertices.
            shapedirs: (V, 3, K) the shape blend shapes S.
            J_regressor: (J, V) rest joints from vertices.
            weights: (V, J) skinning weights.
            parents: (J,) each joint's parent (the root's is set to -1).
            faces: (F, 3) the triangles.
            posedirs: (9 (J-1), 3 V) the pose blend shapes P, or None (all zeros are dropped
                too: the pose correctives are then skipped).
        """
        super().__init__()
        f32 = dict(dtype=torch.float32)
        self.register_buffer("v_template", torch.as_tensor(np.asarray(v_template), **f32))
        self.register_buffer("shapedirs", torch.as_tensor(np.asarray(shapedirs), **f32))
        self.register_buffer("J_regressor", torch.as_tensor(np.asarray(J_regressor), **f32))
        self.register_buffer("weights", torch.as_tensor(np.asarray(weights), **f32))
        self.register_buffer("parents", torch.as_tensor(np.asarray(parents), dtype=torch.long))
        self.register_buffer("faces", torch.as_tensor(np.asarray(faces), dtype=torch.long))
        if posedirs is not None and np.any(np.asarray(posedirs)):
            self.register_buffer("posedirs", torch.as_tensor(np.asarray(posedirs), **f32))
        else:
            self.posedirs = None  # all-zero pose correctives are skipped
        self._check_arrays()

    def _check_arrays(self):
        V, J = self.v_template.shape[0], self.J_regressor.shape[0]
        dims = {"V": V, "J": J}
        check_tensor("v_template", self.v_template, ("V", 3), dims)
        check_tensor("shapedirs", self.shapedirs, ("V", 3, "K"), dims)
        check_tensor("J_regressor", self.J_regressor, ("J", "V"), dims)
        check_tensor("weights", self.weights, ("V", "J"), dims)
        check_weights("weights", self.weights)
        check_tensor("parents", self.parents, ("J",), dims, floating=False)
        check_tensor("faces", self.faces, ("F", 3), floating=False)
        check_index("faces", self.faces, V, "vertex indices")
        if self.posedirs is not None:
            check_tensor("posedirs", self.posedirs, (9 * (J - 1), 3 * V))
        self.parents[0] = -1

    @property
    def num_joints(self) -> int:
        return self.J_regressor.shape[0]

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[-1]

    # ---------------------------------------------------------------- files
    @classmethod
    def from_file(cls, path: str) -> BodyModel:
        """Load an SMPL model file (``.pkl``, official or plain, or ``.npz``)."""
        a = read_smpl_file(path)
        parents = np.asarray(a["kintree_table"])[0].astype(np.int64)
        posedirs = a.get("posedirs")
        if posedirs is not None:  # stored (V, 3, P); the model keeps (P, 3V)
            posedirs = np.asarray(posedirs).reshape(-1, np.asarray(posedirs).shape[-1]).T
        return cls(
            a["v_template"],
            a["shapedirs"],
            a["J_regressor"],
            a["weights"],
            parents,
            np.asarray(a["f"]).astype(np.int64),
            posedirs,
        )

    def smpl_arrays(self) -> dict:
        """The model as the seven SMPL arrays (``posedirs`` as (V, 3, 9 (J-1)))."""
        V, J = self.v_template.shape[0], self.num_joints
        posedirs = (
            np.zeros((V, 3, 9 * (J - 1)), np.float32)
            if self.posedirs is None
            else self.posedirs.T.reshape(V, 3, -1).cpu().numpy()
        )
        parents = self.parents.cpu().numpy().copy()
        return {
            "v_template": self.v_template.cpu().numpy(),
            "shapedirs": self.shapedirs.cpu().numpy(),
            "posedirs": posedirs,
            "J_regressor": self.J_regressor.cpu().numpy(),
            "weights": self.weights.cpu().numpy(),
            "kintree_table": np.stack([parents, np.arange(J)]).astype(np.int64),
            "f": self.faces.cpu().numpy().astype(np.int64),
        }

    def save(self, path: str) -> None:
        """Write the model in SMPL's pickle format, loadable by ``smplx.SMPL(path)``."""
        write_smpl_file(path, self.smpl_arrays())

    # ---------------------------------------------------------------- model
    def shaped(self, betas: torch.Tensor):
        """Rest-pose vertices and joints of a body shape.

        betas: (B, K') with K' <= K (missing shape parameters are zero)
        returns: vertices (B, V, 3), joints (B, J, 3)
        """
        check_tensor("betas", betas, ("B", "K"), finite=True)
        check_same("betas", betas, self.v_template, "the model")
        if betas.shape[1] > self.num_betas:
            raise ValueError(
                f"betas: expected at most {self.num_betas} shape parameters, got {betas.shape[1]}"
            )
        S = self.shapedirs[..., : betas.shape[1]]
        v = self.v_template + torch.einsum("vck,bk->bvc", S, betas)
        return v, self.J_regressor @ v

    def forward(
        self, betas: torch.Tensor, pose: torch.Tensor, transl: torch.Tensor | None = None
    ) -> BodyOutput:
        """Posed body.

        betas:  (B, K') shape parameters
        pose:   (B, J, 3) axis-angle per joint (joint 0 is the global orientation)
        transl: (B, 3) or None

        All inputs are finite (a NaN would reach every vertex) and on the model's device, betas
        and pose in its dtype (transl may be in another: it is added); an empty batch (B = 0)
        gives empty outputs.
        """
        dims = {}
        check_tensor("pose", pose, ("B", self.num_joints, 3), dims, finite=True)
        check_tensor("betas", betas, ("B", "K"), dims)
        check_same("pose", pose, self.v_template, "the model")
        if transl is not None:
            check_tensor("transl", transl, ("B", 3), dims, finite=True)
            check_device("transl", transl, self.v_template, "the model")
        v, joints = self.shaped(betas)
        R = axis_angle_to_matrix(pose)
        if self.posedirs is not None:
            eye = torch.eye(3, dtype=R.dtype, device=R.device)
            v = v + ((R[:, 1:] - eye).reshape(len(R), -1) @ self.posedirs).reshape(v.shape)
        posed_joints, bones = forward_kinematics(R, joints, self.parents)
        verts = lbs(v, self.weights, bones)
        if transl is not None:
            verts = verts + transl[:, None]
            posed_joints = posed_joints + transl[:, None]
            bones = bones.clone()
            bones[..., :3, 3] += transl[:, None]
        return BodyOutput(verts, posed_joints, bones)
