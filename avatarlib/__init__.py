"""avatarlib: a compact, tested reference implementation of gDNA and AG3D, by system.

One subpackage a system, its imports running one way (ag3d -> fast_snarf -> snarf -> body;
gdna -> snarf): ``body``, ``snarf``, ``fast_snarf``, ``gdna``, ``ag3d``; what two systems share
lies flat beside them (the MLP, the discriminator and GAN losses, meshing, rasterising,
metrics, training, checkpoints, the C++ extension). The module map (``book/pages/library.md``)
says which file holds which idea. The main objects, re-exported here:

    body:       BodyModel, lbs, inverse_lbs, blend_transforms, forward_kinematics, VertexWeights
    SNARF:      correspondences, SnarfSearch, SkinningField, OccupancyNetwork, SnarfAvatar
    Fast-SNARF: FastSnarf, WeightGrid, LearnedWeightGrid
    gDNA:       CoarseModel, ShapeGenerator, WarpField, LatentCodes, NormalField
    AG3D:       AG3D, TriplaneGenerator, BodyDeformer, BodySdf, render_rays
    shared:     ImplicitMLP, Discriminator, fit, Checkpointed, extract_mesh, iou, frechet_distance,
                SupervisedFeatureNet

Importing avatarlib flushes denormal floats to zero (:mod:`avatarlib.runtime`). A subpackage's
``__init__`` re-exports nothing, so ``from avatarlib.snarf import broyden`` is the module
:mod:`avatarlib.snarf.broyden`, never a function of its name.
"""

# the main objects of each system (the docstring's table)
from .ag3d.body_sdf import BodySdf
from .ag3d.deformer import BodyDeformer
from .ag3d.generator import TriplaneGenerator
from .ag3d.model import AG3D, AG3DConfig
from .ag3d.training import AG3DRecipe, train_ag3d
from .ag3d.triplane import TriplaneDecoder, sample_triplanes
from .ag3d.volume_rendering import render_rays
from .body.kinematics import axis_angle_to_matrix, forward_kinematics
from .body.lbs import blend_transforms, inverse_lbs, lbs
from .body.model import BodyModel, BodyOutput
from .body.vertex_weights import VertexWeights
from .checkpoint import Checkpointed
from .discriminator import Discriminator
from .encoding import PositionalEncoding
from .fast_snarf.search import FastSnarf
from .fast_snarf.weight_grid import LearnedWeightGrid, WeightGrid
from .frechet import frechet_distance
from .gdna.coarse import CoarseModel, CoarseRecipe, train_coarse
from .gdna.detail import DetailRecipe, NormalField, train_detail
from .gdna.generator import ShapeGenerator
from .gdna.latent_codes import LatentCodes
from .gdna.warp import WarpField
from .meshing import extract_mesh, marching_cubes
from .mlp import ImplicitMLP
from .runtime import flush_denormals
from .shape_metrics import iou, surface_distances
from .snarf.avatar import SnarfAvatar
from .snarf.occupancy import OccupancyNetwork
from .snarf.search import Correspondences, SnarfSearch, correspondences
from .snarf.skinning_field import SkinningField
from .supervised_features import SupervisedFeatureNet
from .training import fit

flush_denormals()  # for the importing thread (avatarlib.runtime); the imports above compute nothing

__all__ = [
    # body
    "BodyModel",
    "BodyOutput",
    "axis_angle_to_matrix",
    "forward_kinematics",
    "blend_transforms",
    "inverse_lbs",
    "lbs",
    "VertexWeights",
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
