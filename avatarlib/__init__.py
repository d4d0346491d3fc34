"""avatarlib: a compact, tested reference implementation of gDNA and AG3D building blocks."""
import torch

# softplus with beta 100 makes denormal numbers that slow CPU matrix products several times
torch.set_flush_denormal(True)

from .body_model import BodyModel, BodyOutput  # noqa: E402
from .kinematics import axis_angle_to_matrix, forward_kinematics  # noqa: E402
from .lbs import blend_transforms, inverse_lbs, lbs  # noqa: E402

__all__ = ["BodyModel", "BodyOutput", "axis_angle_to_matrix", "forward_kinematics",
           "blend_transforms", "inverse_lbs", "lbs"]
