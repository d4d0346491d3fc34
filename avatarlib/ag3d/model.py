"""AG3D (Dong et al. 2023) at CPU size: a 3D-aware GAN of clothed people learned from images.

The generator draws canonical triplanes from a latent code; the field at a canonical point is the
body model's signed distance plus a bounded learned residual (positive inside), and colour
features; posed points are sent to canonical space by :class:`~avatarlib.ag3d.deformer.
BodyDeformer`; the volume renderer (:mod:`avatarlib.ag3d.volume_rendering`) composites colour
features and normals along camera rays; super-resolution doubles the raw image; four
discriminators (:mod:`avatarlib.ag3d.discriminator`) judge the image, the normal map and their
face crops, all conditioned on camera and pose.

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

from .._checks import check_tensor
from ..normals import BACKGROUND, skin_normals
from ..rasterize import pixel_rays
from .body_sdf import BodySdf
from .deformer import BodyDeformer
from .generator import SuperResolution, TriplaneGenerator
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
    beta: float = 0.01  # initial density sharpness (AG3D: 0.1; 0.01 trains at CPU size)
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
