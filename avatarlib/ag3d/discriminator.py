"""AG3D's discriminators: the image, the normal map and the face crops of both.

Each head is a conditioned StyleGAN2-style discriminator (:class:`avatarlib.discriminator.
Discriminator`) on the camera and pose: the image head sees the super-resolved image beside the
raw one upsampled (EG3D's dual discrimination), the normal head the normal map, the face heads
crops around the projected head. :mod:`avatarlib.ag3d.training` combines their logits.

Legend: ``B`` batch, ``r`` the raw rendered side.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .._checks import check_device, check_tensor
from ..discriminator import Discriminator


def crop(images: torch.Tensor, centres: torch.Tensor, window: float, size: int) -> torch.Tensor:
    """(B, C, size, size) square crops of images (B, C, H, W) around centres (B, 2) in [-1, 1],
    ``window`` the crop's side as a fraction of the image's (AG3D's face crops)."""
    dims = {}
    check_tensor("images", images, ("B", "C", "H", "W"), dims)
    check_tensor("centres", centres, ("B", 2), dims)
    check_device("centres", centres, images, "images")
    if not 0 < window <= 2 or size < 1:
        raise ValueError(f"window, size: expected in (0, 2] and >= 1, got {window}, {size}")
    theta = torch.zeros(len(images), 2, 3, dtype=images.dtype, device=images.device)
    theta[:, 0, 0] = theta[:, 1, 1] = window
    theta[:, :, 2] = centres
    grid = F.affine_grid(theta, (len(images), images.shape[1], size, size), align_corners=False)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="border", align_corners=False)


class AG3DDiscriminator(nn.Module):
    """AG3D's four discriminators, conditioned on (B, condition_dim): the image (the
    super-resolved one beside the raw one upsampled, 6 channels at 2r), the normal map (r), and
    crops around the face of the image and of the normal map. Each head has its own logit and
    its own loss (AG3D supp. Eq. 1); :meth:`forward` sums them, for a quick look."""

    HEADS = ("image", "normal", "face", "face_normal")

    def __init__(
        self,
        resolution: int,
        condition_dim: int,
        face: int = 16,
        normal: bool = True,
        faces: bool = True,
        channels: tuple = (16, 32, 64, 64, 64),
    ):
        """Build the heads in use.

        Args:
            resolution: r, the raw rendered side (the image head sees 2r).
            condition_dim: size of the condition vector (camera and pose).
            face: side of the image's face crop (the normal map's is ``face // 2``).
            normal: use the normal-map heads.
            faces: use the face-crop heads.
            channels: each head's widths (:class:`~avatarlib.discriminator.Discriminator`).
        """
        super().__init__()
        use = {"image": True, "normal": normal, "face": faces, "face_normal": normal and faces}
        sizes = {
            "image": (2 * resolution, 6),
            "normal": (resolution, 3),
            "face": (face, 3),
            "face_normal": (face // 2, 3),
        }
        self.heads = nn.ModuleDict(
            {
                k: Discriminator(sizes[k][0], channels, sizes[k][1], condition_dim)
                for k in self.HEADS
                if use[k]
            }
        )

    def logits(self, inputs: dict, condition: torch.Tensor, names=None) -> dict:
        """The heads' logits ``{name: (B,)}`` on their inputs (see :func:`discriminator_inputs`),
        for the heads ``names`` (None: all)."""
        names = self.heads.keys() if names is None else names
        return {k: self.heads[k](inputs[k], condition) for k in names}

    def forward(self, inputs: dict, condition: torch.Tensor) -> torch.Tensor:
        """inputs: a dict of the heads' images -> the sum of their logits (B,)."""
        return sum(self.logits(inputs, condition).values())


def discriminator_inputs(
    rgb: torch.Tensor,
    raw: torch.Tensor,
    normals: torch.Tensor,
    face_centres: torch.Tensor,
    face: int = 16,
    window: float = 0.25,
) -> dict:
    """The four heads' inputs in [-1, 1] from images in their natural ranges.

    Args:
        rgb: (B, 3, 2r, 2r) super-resolved images in [0, 1].
        raw: (B, 3, r, r) raw rendered images in [0, 1].
        normals: (B, 3, r, r) normal maps in [-1, 1].
        face_centres: (B, 2) the faces' centres in [-1, 1] (grid_sample coordinates).
        face: side of the image's face crop (the normal map's is ``face // 2``).
        window: the crops' side as a fraction of the image's.

    Returns:
        dict of the heads' inputs: ``"image"`` (B, 6, 2r, 2r), ``"normal"`` (B, 3, r, r),
        ``"face"`` (B, 3, face, face), ``"face_normal"`` (B, 3, face // 2, face // 2).
    """
    up = F.interpolate(raw, size=rgb.shape[-1], mode="bilinear", align_corners=False)
    return {
        "image": torch.cat([rgb, up], 1) * 2 - 1,
        "normal": normals,
        "face": crop(rgb, face_centres, window, face) * 2 - 1,
        "face_normal": crop(normals, face_centres, window, face // 2),
    }
