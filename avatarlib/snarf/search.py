"""SNARF's correspondence search: which canonical points does forward skinning send to x_d?

For a posed point x_d, the canonical correspondences are the roots of (SNARF Eq. 5)

    g(x_c) = sum_j w_j(x_c) A_j x_c - x_d = 0

where w is a *canonical* skinning field. There may be several (where limbs touch) or none (a
point off the body). Broyden's method (:mod:`avatarlib.snarf.broyden`) starts from one seed per
selected bone, the posed point moved back rigidly by that bone: x_c = A_k^{-1} x_d. Each
converged seed is a candidate; the others are flagged invalid.

Gradients come from the implicit function theorem (SNARF Eq. 12-13): at a root,
dx_c/dtheta = -J^{-1} dg/dtheta with J = dg/dx_c, so the search itself runs without autograd.

Legend: ``B`` batch, ``N`` posed points, ``K`` seeds, ``J`` bones, ``M`` rows (B N K).
A weights function maps canonical points (M, 3) and the batch index of each (M,) to (M, J);
its rows are used as they come (they should sum to one: a skinning field's do), its shape is
checked.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from .._checks import check_number, check_same, check_tensor, has_values
from ..runtime import draw_device
from .broyden import broyden

#: SNARF's seeds: pelvis, hips, knees, shoulders, elbows.
SNARF_SEED_BONES = (0, 1, 2, 4, 5, 16, 17, 18, 19)

WeightsFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class Correspondences(NamedTuple):
    points: torch.Tensor  # (B, N, K, 3) canonical candidates
    valid: torch.Tensor  # (B, N, K) bool
    residual: torch.Tensor  # (B, N, K) |g| at each candidate


def blended_rows(weights: torch.Tensor, bones: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
    """(M, 3, 4) blended transforms sum_j w_j A_j, row m using the bones of batch[m]."""
    J = bones.shape[1]
    flat = bones[:, :, :3].reshape(len(bones), J, 12)
    T = weights.new_zeros(len(weights), 12)
    for b in torch.unique(batch).tolist():
        sel = (batch == b).nonzero()[:, 0]
        T = T.index_put((sel,), weights[sel] @ flat[b])
    return T.view(-1, 3, 4)


def _weights(
    weights_fn: WeightsFn, x: torch.Tensor, batch: torch.Tensor, bones: torch.Tensor
) -> torch.Tensor:
    """weights_fn(x, batch), checked to be (M, J)."""
    return check_tensor("weights_fn", weights_fn(x, batch), (len(x), bones.shape[1]))


def skin_rows(
    x: torch.Tensor, weights_fn: WeightsFn, bones: torch.Tensor, batch: torch.Tensor
) -> torch.Tensor:
    """Forward skinning of canonical rows x (M, 3) with the field's weights -> (M, 3)."""
    T = blended_rows(_weights(weights_fn, x, batch, bones), bones, batch)
    return (T[..., :3] @ x[..., None])[..., 0] + T[..., 3]


def jacobian(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) the exact Jacobian of a pointwise map fn: (..., 3) -> (..., 3) at x, by 3
    backward passes (one per output coordinate). fn's parameters should be detached."""
    with torch.enable_grad():
        x = x.detach().requires_grad_(True)
        y = fn(x)
        rows = [torch.autograd.grad(y[..., i].sum(), x, retain_graph=i < 2)[0] for i in range(3)]
    return torch.stack(rows, -2)


def skinning_jacobian(
    x: torch.Tensor, weights_fn: WeightsFn, bones: torch.Tensor, batch: torch.Tensor
) -> torch.Tensor:
    """(M, 3, 3) exact Jacobian d(skinned x)/dx, weights' variation included (3 backward passes)."""
    return jacobian(lambda p: skin_rows(p, weights_fn, bones.detach(), batch), x)


def inverse3(A: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) inverses by the adjugate; the identity where A is singular or not finite.

    Element-wise, so that ``torch.compile`` can fuse it (:mod:`avatarlib.fast_snarf.search`)."""
    a, b, c, d, e, f, g, h, i = A.flatten(-2).unbind(-1)
    cof = torch.stack(
        [
            e * i - f * h,
            c * h - b * i,
            b * f - c * e,
            f * g - d * i,
            a * i - c * g,
            c * d - a * f,
            d * h - e * g,
            b * g - a * h,
            a * e - b * d,
        ],
        -1,
    ).unflatten(-1, (3, 3))
    det = a * cof[..., 0, 0] + b * cof[..., 1, 0] + c * cof[..., 2, 0]
    ok = (det.abs() > 1e-12) & torch.isfinite(det)
    eye = torch.eye(3, dtype=A.dtype, device=A.device)
    return torch.where(ok[..., None, None], cof / torch.where(ok, det, 1)[..., None, None], eye)


def implicit_step(
    x: torch.Tensor, skinned: torch.Tensor, target: torch.Tensor, J_inv: torch.Tensor
) -> torch.Tensor:
    """(..., 3) roots x (detached) re-attached by the implicit function theorem (SNARF Eq. 12-13).

    skinned: (..., 3) the skinning of x, differentiable in the parameters theta; target: (..., 3)
    the posed points; J_inv: (..., 3, 3) the inverse Jacobian of g = skinned - target at x.
    The value is x; the gradient is dx_c/dtheta = -J^{-1} dg/dtheta.
    """
    dg = (skinned - skinned.detach()) - (target - target.detach())  # zero in value, g's variation
    return x - (J_inv.detach() @ dg[..., None])[..., 0]


def seed_points(posed: torch.Tensor, bones: torch.Tensor, seed_bones) -> torch.Tensor:
    """(B, N, K, 3): each posed point moved back rigidly by each seed bone, A_k^{-1} x_d.
    A singular seed bone is an error."""
    inv, info = torch.linalg.inv_ex(bones[:, list(seed_bones)])  # (B, K, 4, 4)
    if has_values(info) and (info != 0).any():
        b, k = (int(i) for i in (info != 0).nonzero()[0])
        raise ValueError(
            f"bones: expected invertible seed bones, got a singular bone "
            f"{list(seed_bones)[k]} in batch {b}"
        )
    return torch.einsum("bkij,bnj->bnki", inv[..., :3, :3], posed) + inv[:, None, :, :3, 3]


def correspondences(
    posed: torch.Tensor,
    bones: torch.Tensor,
    weights_fn: WeightsFn,
    seed_bones=SNARF_SEED_BONES,
    init: str = "rotation",
    max_steps: int = 50,
    cvg_thresh: float = 1e-5,
    dvg_thresh: float = 1.0,
    chunk: int = 20000,
    seeds: torch.Tensor | None = None,
) -> Correspondences:
    """All canonical candidates of each posed point (no gradients; see :func:`implicit_points`).

    A posed point (or seed) that is NaN or infinite gets only invalid candidates; the other
    points are searched as if it were not there. Empty batches (B = 0 or N = 0) give empty
    results.

    Args:
        posed: (B, N, 3) posed points.
        bones: (B, J, 4, 4) bone transforms relative to the canonical pose.
        weights_fn: the canonical skinning field.
        seed_bones: the K bones that seed the search.
        init: ``"rotation"`` starts from the inverse of the blended rotation (SNARF at test
            time), ``"exact"`` from the inverse of the exact Jacobian (SNARF in training).
        max_steps, cvg_thresh, dvg_thresh: Broyden's budget and thresholds on |g|
            (max_steps >= 0, 0 < cvg_thresh < dvg_thresh).
        chunk: posed points searched at once (bounds memory; >= 1).
        seeds: None, or (B, N, K, 3) canonical starting points given instead of ``seed_bones``.

    Returns:
        the :class:`Correspondences`, (B, N, K, 3) points, (B, N, K) valid and residual.
    """
    dims = {}
    check_tensor("posed", posed, ("B", "N", 3), dims)
    check_tensor("bones", bones, ("B", "J", 4, 4), dims, finite=True)
    check_same("posed", posed, bones, "bones")
    if init not in ("rotation", "exact"):
        raise ValueError(f"init: expected 'rotation' or 'exact', got {init!r}")
    _check_search(max_steps, cvg_thresh, dvg_thresh)
    check_number("chunk", chunk, 1, integer=True)
    if seeds is not None:
        check_tensor("seeds", seeds, ("B", "N", "K", 3), dims)
        check_same("seeds", seeds, posed, "posed")
    elif not seed_bones or not all(0 <= k < dims["J"] for k in seed_bones):
        raise ValueError(f"seed_bones: expected indices in [0, {dims['J']}), got {seed_bones}")
    B, N = posed.shape[0], posed.shape[1]
    K = seeds.shape[2] if seeds is not None else len(seed_bones)
    if N == 0:
        return Correspondences(
            posed.new_zeros(B, 0, K, 3),
            torch.zeros(B, 0, K, dtype=torch.bool, device=posed.device),
            posed.new_zeros(B, 0, K),
        )
    out = [], [], []
    with torch.no_grad():
        for start in range(0, N, chunk):
            part = posed[:, start : start + chunk]
            n = part.shape[1]
            x0 = (
                seeds[:, start : start + chunk]
                if seeds is not None
                else seed_points(part, bones, seed_bones)
            ).reshape(-1, 3)
            target = part[:, :, None].expand(-1, -1, K, -1).reshape(-1, 3)
            batch = torch.arange(B, device=posed.device).repeat_interleave(n * K)
            if init == "exact":
                J = skinning_jacobian(x0, weights_fn, bones, batch)
            else:
                J = blended_rows(_weights(weights_fn, x0, batch, bones), bones, batch)[..., :3]
            g = lambda x, rows: skin_rows(x, weights_fn, bones, batch[rows]) - target[rows]
            result = broyden(g, x0, inverse3(J), max_steps, cvg_thresh, dvg_thresh)
            for acc, value in zip(
                out,
                (
                    result.x.view(B, n, K, 3),
                    result.valid.view(B, n, K),
                    result.residual.view(B, n, K),
                ),
            ):
                acc.append(value)
    return Correspondences(*(torch.cat(acc, 1) for acc in out))


def _check_search(max_steps, cvg_thresh, dvg_thresh) -> None:
    check_number("max_steps", max_steps, 0, integer=True)
    check_number("cvg_thresh", cvg_thresh, 0, strict=True)
    check_number("dvg_thresh", dvg_thresh, cvg_thresh, strict=True)


def _check_corr(corr, dims: dict) -> None:
    check_tensor("corr.points", corr.points, ("B", "N", "K", 3), dims)
    check_tensor("corr.valid", corr.valid, ("B", "N", "K"), dims, floating=False)
    if corr.valid.dtype != torch.bool:
        raise ValueError(f"corr.valid: expected a bool tensor, got dtype {corr.valid.dtype}")


def unique_candidates(corr: Correspondences, tol: float = 1e-3) -> Correspondences:
    """The same candidates, with each valid one that lies within ``tol`` of an earlier valid
    candidate of the same point flagged invalid (Fast-SNARF's de-duplication).

    Seeds often converge to the same root; keeping one copy saves the networks and the implicit
    gradient that work, and stops a root found by many seeds from outweighing the others in a soft
    blend. tol > 0. corr may also be a :class:`~avatarlib.fast_snarf.search.FastCorrespondences`:
    the result has corr's type.
    """
    _check_corr(corr, {})
    check_number("tol", tol, 0, strict=True)
    K = corr.points.shape[2]
    d = (corr.points[..., :, None, :] - corr.points[..., None, :, :]).norm(dim=-1)  # (B, N, K, K)
    earlier = torch.ones(K, K, dtype=torch.bool, device=d.device).tril(-1)  # [k, j]: j < k
    duplicate = ((d < tol) & corr.valid[..., None, :] & earlier).any(-1)
    return corr._replace(valid=corr.valid & ~duplicate)


def roots_found(a: Correspondences, b: Correspondences, tol: float) -> tuple[float, torch.Tensor]:
    """The share of a's valid candidates with a valid candidate of b (same point) within tol,
    and the distances (V,) from each of a's V valid candidates to b's nearest (inf if none)."""
    d = (a.points[..., :, None, :] - b.points[..., None, :, :]).norm(dim=-1)  # (B, N, K, K')
    d = d.masked_fill(~b.valid[..., None, :], float("inf")).amin(-1)[a.valid]
    return (d < tol).double().mean().item(), d


def surface_points(
    weights_fn: WeightsFn,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    bones: torch.Tensor,
    count: int,
    seed: int = 0,
    noise: float = 0.0,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed points with known canonical origins: the searches' test problem.

    Args:
        weights_fn: the canonical skinning field that skins the samples forward.
        vertices, faces: (V, 3), (F, 3) the canonical body mesh.
        bones: (1, J, 4, 4) bone transforms relative to the canonical pose.
        count: N, samples of the mesh's surface (trimesh, drawn with ``seed``).
        noise: the standard deviation of a Gaussian move of the posed points, drawn with
            ``generator``; with noise some points leave the surface.

    Returns:
        canonical (N, 3) the samples, and posed (1, N, 3) them skinned forward and moved.
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices.cpu().numpy(), faces.cpu().numpy(), process=False)
    samples, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    canonical = torch.tensor(samples, dtype=bones.dtype, device=bones.device)
    rows = torch.zeros(count, dtype=torch.long, device=bones.device)
    with torch.no_grad():
        posed = skin_rows(canonical, weights_fn, bones, rows)[None]
        if noise:
            drawn = draw_device(generator, posed)
            noise = noise * torch.randn(posed.shape, generator=generator, device=drawn)
            posed = posed + noise.to(posed)
    return canonical, posed


def implicit_points(
    corr: Correspondences, posed: torch.Tensor, bones: torch.Tensor, weights_fn: WeightsFn
) -> torch.Tensor:
    """(B, N, K, 3) the candidates, the valid ones differentiable by the implicit function theorem.

    The value equals ``corr.points``; at valid candidates the gradient flows into the field's
    parameters (through ``weights_fn``), the bones and the posed points: dx_c = -J^{-1}
    (dg/dtheta) with g = skin(x_c) - x_d and J the exact Jacobian at the root (SNARF Eq. 12-13).
    Invalid candidates are returned as they are, without a gradient (they are not roots).
    """
    dims = {}
    _check_corr(corr, dims)
    check_tensor("posed", posed, ("B", "N", 3), dims)
    check_tensor("bones", bones, ("B", "J", 4, 4), dims)
    check_same("posed", posed, bones, "bones")
    B, N, K, _ = corr.points.shape
    flat = corr.points.detach().reshape(-1, 3)
    rows = corr.valid.reshape(-1).nonzero()[:, 0]
    x = flat[rows]
    batch = rows.div(N * K, rounding_mode="floor")
    J_inv = inverse3(skinning_jacobian(x, weights_fn, bones, batch))
    xd = skin_rows(x, weights_fn, bones, batch)
    target = posed[:, :, None].expand(-1, -1, K, -1).reshape(-1, 3)[rows]
    moved = implicit_step(x, xd, target, J_inv)
    return flat.index_put((rows,), moved).view(B, N, K, 3)


class SnarfSearch:
    """The SNARF search as a deformer: ``deformer(posed, bones, weights_fn) -> (corr, points)``.

    The de-duplicated candidates of posed points (B, N, 3) under bones (B, J, 4, 4) and the points
    (B, N, K, 3), carrying the implicit gradient when gradients are enabled. Avatars take a deformer
    (SNARF's, gDNA's); :class:`avatarlib.fast_snarf.search.FastSnarf` answers the same call.
    seed_bones, max_steps, cvg_thresh, dvg_thresh: :func:`correspondences`.
    """

    def __init__(
        self,
        seed_bones=SNARF_SEED_BONES,
        max_steps: int = 50,
        cvg_thresh: float = 1e-5,
        dvg_thresh: float = 1.0,
    ):
        self.seed_bones, self.max_steps = tuple(seed_bones), max_steps
        self.cvg_thresh, self.dvg_thresh = cvg_thresh, dvg_thresh

    def __call__(
        self,
        posed: torch.Tensor,
        bones: torch.Tensor,
        weights_fn: WeightsFn,
        seeds: torch.Tensor | None = None,
    ):
        corr = unique_candidates(
            correspondences(
                posed,
                bones,
                weights_fn,
                self.seed_bones,
                max_steps=self.max_steps,
                cvg_thresh=self.cvg_thresh,
                dvg_thresh=self.dvg_thresh,
                seeds=seeds,
            )
        )
        points = (
            implicit_points(corr, posed, bones, weights_fn)
            if torch.is_grad_enabled()
            else corr.points
        )
        return corr, points
