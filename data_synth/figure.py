"""A figure: primitives carried by the bones of a shaped, posed skeleton.

Legend: ``N`` points, ``P`` primitives.

The distance at a posed point is computed in each bone's neutral frame: the bone transform of
the pose (forward kinematics on the shaped skeleton) composed with the per-bone shape map of
:mod:`data_synth.shape_space` takes the neutral frame to posed space, and its inverse brings
the point back. The figure is therefore exactly articulated, never skinned: scans and images are
not produced by the model that the course then learns.
"""

from __future__ import annotations

import numpy as np
import torch

from avatarlib.body.kinematics import axis_angle_to_matrix, forward_kinematics

from .sdf import Primitives, combine, primitive_distances
from .shape_space import bone_affines
from .skeleton import JOINT, PARENTS, REST_JOINTS


class Figure:
    """Signed distance and colour parts of one clothed subject in one pose."""

    def __init__(
        self, prims: Primitives, betas, pose, joints_of_shape=None, wrinkles=None, transl=None
    ):
        """Pose the subject's primitives.

        Args:
            prims: the subject's primitives.
            betas: (K,) body shape.
            pose: (24, 3) axis-angle.
            joints_of_shape: callable betas (K,) -> (24, 3) rest joints of that shape (the body
                model's regressor, so that the figure and the body model share a skeleton);
                None: the template's rest joints.
            wrinkles: see :func:`data_synth.sdf.primitive_distances` (None: no wrinkles).
            transl: (3,) a translation of the whole figure, or None.
        """
        betas = np.asarray(betas, dtype=np.float64)
        pose = np.asarray(pose, dtype=np.float64)
        joints = REST_JOINTS if joints_of_shape is None else joints_of_shape(betas)
        R = axis_angle_to_matrix(torch.as_tensor(pose, dtype=torch.float64))
        _, bones = forward_kinematics(
            R[None], torch.as_tensor(joints)[None], torch.as_tensor(PARENTS)
        )
        to_posed = bones[0].numpy() @ bone_affines(betas)[0]
        if transl is not None:
            to_posed[:, :3, 3] += np.asarray(transl)
        self.to_posed = torch.as_tensor(to_posed, dtype=torch.float32)  # (24, 4, 4)
        self.to_neutral = torch.linalg.inv(torch.as_tensor(to_posed)).float()
        self.prims = prims
        self.wrinkles = wrinkles

    def _distances(self, x: torch.Tensor) -> torch.Tensor:
        T = self.to_neutral[self.prims.bone, :3]  # (P, 3, 4)
        P = len(T)
        # one matrix product gives every point in every primitive's frame, axis by axis
        xb = (T[:, :, :3].reshape(3 * P, 3) @ x.T + T[:, :, 3].reshape(3 * P, 1)).view(P, 3, -1)
        for p in self.prims.follow.nonzero()[:, 0].tolist():
            xb[p] = self._skirt_frame(
                x, xb[p], float(self.prims.follow[p]), float(self.prims.clip_c[p])
            ).T
        return primitive_distances(self.prims, xb[:, 0], xb[:, 1], xb[:, 2], self.wrinkles)

    def _skirt_frame(
        self, x: torch.Tensor, rigid: torch.Tensor, follow: float, length: float
    ) -> torch.Tensor:
        """Posed points (N, 3) in the neutral frame of a skirt that follows the thighs in part.

        A rigid skirt on the pelvis would stand still while the legs swing through it. Cloth
        hangs from the waist and is pushed by the thighs, so the skirt is skinned: a point's
        transform blends the pelvis's with the thighs', the thighs' share growing from 0 at the
        waist to ``follow`` at the hem (``length`` below the waist), split between the
        left and right thigh by the side the point is on (a 3 cm logistic across the middle).
        The weights are read at the point's rigid pelvis coordinates ``rigid`` (3, N), and the
        blended transform is inverted (inverse LBS with smooth posed-space weights).
        returns: (N, 3)
        """
        depth = (-rigid[1] / length).clamp(0, 1)  # 0 waist, 1 hem
        left = torch.sigmoid(rigid[0] / 0.03)  # +x is the left
        A = self.to_posed[[JOINT["pelvis"], JOINT["left_hip"], JOINT["right_hip"]]]
        w = torch.stack(
            [1 - follow * depth, follow * depth * left, follow * depth * (1 - left)], 1
        )  # (N, 3)
        M = torch.einsum("nj,jab->nab", w, A)  # (N, 4, 4)
        return torch.linalg.solve(M[:, :3, :3], (x - M[:, :3, 3])[..., None])[..., 0]

    def sdf(self, x: torch.Tensor, chunk: int = 32768) -> torch.Tensor:
        """Signed distance at posed points (negative inside).  x: (N, 3) -> (N,)."""
        return torch.cat(
            [combine(self.prims, self._distances(c)) for c in x.split(chunk)] + [x.new_zeros(0)]
        )

    def parts(self, x: torch.Tensor, chunk: int = 32768) -> torch.Tensor:
        """Colour part index of the primitive that owns each point.  x: (N, 3) -> (N,) long."""
        owner = [
            combine(self.prims, self._distances(c), with_owner=True)[1] for c in x.split(chunk)
        ]
        return self.prims.part[torch.cat(owner + [x.new_zeros(0, dtype=torch.long)])]

    def _gradient(self, x: torch.Tensor):
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            d = self.sdf(x)
            (g,) = torch.autograd.grad(d.sum(), x)
        return d.detach(), g

    def normals(self, x: torch.Tensor) -> torch.Tensor:
        """Unit outward normals, the normalised gradient of the distance.  x: (N, 3) -> (N, 3)."""
        return torch.nn.functional.normalize(self._gradient(x)[1], dim=-1)

    def project(self, x: torch.Tensor, steps: int = 2):
        """Points moved onto the zero level set by Newton steps along the gradient, and normals.

        x: (N, 3) -> points (N, 3), unit normals (N, 3) (the gradient before the last step,
        a fraction of a millimetre away).
        """
        for _ in range(steps):
            d, g = self._gradient(x)
            x = x - (d / g.pow(2).sum(-1).clamp_min(1e-8))[:, None] * g
        return x, torch.nn.functional.normalize(g, dim=-1)
