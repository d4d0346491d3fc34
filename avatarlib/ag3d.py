"""AG3D (Dong et al. 2023) at CPU size: a 3D-aware GAN of clothed people learned from images.

The generator draws canonical triplanes from a latent code; the field at a canonical point is the
body model's signed distance plus a bounded learned residual (positive inside), and colour
features; posed points are sent to canonical space by :class:`~avatarlib.ag3d_deformer.
BodyDeformer`; the volume renderer (:mod:`avatarlib.volume_rendering`) composites colour
features and normals along camera rays; super-resolution doubles the raw image; four
discriminators judge the image, the normal map and their face crops, all conditioned on camera
and pose.

    planes, w = G(z)                                    (B, 3, C, R, R)
    d(x_c) = d_body(x_c) + b tanh(f(x_c) / b)           f: triplane decoder; b: 15 cm if f > 0
                                                        (clothes, hair), 2 cm if not
    sigma = sigmoid(d / beta) / beta                    AG3D's SDF density, beta learned
    n = -M^-T grad d / |.|                              posed unit normal (M blended rotation)

Legend: ``B`` batch, ``r`` rendered side, ``F`` colour features (RGB first), ``J`` bones.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from ._checks import check_device, check_tensor
from .ag3d_body_sdf import BodySdf
from .ag3d_deformer import BodyDeformer
from .ag3d_generator import SuperResolution, TriplaneGenerator
from .discriminator import Discriminator
from .normals import BACKGROUND, skin_normals
from .rasterize import pixel_rays
from .triplane import SdfDensity, TriplaneDecoder, sample_triplanes
from .volume_rendering import render_rays


@dataclasses.dataclass
class AG3DConfig:
    latent_dim: int = 64
    channels: int = 16  # per plane (EG3D: 32)
    plane_resolution: int = 64  # (EG3D: 256)
    features: int = 16  # composited colour features, RGB first (EG3D: 32)
    resolution: int = 32  # rendered side; the output is twice that (AG3D: 256 -> 512)
    focal: float = 64.0  # pixels at ``resolution``
    coarse: int = 24  # samples per ray (AG3D trains with 36 + 36)
    fine: int = 24
    beta: float = 0.01  # initial density sharpness (AG3D: 0.1; see the chapter)
    beta_floor: float = 0.004  # its least value, about a third of the fine sample spacing
    bound: float = 0.15  # the largest residual outward of the body (clothing, hair)
    inward: float = 0.02  # and inward: the body cannot be carved away
    threshold: float = 0.15  # empty-space skipping radius (AG3D supp. 1.1: 0.15; code: 0.12)
    box: float = 2.0  # triplane cube side, metres (AG3D: 1.9)
    superres_padding: str = "replicate"  # "zeros" drew a frame at the white border


class Rendered(NamedTuple):
    rgb: torch.Tensor  # (B, 3, 2r, 2r) super-resolved, in [0, 1] (white background)
    raw: torch.Tensor  # (B, 3, r, r) the composited RGB
    normals: torch.Tensor  # (B, 3, r, r) composited unit normals in camera axes
    opacity: torch.Tensor  # (B, r, r)
    gradients: torch.Tensor  # (M, 3) canonical distance gradients (for the eikonal loss)
    evaluations: int  # field evaluations


def body_ray_bounds(
    origin: torch.Tensor, directions: torch.Tensor, points: torch.Tensor, radius: float
):
    """Where rays from origin (3,) along unit directions (R, 3) cross the union of spheres of
    ``radius`` around points (S, 3), in front of the origin: near (R,) (0 if the origin is
    inside a sphere), far (R,), hit (R,) bool (near = far = 0 where not). AG3D samples a fixed
    depth slab around the body; these bounds hug the body along each ray."""
    check_tensor("origin", origin, (3,))
    check_tensor("directions", directions, ("R", 3))
    check_tensor("points", points, ("S", 3))
    if radius <= 0:
        raise ValueError(f"radius: expected > 0, got {radius}")
    rel = points - origin  # (S, 3)
    s = directions @ rel.T  # (R, S) depth
    perp2 = rel.square().sum(-1) - s.square()
    half = (radius**2 - perp2).clamp_min(0).sqrt()
    crossed = (perp2 < radius**2) & (s + half > 0)
    inf = torch.tensor(float("inf"), dtype=s.dtype, device=s.device)
    near = torch.where(crossed, s - half, inf).amin(1)
    far = torch.where(crossed, s + half, -inf).amax(1)
    hit = crossed.any(1)
    return near.where(hit, 0).clamp_min(0), far.where(hit, 0), hit


def project(points: torch.Tensor, cameras: torch.Tensor, focal: float, resolution: int):
    """(B, 2) grid_sample coordinates in [-1, 1] (x right, y down) of world points (B, 3) seen
    by pinhole cameras (B, 4, 4) (world to camera) of ``focal`` pixels at ``resolution``."""
    dims = {}
    check_tensor("points", points, ("B", 3), dims)
    check_tensor("cameras", cameras, ("B", 4, 4), dims)
    p = (cameras[:, :3, :3] @ points[..., None])[..., 0] + cameras[:, :3, 3]
    return torch.stack([p[:, 0], -p[:, 1]], 1) / -p[:, 2:] * (2 * focal / resolution)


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


class AG3D(nn.Module):
    """Generator, field, renderer and super-resolution of AG3D, for one canonical body."""

    def __init__(
        self,
        vertices: torch.Tensor,
        faces: torch.Tensor,
        weights: torch.Tensor,
        config: AG3DConfig = AG3DConfig(),
        prior: BodySdf | None = None,
        deformer: BodyDeformer | None = None,
    ):
        """The prior and deformer are fixed functions of the body, and building the distance grid
        is not cheap: pass them when several models share one body.

        Args:
            vertices: (V, 3) the body model's vertices in its canonical pose and shape.
            faces: (F, 3) its triangles.
            weights: (V, J) its skinning weights.
            config: sizes and constants (:class:`AG3DConfig`; its fields give AG3D's values).
            prior: the body's :class:`BodySdf` if already built for it (None: built here).
            deformer: the body's :class:`BodyDeformer` if already built (None: built here).
        """
        super().__init__()
        c = self.config = config
        self.generator = TriplaneGenerator(
            c.latent_dim, channels=c.channels, resolution=c.plane_resolution
        )
        self.decoder = TriplaneDecoder(c.channels, c.features)
        nn.init.zeros_(self.decoder.net[-1].weight)  # the first field is the body itself
        nn.init.zeros_(self.decoder.net[-1].bias)
        self.density = SdfDensity(c.beta, c.beta_floor)
        self.superres = SuperResolution(c.features, padding_mode=c.superres_padding)
        self.prior = prior or BodySdf(vertices, faces)
        self.deformer = deformer or BodyDeformer(vertices, weights, threshold=c.threshold)
        self.register_buffer("centre", (vertices.min(0).values + vertices.max(0).values) / 2)

    def canonical_field(self, planes: torch.Tensor, x: torch.Tensor):
        """Distance (M,), colour features (M, F) and distance gradient (M, 3) at canonical
        points x (M, 3) of one person's planes (1, 3, C, R, R)."""
        c = self.config
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            feats = sample_triplanes(planes, (x - self.centre)[None], c.box)[0]
            raw, colour = self.decoder(feats)
            b = torch.where(raw > 0, c.bound, c.inward)
            residual = b * torch.tanh(raw / b)
            (g_res,) = torch.autograd.grad(
                residual.sum(), x, create_graph=torch.is_grad_enabled() and planes.requires_grad
            )
        # the body's distance is a constant of the networks: no graph through it
        return self.prior(x.detach()) + residual, colour, self.prior.gradient(x) + g_res

    def posed_field(self, planes: torch.Tensor, bones: torch.Tensor, x: torch.Tensor):
        """Distance (M,), features (M, F), unit posed normals (M, 3) and canonical gradients
        (M', 3) at posed points x (M, 3) under bones (1, J, 4, 4): the deepest canonical
        candidate of each (AG3D); points without one are empty."""
        corr = self.deformer.canonical(x[None], bones)
        valid = corr.valid[0]  # (M, K)
        rows, ks = valid.nonzero(as_tuple=True)
        sdf_c, colour_c, grad_c = self.canonical_field(planes, corr.points[0][rows, ks])
        score = sdf_c.new_full(valid.shape, float("-inf")).index_put((rows, ks), sdf_c.detach())
        count = torch.arange(len(rows), device=rows.device)
        index = rows.new_full(valid.shape, -1).index_put((rows, ks), count)
        cand = index.gather(1, score.argmax(1, keepdim=True))[:, 0]  # (M,)
        has = cand >= 0
        chosen = cand[has]
        M = len(x)
        sdf = sdf_c.new_full((M,), -self.prior.band).index_put((has,), sdf_c[chosen])
        colour = colour_c.new_zeros(M, colour_c.shape[1]).index_put((has,), colour_c[chosen])
        x_c = corr.points[0][rows[chosen], ks[chosen]]
        weights = self.deformer.field(x_c)
        n = skin_normals(-grad_c[chosen][None], weights, bones)[0]
        normals = n.new_zeros(M, 3).index_put((has,), n)
        return sdf, colour, normals, grad_c[chosen]

    def render(
        self,
        planes: torch.Tensor,
        w: torch.Tensor,
        bones: torch.Tensor,
        cameras: torch.Tensor,
        skip: bool = True,
        bounds: str = "body",
        generator: torch.Generator | None = None,
    ) -> Rendered:
        """Render posed people from cameras.

        ``bounds="sphere", skip=False`` is the plain renderer.

        Args:
            planes: (B, 3, C, R, R) the people's triplanes.
            w: (B, W) their styles (for the super-resolution).
            bones: (B, J, 4, 4) the poses' bone transforms.
            cameras: (B, 4, 4) world to camera.
            skip: evaluate only samples within ``config.threshold`` of the body (AG3D's
                empty-space skipping).
            bounds: ``"body"`` samples each ray where it passes within ``config.threshold`` of
                the posed body's vertices (:func:`body_ray_bounds`), ``"sphere"`` inside one
                sphere around the whole body.
            generator: random generator of the ray samples, or a sequence of one per image
                (so that an image's samples do not depend on the images before it: a batch
                split over ranks draws them alike); None: torch's global one.

        Returns:
            :class:`Rendered`: rgb (B, 3, 2r, 2r), raw (B, 3, r, r), normals (B, 3, r, r),
            opacity (B, r, r), gradients (M, 3) and the number of field evaluations.
        """
        dims = {}
        check_tensor("planes", planes, ("B", 3, self.config.channels, "R", "R"), dims)
        check_tensor("bones", bones, ("B", self.deformer.weights.shape[1], 4, 4), dims)
        check_tensor("cameras", cameras, ("B", 4, 4), dims)
        c, r = self.config, self.config.resolution
        directions = pixel_rays(r, c.focal, cameras.dtype, cameras.device).reshape(-1, 3)
        n_features, images, gradients, evaluations = c.features, [], [], 0
        streams = generator if isinstance(generator, (list, tuple)) else [generator] * len(planes)
        if len(streams) != len(planes):
            raise ValueError(
                f"generator: expected one per image ({len(planes)}), got {len(streams)}"
            )
        for b in range(len(planes)):
            R, t = cameras[b, :3, :3], cameras[b, :3, 3]
            origin, dirs = -R.T @ t, directions @ R
            posed = self.deformer.posed_vertices(bones[b : b + 1])[0]
            if bounds == "body":
                near, far, hit = body_ray_bounds(origin, dirs, posed, c.threshold)
            elif bounds == "sphere":
                centre = posed.mean(0)
                radius = float((posed - centre).norm(dim=-1).max()) + c.threshold
                near, far, hit = body_ray_bounds(origin, dirs, centre[None], radius)
            else:
                raise ValueError(f"bounds: expected 'body' or 'sphere', got {bounds!r}")
            rays = hit.nonzero()[:, 0]

            def field(x):
                sdf, colour, normals, grad = self.posed_field(
                    planes[b : b + 1], bones[b : b + 1], x
                )
                gradients.append(grad)
                return self.density(sdf), torch.cat([colour, normals @ R.T], 1)

            def keep(x):
                return self.deformer.near_body(x[None], posed[None])[0]

            out = render_rays(
                field,
                origin.expand(len(rays), 3),
                dirs[rays],
                near[rays],
                far[rays],
                c.coarse,
                c.fine,
                keep if skip else None,
                True,
                streams[b],
            )
            evaluations += out.evaluations
            values = torch.cat([out.composite.values, out.composite.opacity[:, None]], 1)
            image = values.new_ones(r * r, n_features + 4).index_put((rays,), values)
            empty = values.new_ones(n_features + 4)
            empty[-1] = 0  # white, opacity 0
            images.append(image.where(hit[:, None], empty))
        image = torch.stack(images).view(len(planes), r, r, -1).permute(0, 3, 1, 2)
        features, normals, opacity = (
            image[:, :n_features],
            image[:, n_features : n_features + 3],
            image[:, -1],
        )
        normals = normals + (BACKGROUND - 1) * (1 - opacity[:, None])
        return Rendered(
            self.superres(features, w),
            features[:, :3],
            normals,
            opacity,
            torch.cat(gradients),
            evaluations,
        )

    def forward(
        self, z: torch.Tensor, bones: torch.Tensor, cameras: torch.Tensor, **kwargs
    ) -> Rendered:
        planes, w = self.generator(z)
        return self.render(planes, w, bones, cameras, **kwargs)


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
