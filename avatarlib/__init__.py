"""avatarlib: a compact, tested reference implementation of gDNA and AG3D, by system.

The module map (``book/pages/library.md``) says which file holds which idea. The main objects,
re-exported here:

    body:       BodyModel, lbs, inverse_lbs, blend_transforms, forward_kinematics
    SNARF:      correspondences, SnarfSearch, SkinningField, OccupancyNetwork, SnarfAvatar
    Fast-SNARF: FastSnarf, WeightGrid, LearnedWeightGrid, VertexWeights
    gDNA:       CoarseModel, ShapeGenerator, WarpField, LatentCodes, NormalField
    AG3D:       AG3D, TriplaneGenerator, BodyDeformer, BodySdf, render_rays
    shared:     ImplicitMLP, Discriminator, fit, Checkpointed, extract_mesh, iou, frechet_distance,
                SupervisedFeatureNet

Importing avatarlib flushes denormal floats to zero (:mod:`avatarlib.runtime`). A function is
re-exported only where its name is not its module's (``lbs`` excepted, as it always was), so
``from avatarlib import broyden`` is the module :mod:`avatarlib.broyden`.
"""

from .runtime import flush_denormals

flush_denormals()

# the re-exports, sorted by module (the docstring above groups them by system)
from .ag3d import AG3D, AG3DConfig  # noqa: E402
from .ag3d_body_sdf import BodySdf  # noqa: E402
from .ag3d_deformer import BodyDeformer  # noqa: E402
from .ag3d_generator import TriplaneGenerator  # noqa: E402
from .ag3d_training import AG3DRecipe, train_ag3d  # noqa: E402
from .body_model import BodyModel, BodyOutput  # noqa: E402
from .discriminator import Discriminator  # noqa: E402
from .encoding import PositionalEncoding  # noqa: E402
from .fast_snarf import FastSnarf  # noqa: E402
from .frechet import frechet_distance  # noqa: E402
from .gdna_coarse import CoarseModel, CoarseRecipe, train_coarse  # noqa: E402
from .gdna_detail import DetailRecipe, NormalField, train_detail  # noqa: E402
from .gdna_generator import ShapeGenerator  # noqa: E402
from .gdna_warp import WarpField  # noqa: E402
from .kinematics import axis_angle_to_matrix, forward_kinematics  # noqa: E402
from .latent_codes import LatentCodes  # noqa: E402
from .lbs import blend_transforms, inverse_lbs, lbs  # noqa: E402
from .meshing import extract_mesh, marching_cubes  # noqa: E402
from .mlp import ImplicitMLP  # noqa: E402
from .occupancy import OccupancyNetwork  # noqa: E402
from .shape_metrics import iou, surface_distances  # noqa: E402
from .skinning_field import SkinningField  # noqa: E402
from .snarf import Correspondences, SnarfSearch, correspondences  # noqa: E402
from .snarf_avatar import SnarfAvatar  # noqa: E402
from .supervised_features import SupervisedFeatureNet  # noqa: E402
from .training import Checkpointed, fit  # noqa: E402
from .triplane import TriplaneDecoder, sample_triplanes  # noqa: E402
from .volume_rendering import render_rays  # noqa: E402
from .weight_grid import LearnedWeightGrid, VertexWeights, WeightGrid  # noqa: E402

__all__ = [
    # body
    "BodyModel",
    "BodyOutput",
    "axis_angle_to_matrix",
    "forward_kinematics",
    "blend_transforms",
    "inverse_lbs",
    "lbs",
    # SNARF
    "Correspondences",
    "SnarfSearch",
    "correspondences",
    "SkinningField",
    "OccupancyNetwork",
    "SnarfAvatar",
    # Fast-SNARF
    "FastSnarf",
    "LearnedWeightGrid",
    "VertexWeights",
    "WeightGrid",
    # gDNA
    "LatentCodes",
    "ShapeGenerator",
    "WarpField",
    "CoarseModel",
    "CoarseRecipe",
    "train_coarse",
    "DetailRecipe",
    "NormalField",
    "train_detail",
    # AG3D
    "TriplaneDecoder",
    "sample_triplanes",
    "TriplaneGenerator",
    "BodySdf",
    "BodyDeformer",
    "render_rays",
    "AG3D",
    "AG3DConfig",
    "AG3DRecipe",
    "train_ag3d",
    # shared
    "ImplicitMLP",
    "PositionalEncoding",
    "Discriminator",
    "Checkpointed",
    "fit",
    "extract_mesh",
    "marching_cubes",
    "iou",
    "surface_distances",
    "frechet_distance",
    "SupervisedFeatureNet",
    "flush_denormals",
]
