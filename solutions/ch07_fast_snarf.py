# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
#   course:
#     chapter: ch07
# ---

# %% [markdown]
# # Chapter 7: Fast-SNARF, voxel skinning
#
# Chapter 2's search evaluates the skinning MLP at every Broyden step of every candidate: for
# 10 000 posed points and 9 seeds about 570 000 network evaluations (57 per point, measured on
# this notebook's kind of problem). It is a large part of a training step in chapters 3 and 4,
# and was half of AG3D's generator step in chapter 6.
# Fast-SNARF (Chen et al. 2023) makes one step cost a table lookup and a few 3 x 3 products:
#
# 1. **voxel skinning weights**: the canonical weights on a 16 x 64 x 64 grid over the body's
#    box, thin along depth (the body is flat);
# 2. **precomputed skinning**: for the current pose, each node stores its blended transform
#    $\sum_j w_j A_j$. Blending is linear in $w$, so interpolating the transforms equals
#    blending the interpolated weights: the search solves the same equation as chapter 2;
# 3. **a fixed, small budget of steps for all candidates at once** (10), which the official code
#    runs as one CUDA thread per candidate. Ours is PyTorch: one step is one fused loop
#    (`torch.compile`) over the candidates that are still active.
#
# | exercise | function | points |
# |---|---|---|
# | 1 | `precompute_transforms`: the blended transform at every voxel | 2 |
# | 2 | `interpolate`: trilinear interpolation by hand | 2 |
# | 3 | `inverse_3x3`: 3 x 3 inverses by the adjugate | 2 |
# | 4 | `broyden_step`: one step on the precomputed transforms | 2 |
# | 5 | `drop_duplicates`: one copy of each root | 2 |
# | 6 | `fast_search_loss`: a training loss through your search, with implicit gradients (capstone) | 3 |
#
# **What the exercises may not call.** Using the reference in an exercise cell scores zero for
# that exercise:
#
# - modules: `avatarlib` and its `fast_snarf`, and any `linalg` module (`torch.linalg`,
#   `numpy.linalg`), importing them or anything reached through them;
# - functions and classes: the library's `inverse3`, `transform_grid`, `lookup`,
#   `unique_candidates` and `WeightGrid`, and PyTorch's `grid_sample`, however they are imported
#   or reached.
#
# The rest of `torch` and `numpy` is yours to use. Names you choose yourself are always fine: a
# helper of your own called `lookup`, or a variable `inverse3`, is your code, not the reference.
#
# `AVATAR_FAST=1` runs everything fast.
#
# **Objectives.** After this chapter you can:
# - explain why interpolating blended transforms on a grid solves chapter 2's equation exactly,
#   with the grid's weights as the skinning field;
# - write trilinear interpolation, 3 x 3 inverses and a Broyden step as element-wise code that
#   a compiler can fuse;
# - derive the implicit gradient of a root and attach it to roots found without gradients;
# - measure what the grid costs in accuracy and what it saves in time.
#
# **Prerequisites.** Chapter 1 (bones, linear blend skinning), chapter 2 (the search: seeds,
# Broyden's "good" update, validity, `unique_candidates`, the implicit gradient, SNARF Eq. 12-13)
# and chapter 6 (AG3D's deformer, for the closing experiment). The maths: trilinear
# interpolation, the inverse of a 3 x 3 matrix by its adjugate, the implicit function theorem.
#
# **Time** (an estimate): section 1, 10 min; section 2, 15 min; section 3, 20 min; section 4,
# 30 min; section 5, 15 min; sections 6 and 7, 20 min; section 8 (the capstone), 40 min;
# sections 9 and 10, 15 min; about 3 h in all, plus the notebook's own running time in
# student mode (printed at the end).

# %%
from course import setup_notebook, world_body

FAST = setup_notebook()  # CPU settings for a Jupyter kernel, before torch loads; AVATAR_FAST

import os
import statistics
import time
import timeit
from types import SimpleNamespace

import matplotlib.pyplot as plt
import numpy as np
import torch

from avatarlib.ag3d.training import AG3DRecipe, train_ag3d
from avatarlib.body.lbs import blend_transforms
from avatarlib.fast_snarf import search as fast_snarf
from avatarlib.fast_snarf.weight_grid import WeightGrid
from avatarlib.snarf.search import (
    SNARF_SEED_BONES,
    correspondences,
    roots_found,
    seed_points,
    surface_points,
    unique_candidates,
)
from avatarlib.snarf.skinning_field import SkinningField, fit_to_body
from course.checks.ch07 import check
from data_synth.poses import sample_poses
from data_synth.skeleton import DA_POSE, PARENTS
from pipeline import ag3d

START = time.time()  # the notebook's running time, printed at the end
OUT = "out/ch07"
os.makedirs(OUT, exist_ok=True)
POINTS = 1000 if FAST else 10000  # posed points in the measurements
torch.manual_seed(0)
body = world_body()  # the stick figure: the world's scans and pictures are made of it
betas = torch.zeros(1, 10)
canonical = body(betas, torch.tensor(DA_POSE[None], dtype=torch.float32))
canonical_vertices = canonical.vertices[0]  # (V, 3)


def median_time(fn, repeats=3):
    """The median seconds of ``repeats`` calls of fn()."""
    return statistics.median(timeit.repeat(fn, number=1, repeat=repeats))


def relative_bones(pose):
    """Bone transforms (B, 24, 4, 4) that move the canonical Da-pose body into ``pose``."""
    return body(betas.expand(len(pose), -1), pose).bones @ torch.linalg.inv(canonical.bones)


# chapter 2's skinning MLP (4 x 128, hierarchical softmax), fitted to the body's weights
field = SkinningField(parents=PARENTS)
fit_error = fit_to_body(field, canonical_vertices, body.faces, body.weights, 100 if FAST else 600)
mlp = lambda x, batch: field(x)  # (one field for the whole batch)

# the test problem: canonical surface samples skinned forward by the MLP, moved by N(0, 1 cm)
pose = torch.tensor(sample_poses(np.random.default_rng(3), 1, spread=0.5), dtype=torch.float32)
bones = relative_bones(pose)
_, posed = surface_points(
    mlp, canonical_vertices, body.faces, bones, POINTS, 3, 0.01, torch.Generator().manual_seed(0)
)
seeds = seed_points(posed, bones, SNARF_SEED_BONES)  # (1, N, 9, 3)
print(
    f"MLP fitted (mean L1 weight error {fit_error:.3f}); {POINTS} posed points x "
    f"{seeds.shape[2]} seeds; fast mode: {FAST}"
)

# %% [markdown]
# ## 1. The voxel grid
#
# The grid spans the canonical body's bounding box grown about its centre by Fast-SNARF's
# `global_scale` (its deformer's configuration), with 64 nodes along x and y and 16 along z:
# the Da-posed body is flat, about as wide as it is tall and a few times less deep (the cell
# prints its size and the box's margins). A node's weights come from the body model
# (inverse-distance over the 10 nearest vertices, as AG3D does) or from a skinning MLP
# evaluated at the node (Fast-SNARF's default when the weights are learned, re-evaluated at
# every training step).

# %% tags=["experiment"]
lo, hi = WeightGrid.box(canonical_vertices, scale=1.2)
grid_body = WeightGrid.from_body(canonical_vertices, body.weights)
tic = time.perf_counter()
with torch.no_grad():
    grid_mlp = WeightGrid.from_field(mlp, lo, hi)
fill = time.perf_counter() - tic
D, H, W = grid_mlp.grid.shape[2:]
spacing = ((hi - lo) / torch.tensor([W - 1, H - 1, D - 1])) * 100
extent = canonical_vertices.amax(0) - canonical_vertices.amin(0)
print(
    f"the body: {extent[0]:.2f} m wide, {extent[1]:.2f} m tall, {extent[2]:.2f} m deep; "
    f"the box: {(hi - lo)[0]:.2f} x {(hi - lo)[1]:.2f} x {(hi - lo)[2]:.2f} m, the body's "
    f"largest extent x {((hi - lo).max() / extent.max()):.2f}; margin beyond the body "
    f"(x, y, z): {', '.join(f'{v:.1f}' for v in (hi - canonical_vertices.amax(0)) * 100)} cm"
)
print(
    f"grid {D} x {H} x {W} = {D * H * W} nodes x 24 bones, "
    f"{grid_mlp.grid.numel() * 4 / 2**20:.1f} MB; node spacing (x, y, z) "
    f"{', '.join(f'{v:.1f}' for v in spacing)} cm; the MLP at every node: {1e3 * fill:.0f} ms"
)

# %% tags=["experiment"]
colours = plt.get_cmap("tab20")(np.arange(24) % 20)[:, :3]
fig, axes = plt.subplots(1, 2, figsize=(9, 4))
for ax, (name, grid) in zip(
    axes, (("body model (IDW, k = 10)", grid_body), ("the MLP at the nodes", grid_mlp))
):
    w = grid.grid[0, :, D // 2]  # (24, H, W) middle slice
    image = np.einsum("jhw,jc->hwc", w.numpy(), colours)
    ax.imshow(image, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]))
    near = canonical_vertices[(canonical_vertices[:, 2] - (lo[2] + hi[2]) / 2).abs() < 0.02]
    ax.scatter(near[:, 0], near[:, 1], s=0.3, c="k")
    ax.set_title(f"{name}: the middle depth slice", fontsize=9)
plt.savefig(f"{OUT}/grid.png", dpi=120, bbox_inches="tight")
plt.show()

# %% [markdown]
# Colours mix the bones by their weights; dots are body vertices near the slice. Both grids
# agree on the body. Far from it, the body model's weights follow the nearest vertices while
# the MLP extrapolates freely: those nodes matter only for points that are not on anyone.
#
# ## 2. Precomputed skinning
#
# For bones $A_j$ (B, J, 4, 4), the transform at node $v$ is $T(v) = \sum_j w_j(v)
# A_j[{:}3, {:}4]$, twelve numbers. One einsum over the grid per pose replaces a network
# evaluation per candidate and step.
#
# **Exercise 1.** Write `precompute_transforms(weights, bones)`: weights (J, D, H, W), bones
# (B, J, 4, 4) -> (B, D, H, W, 12), the top three rows of the blend, row after row.


# %%
# EXERCISE precompute
def precompute_transforms(weights, bones):
    """(B, D, H, W, 12) the blended transform at every node."""
    # BEGIN SOLUTION
    return torch.einsum("jzyx,bjrc->bzyxrc", weights, bones[:, :, :3, :]).flatten(-2)
    # END SOLUTION


# %%
check("precompute", precompute_transforms)

# %% [markdown]
# The library's `fast_snarf.transform_grid` does the same (and takes one grid per subject when
# the weights depend on a code, as in gDNA). Trilinear interpolation is linear in the node
# values, and so is the blend: interpolating the transforms gives exactly the blend of the
# interpolated weights, at any point.

# %% tags=["experiment"]
T = fast_snarf.transform_grid(grid_mlp, bones)
x = canonical_vertices[::5][None] + 0.02 * torch.randn(1, len(canonical_vertices[::5]), 3)
difference = (fast_snarf.lookup(T, x) - blend_transforms(grid_mlp(x[0]), bones)).abs().max()
print(
    f"interpolated transforms against blended interpolated weights: largest difference "
    f"{difference:.1e}"
)

# %% [markdown]
# ## 3. Trilinear interpolation, by hand
#
# A point's node index along each axis is $u = (x - lo) / (hi - lo) \cdot (n - 1)$; its cell's
# corner is $\lfloor u \rfloor$ (at most $n - 2$) and $f = u - \lfloor u \rfloor$. Each of the
# eight corners weighs the product of $f$ or $1 - f$ along the three axes. Outside the box, clamp
# $u$ to $[0, n - 1]$: the face's values (`grid_sample`'s `padding_mode="border"`).
#
# **Exercise 2.** Write `interpolate(values, x, lo, hi)`: node values (D, H, W, C) over the box
# lo, hi (3,), points (M, 3) in (x, y, z) order -> (M, C). x runs along W, z along D.


# %%
# EXERCISE interpolate
def interpolate(values, x, lo, hi):
    """(M, C) trilinear interpolation of node values (D, H, W, C) at points x (M, 3)."""
    # BEGIN SOLUTION
    D, H, W, _ = values.shape
    size = torch.tensor([W, H, D], dtype=x.dtype)
    u = torch.minimum(((x - lo) / (hi - lo) * (size - 1)).clamp(min=0), size - 1)
    i = torch.minimum(u.floor(), size - 2)
    f = u - i
    i = i.long()
    out = 0
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                weight = (
                    (f[:, 0] if dx else 1 - f[:, 0])
                    * (f[:, 1] if dy else 1 - f[:, 1])
                    * (f[:, 2] if dz else 1 - f[:, 2])
                )
                out = out + weight[:, None] * values[i[:, 2] + dz, i[:, 1] + dy, i[:, 0] + dx]
    return out
    # END SOLUTION


# %%
check("interpolate", interpolate)

# %% [markdown]
# Why by hand, when `F.grid_sample` exists? The eight gathers and the weights are plain
# element-wise code, which `torch.compile` can fuse with the Broyden update that follows into
# one loop, each candidate's numbers staying in registers. `grid_sample` is a separate kernel
# that writes its (M, 12) result to memory. The library's `fast_snarf.trilinear` is this
# function, for several grids at once.

# %% tags=["experiment"]
mine = interpolate(T.values[0], x[0], lo, hi).view(-1, 3, 4)
print(
    f"your interpolation against the library's lookup: largest difference "
    f"{(mine - fast_snarf.lookup(T, x)[0]).abs().max():.1e}"
)

# %% [markdown]
# ## 4. Broyden's method on the grid
#
# Chapter 2's search, with the network replaced by the lookup. Two pieces change:
#
# - **the first inverse Jacobian**: the inverse of the interpolated blended rotation
#   $T(x_0)[{:}3, {:}3]$ at the seed. The official CUDA kernel uses its *transpose*, exact only
#   for a rotation; a blend of rotations is not one (between two bones it shrinks), so we
#   invert it. A 3 x 3 inverse by its adjugate is 9 cofactors and a determinant, all
#   element-wise: cheap, and fusable.
# - **the step**, $\Delta x = -J^{-1} g$, then $g$ at the new point by one lookup, then
#   chapter 2's "good Broyden" update
#   $J^{-1} \leftarrow J^{-1} + (\Delta x - J^{-1} \Delta g)(\Delta x^\top J^{-1}) /
#   (\Delta x^\top J^{-1} \Delta g)$.
#
# **Exercise 3.** Write `inverse_3x3(A)`: (M, 3, 3) -> (M, 3, 3) by the adjugate, the
# identity where $|\det A| \le 10^{-12}$ or A is not finite.


# %%
# EXERCISE inverse
def inverse_3x3(A):
    """(M, 3, 3) inverses adj(A) / det(A); the identity where A is singular."""
    # BEGIN SOLUTION
    a, b, c, d, e, f, g, h, i = A.flatten(-2).unbind(-1)
    adjugate = torch.stack(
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
    det = a * adjugate[..., 0, 0] + b * adjugate[..., 1, 0] + c * adjugate[..., 2, 0]
    ok = (det.abs() > 1e-12) & torch.isfinite(det)
    eye = torch.eye(3, dtype=A.dtype).expand_as(A)
    return torch.where(
        ok[..., None, None], adjugate / torch.where(ok, det, 1)[..., None, None], eye
    )
    # END SOLUTION


# %%
check("inverse", inverse_3x3)

# %% [markdown]
# **Exercise 4.** Write `broyden_step(x, g, J_inv, target, transform_at)`: iterates x (M, 3),
# their residuals g (M, 3), inverse Jacobians J_inv (M, 3, 3), the posed points target (M, 3),
# and a function transform_at (M, 3) -> (M, 3, 4) (the lookup). Return x_new, g_new (the
# residual $T(x) [x; 1] - x_d$ at x_new) and the updated J_inv.
#
# <details><summary>Hint 1</summary>
#
# Every quantity is a batch of M small vectors or matrices: a matrix times a vector row by row
# is `(J_inv @ g[..., None])[..., 0]`, a row vector times a matrix `(dx[:, None, :] @ J_inv)[:, 0]`.
# </details>
#
# <details><summary>Hint 2</summary>
#
# Compute, in order: $\Delta x = -J^{-1} g$; x_new; the transform there and g_new; $\Delta g$ =
# g_new - g; the column $u = \Delta x - J^{-1} \Delta g$ (M, 3); the row $v = \Delta x^\top
# J^{-1}$ (M, 3); the number $\Delta x^\top J^{-1} \Delta g$ (M,). The update adds the outer
# product of u and v divided by that number.
# </details>


# %%
# EXERCISE broyden_step
def broyden_step(x, g, J_inv, target, transform_at):
    """One Broyden step: (x_new, g_new, J_inv_new)."""
    # BEGIN SOLUTION
    dx = -(J_inv @ g[..., None])[..., 0]
    x_new = x + dx
    T = transform_at(x_new)
    g_new = (T[..., :3] @ x_new[..., None])[..., 0] + T[..., 3] - target
    J_dg = (J_inv @ (g_new - g)[..., None])[..., 0]
    dx_J = (dx[:, None, :] @ J_inv)[:, 0]
    denom = (dx * J_dg).sum(-1)
    J_new = J_inv + (dx - J_dg)[..., None] * dx_J[:, None, :] / denom[:, None, None]
    return x_new, g_new, J_new
    # END SOLUTION


# %%
check("broyden_step", broyden_step)

# %% [markdown]
# Your two functions make a complete search: seeds, the first inverse Jacobian, ten steps,
# candidates frozen once converged. Against the library's on the same points:


# %% tags=["experiment"]
def my_search(posed, seeds, values, lo, hi, steps=10, cvg=1e-4, dvg=0.5):
    """(points (N, K, 3), valid (N, K)) from your functions, for posed points (N, 3) of one
    body, seeds (N, K, 3) and the transforms values (D, H, W, 12) over the box lo, hi.
    A candidate stops once |g| < cvg (converged) or |g| > dvg (diverged, and stays invalid)."""
    N, K = seeds.shape[:2]
    target = posed[:, None].expand(-1, K, -1).reshape(-1, 3)
    x = seeds.reshape(-1, 3)

    def transform_at(p):
        return interpolate(values, p, lo, hi).view(-1, 3, 4)

    T0 = transform_at(x)
    J_inv = inverse_3x3(T0[..., :3])
    g = (T0[..., :3] @ x[..., None])[..., 0] + T0[..., 3] - target
    for _ in range(steps):
        norm = g.norm(dim=-1)
        active = (norm >= cvg) & (norm <= dvg)
        if not active.any():
            break
        x_a, g_a, J_a = broyden_step(
            x[active], g[active], J_inv[active], target[active], transform_at
        )
        x, g, J_inv = (
            x.index_put((active,), x_a),
            g.index_put((active,), g_a),
            J_inv.index_put((active,), J_a),
        )
    inside = ((x >= lo) & (x <= hi)).all(-1)
    return x.view(N, K, 3), ((g.norm(dim=-1) < cvg) & inside).view(N, K)


with torch.no_grad():
    few = posed[:, :300]
    mine, mine_valid = my_search(few[0], seeds[0, :300], T.values[0], lo, hi)
    lib = fast_snarf.search(few, T, seeds[:, :300], polish=1e-4, compile=False)  # frozen at cvg
lib_points, lib_valid = lib.points[0], lib.valid[0]
both = mine_valid & lib_valid
print(
    f"valid candidates: yours {int(mine_valid.sum())}, the library's {int(lib_valid.sum())}; "
    f"where both are valid they differ by at most "
    f"{(mine - lib_points).norm(dim=-1)[both].max():.1e} m"
)

# %% [markdown]
# The library's `search` differs in three ways from yours:
#
# - each candidate's state is one row of 24 numbers (iterate, residual, inverse Jacobian, posed
#   point, best iterate, best and current residual, steps), and one step is one compiled
#   function of those rows (`fast_snarf.advance`);
# - finished candidates stay in place until a quarter of the active set has finished; then the
#   set is compacted in one gather (see the design notes at the end);
# - a converged candidate keeps stepping until its residual is under 1e-6 (`polish`),
#   section 7 shows why.
#
# How many candidates are still active after each step, and what stopped the others:

# %% tags=["experiment"]
with torch.no_grad():
    corr = fast_snarf.search(posed, T, seeds)
counts = [(corr.steps >= s).sum().item() for s in range(11)]
box_rejects = ((corr.residual < 1e-4) & ~corr.valid).sum().item()
print("candidates still stepping after each step:", counts)
print(
    f"valid {corr.valid.float().mean():.1%}; converged outside the box (rejected) "
    f"{box_rejects}; diverged (|g| > 0.5) or not converged "
    f"{(corr.residual >= 1e-4).float().mean():.1%}"
)

# %% [markdown]
# More than half of the candidates are done within five steps, the seeds of the bones that own
# the point first. The rest are seeds of other bones, which wander off and diverge, or find a
# second root (an arm touching the body).
#
# ## 5. One copy of each root
#
# Nine seeds of one point often converge to the same root. Fast-SNARF keeps one copy: a valid
# candidate within $10^{-4}$ of another valid one is dropped. Fewer candidates means less work
# for the networks evaluated at them, and no root counted many times in a soft blend.
#
# **Exercise 5.** Write `drop_duplicates(points, valid, tol)`: candidates (B, N, K, 3) and their
# validity (B, N, K) -> the validity with every valid candidate within tol of an *earlier*
# candidate of the same point that is valid **on input** switched off.
#
# "Valid on input" settles a chain: candidates A, B, C (in that order) with B within tol of A,
# C within tol of B, but C farther than tol from A. B goes, a copy of A; C goes too, a copy of
# B, although B itself was dropped. Every comparison uses the input's validity, so the answer
# is one comparison of all pairs, with no order of removals to follow (the library's
# `unique_candidates` does the same). At tol $10^{-4}$ such a chain is one root found three
# times, never two roots.


# %%
# EXERCISE duplicates
def drop_duplicates(points, valid, tol):
    """(B, N, K) bool: valid, without later copies of a root."""
    # BEGIN SOLUTION
    K = points.shape[2]
    d = (points[..., :, None, :] - points[..., None, :, :]).norm(dim=-1)  # (B, N, K, K)
    earlier = torch.ones(K, K, dtype=torch.bool).tril(-1)  # [k, j]: j < k
    copy_of_earlier = ((d < tol) & valid[..., None, :] & earlier).any(-1)
    return valid & ~copy_of_earlier
    # END SOLUTION


# %%
check("duplicates", drop_duplicates)

# %% tags=["experiment"]
distinct = drop_duplicates(corr.points, corr.valid, 1e-4)
per_point = np.bincount(distinct.sum(-1).flatten().numpy(), minlength=4)
print(
    f"{corr.valid.sum(-1).float().mean():.2f} valid candidates per point, "
    f"{distinct.sum(-1).float().mean():.2f} distinct roots; points with 0, 1, 2, 3 roots: "
    f"{per_point[:4].tolist()}"
)

# %% [markdown]
# ## 6. Where its answers differ from chapter 2's, and why
#
# **The same field.** Give chapter 2's search the grid's interpolated weights as its skinning
# field: both now solve the same equation, and every difference comes from the search.
# Chapter 2 takes up to 50 steps, stops at $|g| < 10^{-5}$ and diverges at 1; the fast search
# takes 10, accepts $10^{-4}$, diverges at 0.5, and rejects roots outside the box (where the
# grid's values are only its faces'). Compare the distinct roots of each point, inside the box:


# %% tags=["experiment"]
with torch.no_grad():
    ref = correspondences(posed, bones, grid_mlp)
    inside = ((ref.points >= lo) & (ref.points <= hi)).all(-1)
    ref_roots = unique_candidates(ref._replace(valid=ref.valid & inside), 1e-4)
    rows = []
    for name, polish in (
        ("polished to 1e-6 (the library)", 1e-6),
        ("frozen at 1e-4 (the official kernel)", 1e-4),
    ):
        fast = fast_snarf.search(posed, T, seeds, polish=polish)
        fast_roots = unique_candidates(fast.correspondences, 1e-4)
        rows.append(
            (
                name,
                int(fast_roots.valid.sum()),
                roots_found(fast_roots, ref_roots, 1e-4)[0],
                roots_found(ref_roots, fast_roots, 1e-4)[0],
            )
        )
print(
    f"chapter 2 on the grid's weights: {int(ref_roots.valid.sum())} distinct roots in the box "
    f"({int((ref.valid & ~inside).any(-1).sum())} points also had roots outside it)"
)
print(f"{'fast search':>38} | roots | found by chapter 2 | finds chapter 2's (within 1e-4)")
for name, n, a, b in rows:
    print(f"{name:>38} | {n:5d} | {a:17.2%} | {b:.2%}")
assert rows[0][2] > rows[1][2] and rows[0][3] >= rows[1][3], "polishing should agree better"

# %% [markdown]
# Frozen at $|g| < 10^{-4}$, a root is only known to about $10^{-4}$: two seeds of one root can
# stop $2 \cdot 10^{-4}$ apart, too far to be merged, and too far from chapter 2's sharper root.
# One or two more Broyden steps take the residual from $10^{-4}$ to below $10^{-6}$ (the method
# converges superlinearly), and in our compacted loop those steps cost only the few candidates
# that take them. Polished, the two searches agree on nearly all of their roots, both ways
# (the cell asserts that polishing helps).
#
# **The grid's price.** Against chapter 2 *with the MLP*, the grid adds its own error: it
# replaces the MLP by its trilinear interpolation. How far do the roots move, by resolution?

# %% tags=["experiment"]
with torch.no_grad():
    truth = unique_candidates(correspondences(posed, bones, mlp), 1e-4)
    in_box = ((truth.points >= lo) & (truth.points <= hi)).all(-1)
    outside_box = int((truth.valid & ~in_box).sum())
    truth_in_box = truth._replace(valid=truth.valid & in_box)
    price = []
    for resolution in ((8, 32, 32), (16, 64, 64), (32, 128, 128)):
        g_res = WeightGrid.from_field(mlp, lo, hi, resolution)
        fast = fast_snarf.search(posed, fast_snarf.transform_grid(g_res, bones), seeds)
        r = unique_candidates(fast.correspondences, 1e-4)
        share, d = roots_found(r, truth, 1e-3)
        d = d.clamp_max(1.0) * 1e3  # mm; 1 m where the MLP has no root at all
        price.append(
            (
                resolution,
                share,
                (d < 10).double().mean().item(),
                d.median().item(),
                d.quantile(0.99).item(),
                roots_found(truth_in_box, r, 1e-3)[0],
                d.numpy(),
            )
        )
print(
    f"{'grid':>12} | roots within 1 mm of the MLP's | within 1 cm | median mm | 99% within mm"
    " | the MLP's roots found"
)
for res, share, near, med, p99, found, _ in price:
    print(
        f"{'x'.join(map(str, res)):>12} | {share:30.1%} | {near:11.1%} | {med:9.2f} | "
        f"{p99:13.2f} | {found:.1%}"
    )
print(
    f"(the MLP search also found {outside_box} roots outside the box, where the MLP "
    "extrapolates; the grid search rejects them)"
)
fig, ax = plt.subplots(figsize=(5, 3))
for res, *_, d in price:
    ax.hist(np.log10(np.maximum(d, 1e-4)), bins=40, histtype="step", label="x".join(map(str, res)))
ax.set_xlabel("log10 distance to the MLP's root (mm)")
ax.set_ylabel("roots")
ax.legend(fontsize=8)
plt.savefig(f"{OUT}/grid_price.png", dpi=120, bbox_inches="tight")
plt.show()

# %% [markdown]
# The median error shrinks about fourfold per doubling of the resolution, as trilinear
# interpolation's (second order) should. At 16 x 64 x 64 (node spacing 2-3 cm) most roots move
# by a fraction of a millimetre, a few by millimetres, where the weights change fastest, in the
# joints. Beyond 1 cm a root is not displaced but different: a far seed that converged on one
# field and not on the other. For a learned field that is a real limit of the
# representation; for AG3D, whose weights come from the body model, the grid *is* the field.
#
# ## 7. Implicit gradients for free
#
# Training needs $\partial x_c / \partial \theta$, chapter 2's implicit gradient
# $-J^{-1} \partial g / \partial \theta$. Chapter 2 recomputed the Jacobian at every root with
# three backward passes and inverted it. Fast-SNARF reuses **Broyden's own final inverse
# Jacobian**: after the last steps it is a good estimate, and it is free. The library offers both
# (`jacobian="broyden"` or `"exact"`). The exact one passes `gradcheck` against finite
# differences of re-running the whole search (float64, gradient with respect to the bones):

# %% tags=["experiment"]
bones64 = bones.double().requires_grad_(True)
grid64 = WeightGrid(grid_mlp.grid.double(), lo.double(), hi.double())
with torch.no_grad():
    T64 = fast_snarf.transform_grid(grid64, bones64)
    xc5 = canonical_vertices[::997][:5].double()[None]  # five canonical points
    L5 = fast_snarf.lookup(T64, xc5)
    xd5 = (L5[..., :3] @ xc5[..., None])[..., 0] + L5[..., 3]


def roots_of(b):
    T_b = fast_snarf.transform_grid(grid64, b)
    c = fast_snarf.search(
        xd5, T_b, xc5[:, :, None] + 0.01, steps=30, cvg_thresh=1e-10, polish=1e-13, compile=False
    )
    return fast_snarf.implicit_points(c, xd5, T_b, "exact")


passed = torch.autograd.gradcheck(roots_of, (bones64,), eps=1e-6, atol=1e-6)
print(f"gradcheck of the exact implicit gradient with respect to the bones: {passed}")

# %% [markdown]
# And Broyden's inverse Jacobian against the exact one, on the test problem:

# %% tags=["experiment"]
few = posed[:, :500].double()
with torch.no_grad():
    c64 = fast_snarf.search(
        few, fast_snarf.transform_grid(grid64, bones64), seeds[:, :500].double(), compile=False
    )
direction = torch.randn(
    c64.points.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
)
grads, seconds = {}, {}
for jacobian in ("exact", "broyden"):
    tic = time.perf_counter()
    T_b = fast_snarf.transform_grid(grid64, bones64)
    x_c = fast_snarf.implicit_points(c64, few, T_b, jacobian)
    (grads[jacobian],) = torch.autograd.grad((x_c * direction).sum(), bones64)
    seconds[jacobian] = time.perf_counter() - tic
error = (grads["broyden"] - grads["exact"]).norm() / grads["exact"].norm()
print(
    f"relative error of the Broyden-Jacobian gradient: {error:.1e}; time exact "
    f"{1e3 * seconds['exact']:.0f} ms, Broyden {1e3 * seconds['broyden']:.0f} ms"
)

# %% [markdown]
# The error is far from rounding (printed above; `python -m benchmarks --only fast_snarf`
# measures it on the benchmark's field). Broyden's estimate is built from the steps the search took,
# so it is accurate along them and rougher across; the exact one costs three backward passes and
# an inverse per root. For a gradient that only has to point downhill Fast-SNARF takes the free
# one; `jacobian="exact"` is there when the gradient itself is what you study.
#
# ## 8. Capstone: a training loss through your search
#
# In training, the roots come from a search that runs without gradients (ten steps of Broyden,
# branches, compaction: nothing autograd should record), and the loss needs their gradient
# with respect to everything that shapes the field: the bones, the weight grid, the networks
# behind them. The implicit function theorem gives it from the root alone. At a root
# $g(x^*; \theta) = T_\theta(x^*) [x^*; 1] - x_d = 0$, so
# $\partial x^* / \partial \theta = -J^{-1} \partial g / \partial \theta$ with
# $J = \partial g / \partial x$ at $x^*$ (SNARF Eq. 12-13). One line builds a tensor with
# that value and that gradient:
#
# $$x_c = x^* - J^{-1} \big(g(x^*; \theta) - \mathrm{sg}[g(x^*; \theta)]\big),$$
#
# with $\mathrm{sg}$ the stop-gradient (`.detach()`) and $J^{-1}$ held constant: the bracket
# is zero in value and carries $\partial g / \partial \theta$ backwards.
#
# **Exercise 6 (capstone).** Write `fast_search_loss(posed, bones, weights, lo, hi, seeds,
# loss_fn, pieces)`: posed points (N, 3) of one body, bones (1, J, 4, 4), the grid's weights
# (J, D, H, W) over the box lo, hi (3,), seeds (N, K, 3), and `loss_fn(x_c, valid)`, a
# function of the candidates (N, K, 3) and their validity (N, K) returning a number. Return
# the loss, differentiable with respect to the bones and the weights. Assemble it from
# `pieces`, a namespace holding `precompute_transforms`, `interpolate`, `inverse_3x3`,
# `drop_duplicates` (your exercises 1, 2, 3 and 5) and `search`, with `my_search`'s signature
# `search(posed, seeds, values, lo, hi) -> (points (N, K, 3), valid (N, K))`:
#
# 1. the transforms of every node, with gradients;
# 2. the roots, without gradients: the search on the transforms, then one copy of each root
#    (tol $10^{-4}$);
# 3. the exact Jacobian $J$ at each root, the transforms held fixed (section 7's
#    `jacobian="exact"`), and its inverse;
# 4. $x_c$ as above, and `loss_fn(x_c, valid)`.
#
# The check gives your function its own pieces (the library's, so a slip in exercises 1-5
# costs nothing here) on a tiny float64 problem, and compares the loss and its gradients with
# respect to the bones and the weights with the library's pipeline (`search`,
# `unique_candidates`, `implicit_points(..., "exact")`).
#
# <details><summary>Hint 1</summary>
#
# Three kinds of tensors: the transforms T, with gradients; the roots x* and their validity,
# found inside `torch.no_grad()` from `T.detach()`; and $J^{-1}$, which must be a constant.
# Only the bracket $g(x^*) - \mathrm{sg}[g(x^*)]$ connects the roots to T. `pieces.search`
# returns (N, K, ...) and `pieces.drop_duplicates` wants a batch dimension: `x[None]`.
# </details>
#
# <details><summary>Hint 2</summary>
#
# Write a helper `residual(p, values)` that reads the transforms at points p (M, 3) with
# `pieces.interpolate(values, p, lo, hi).view(-1, 3, 4)` and returns $T(p)[p; 1] - x_d$ (the
# posed point of each candidate repeated K times). For J, take a copy of the roots that
# requires grad, evaluate `residual(copy, T.detach())` inside `torch.enable_grad()`, and call
# `torch.autograd.grad` once per row r of g (the sum of g[:, r]): each call gives row r of J
# for every root at once.
# </details>
#
# <details><summary>Hint 3</summary>
#
# The bracket is `residual(x, T)` minus its `.detach()`, with x the detached roots and T the
# transforms with gradients; multiply it by `pieces.inverse_3x3(J)` row by row, subtract from x
# and reshape to (N, K, 3) before `loss_fn`. Invalid candidates may keep any gradient:
# `loss_fn` ignores them.
# </details>


# %%
# EXERCISE fast_search_loss
def fast_search_loss(posed, bones, weights, lo, hi, seeds, loss_fn, pieces):
    """loss_fn at the canonical roots of posed (N, 3), differentiable in bones and weights."""
    # BEGIN SOLUTION
    N, K, _ = seeds.shape
    T = pieces.precompute_transforms(weights, bones)[0]  # (D, H, W, 12), with gradients
    with torch.no_grad():
        x, valid = pieces.search(posed, seeds, T.detach(), lo, hi)  # (N, K, 3), (N, K)
        valid = pieces.drop_duplicates(x[None], valid[None], 1e-4)[0]
    x = x.reshape(-1, 3)
    target = posed[:, None].expand(-1, K, -1).reshape(-1, 3)

    def residual(p, values):
        A = pieces.interpolate(values, p, lo, hi).view(-1, 3, 4)
        return (A[..., :3] @ p[..., None])[..., 0] + A[..., 3] - target

    with torch.enable_grad():  # J = dg/dx at the roots, the transforms held fixed
        p = x.clone().requires_grad_(True)
        g = residual(p, T.detach())
        rows = [torch.autograd.grad(g[:, r].sum(), p, retain_graph=r < 2)[0] for r in range(3)]
    J_inv = pieces.inverse_3x3(torch.stack(rows, 1))
    g = residual(x, T)  # about zero in value; its gradient is dg/dtheta
    x_c = x - (J_inv @ (g - g.detach())[..., None])[..., 0]
    return loss_fn(x_c.view(N, K, 3), valid)
    # END SOLUTION


# %%
check("fast_search_loss", fast_search_loss)

# %% [markdown]
# **Your capstone in a training loop.** A small inverse problem: posed points on the body
# (noise-free this time) and the canonical points they came from are known; the pose is not.
# Start from the true pose disturbed by $\mathcal{N}(0, 0.15^2)$ rad on every joint but the
# root, and let Adam move the pose so that each point's nearest valid root lands on its
# canonical origin (squared distance, capped at 5 cm so that a wrong root does not dominate).
# The gradient reaches the pose through your implicit step, the bones and the body model; the
# search itself records nothing. Once with your pieces and your `fast_search_loss`, once with
# the library's deformer (`FastSnarf`, frozen at $10^{-4}$ like your search, exact Jacobian):

# %% tags=["experiment"]
my_pieces = SimpleNamespace(
    precompute_transforms=precompute_transforms,
    interpolate=interpolate,
    inverse_3x3=inverse_3x3,
    search=my_search,
    drop_duplicates=drop_duplicates,
)
library_deformer = fast_snarf.FastSnarf(polish=1e-4, jacobian="exact")
with torch.no_grad():
    origins, targets = surface_points(mlp, canonical_vertices, body.faces, bones, POINTS // 5, 5)
    true_vertices = body(betas, pose).vertices[0]


def fit_loss(x_c, valid):
    """Mean over the points with a root of the squared distance (capped at 5 cm) from the
    nearest valid candidate to the point's canonical origin."""
    d = ((x_c - origins[:, None]) ** 2).sum(-1)
    d = torch.where(valid, d, torch.inf).amin(-1)
    return d[torch.isfinite(d)].clamp(max=0.05**2).mean()


def fit_pose(loss_of, steps):
    """Adam on the pose from the disturbed start: (rms distance in cm, mean vertex error in
    cm) after each step."""
    start = pose + 0.15 * torch.randn(pose.shape, generator=torch.Generator().manual_seed(1))
    start[:, 0] = pose[:, 0]
    guess = start.requires_grad_(True)
    optimiser = torch.optim.Adam([guess], lr=0.05)
    history = []
    for _ in range(steps):
        b = relative_bones(guess)
        seeds_now = seed_points(targets, b.detach(), SNARF_SEED_BONES)  # (1, N, 9, 3)
        loss = loss_of(b, seeds_now)
        optimiser.zero_grad()
        loss.backward()
        with torch.no_grad():
            vertex_error = (body(betas, guess).vertices[0] - true_vertices).norm(dim=-1).mean()
        history.append((100 * loss.item() ** 0.5, 100 * vertex_error.item()))
        optimiser.step()
    return np.array(history)


def mine_loss(b, seeds_now):
    return fast_search_loss(
        targets[0], b, grid_mlp.grid[0], lo, hi, seeds_now[0], fit_loss, my_pieces
    )


def library_loss(b, seeds_now):
    corr, points = library_deformer(targets, b, grid_mlp, seeds_now)
    return fit_loss(points[0], corr.valid[0])


b0 = relative_bones(pose.clone()).requires_grad_(True)  # one gradient, at the true pose
seeds0 = seed_points(targets, b0.detach(), SNARF_SEED_BONES)
(g_mine,) = torch.autograd.grad(mine_loss(b0, seeds0), b0)
(g_lib,) = torch.autograd.grad(library_loss(b0, seeds0), b0)
print(
    f"the gradient with respect to the bones, yours against the library's: relative "
    f"difference {(g_mine - g_lib).norm() / g_lib.norm():.1e}"
)
steps = 5 if FAST else 60
fits = {}
for name, loss_of in (("yours", mine_loss), ("the library's", library_loss)):
    tic = time.perf_counter()
    fits[name] = fit_pose(loss_of, steps)
    print(
        f"{name:>13}: rms distance {fits[name][0, 0]:.2f} -> {fits[name][-1, 0]:.2f} cm, "
        f"mean vertex error {fits[name][0, 1]:.2f} -> {fits[name][-1, 1]:.2f} cm, "
        f"{(time.perf_counter() - tic) / steps:.2f} s a step"
    )
if not FAST:
    for name, h in fits.items():
        assert h[-1, 0] < 0.5 * h[0, 0] and h[-1, 1] < h[0, 1], f"{name}: the fit did not converge"
fig, axes = plt.subplots(1, 2, figsize=(9, 3))
for (name, h), style in zip(fits.items(), ("-", "--")):
    for ax, column in zip(axes, h.T):
        ax.plot(column, style, label=name, lw=1.5 if style == "-" else 2.5)
axes[0].set_ylabel("rms distance to the origins (cm)")
axes[1].set_ylabel("mean vertex error of the pose (cm)")
for ax in axes:
    ax.set_xlabel("Adam step")
    ax.legend(fontsize=8)
plt.savefig(f"{OUT}/pose_fit.png", dpi=120, bbox_inches="tight")
plt.show()

# %% [markdown]
# The two curves lie on each other: the same roots (to the search's $10^{-4}$), the same
# implicit gradient (their difference is printed above). The pose is found from surface points
# alone, and the body's vertices follow it (the right panel; in student mode the cell asserts
# that both errors fall). A loss through the correspondences constrains only what the points
# observe: a twist about a limb's own axis moves its surface points little, and a joint with
# few points is barely seen. In chapter 3's training the same step feeds an occupancy loss, and the gradient reaches the
# skinning weights as well: through `weights` here, which the check tests too.
#
# ## 9. Speed
#
# Same posed points, same nine seeds, same process, each timed three times (the median).
# "Chapter 2, grid weights" is chapter 2's search with the grid as its field: the network is
# gone but the search is not compiled. Then the library's three implementations of this
# chapter's search, one arithmetic:
#
# - **plain PyTorch**: your step, as the library writes it (`fast_snarf.advance`), one tensor
#   operation after another over all active candidates;
# - **compiled steps**: the same step fused by `torch.compile` into one loop over the
#   candidates, with Python between steps to drop the finished ones (the first compiled call,
#   earlier in this notebook, paid for the compilation, once per process);
# - **fused kernel**: the whole search of each candidate in one C++ loop
#   (`avatarlib/csrc/fast_snarf_search.cpp`, compiled at `make install`), its 24 numbers in
#   registers from the seed to the last step, the candidates shared among the threads. This
#   is how the official Fast-SNARF runs on a GPU: one CUDA thread per candidate. Its inner
#   loop reads as your step does:
#
#   ```c++
#   for (; taken < steps; ++taken) {
#     if (best < polish || !(norm <= dvg)) break;         // converged or diverged
#     dx = -J g;  x += dx;                                  // the Broyden step
#     trilinear(grid, x, t);  g_new = T(x) [x; 1] - x_d;    // one lookup, Eq. 5
#     J += (dx - J dg) (dx^T J) / (dx^T J dg);              // "good" Broyden
#     ...                                                   // keep the best iterate
#   }
#   ```
#
# `python -m benchmarks --only fast_snarf` gives the same table at 10 000 points, with the
# nanoseconds per candidate-step.


# %% tags=["experiment"]
runs = {
    "chapter 2, MLP": lambda: correspondences(posed, bones, mlp),
    "chapter 2, grid weights": lambda: correspondences(posed, bones, grid_mlp),
    "fast, plain PyTorch": lambda: fast_snarf.search(
        posed, fast_snarf.transform_grid(grid_mlp, bones), seeds, compile=False
    ),
    "fast, compiled steps": lambda: fast_snarf.search(
        posed, fast_snarf.transform_grid(grid_mlp, bones), seeds, kernel=False
    ),
    "fast, fused kernel": lambda: fast_snarf.search(
        posed, fast_snarf.transform_grid(grid_mlp, bones), seeds
    ),
}
with torch.no_grad():
    speed = {name: median_time(run) for name, run in runs.items()}
base = speed["chapter 2, MLP"]
for name, t in speed.items():
    print(f"{name:>24}: {1e3 * t:7.1f} ms  ({base / t:5.1f} x)")
print(f"{'filling the grid (MLP)':>24}: {1e3 * fill:7.1f} ms, once per training step")
if not FAST:
    order = ["fast, fused kernel", "fast, compiled steps", "fast, plain PyTorch"]
    assert [speed[n] for n in order] == sorted(speed[n] for n in order), "the order changed"
    assert speed["fast, plain PyTorch"] < base, "the plain search is slower than chapter 2's"
    assert base / speed["fast, compiled steps"] > 10, "the compiled steps are not 10 x faster"
fig, ax = plt.subplots(figsize=(6, 3))
names = list(speed)
bars = ax.barh(names, [1e3 * speed[n] for n in names], color=["C7", "C7", "C0", "C2", "C3"])
for bar, name in zip(bars, names):
    ax.text(
        bar.get_width() * 1.05,
        bar.get_y() + bar.get_height() / 2,
        f"{base / speed[name]:.1f} x",
        va="center",
        fontsize=8,
    )
ax.set_xscale("log")
ax.set_xlim(right=3e3 * base)
ax.invert_yaxis()
ax.set_xlabel(f"ms for {POINTS} points x {seeds.shape[2]} seeds (log scale)")
ax.set_title("one correspondence search, speed-up over chapter 2 with the MLP", fontsize=9)
plt.savefig(f"{OUT}/speed.png", dpi=120, bbox_inches="tight")
plt.show()

# %% [markdown]
# Fast-SNARF reports a speed-up of 150 times over SNARF (its abstract, Chen et al. 2023), with
# CUDA kernels on a GPU. On two CPU cores the compiled PyTorch steps are more than ten times
# faster than chapter 2's with the MLP and the plain ones several times; the fused kernel is
# faster again (the table and the bars; in student mode the cell asserts the order and the
# tenfold). The compiled steps spend their time on the step itself (eight gathers of 12
# numbers and the 3 x 3 algebra) and on the bookkeeping between steps and the first lookup;
# the kernel has no bookkeeping, and each candidate's numbers never leave the core. Where the MLP is re-evaluated at the
# 65 536 nodes every training step (a learned field, chapter 3), that costs the fill time
# printed above, and its backward more: there the saving of the search is mostly spent again
# (`python -m benchmarks --only fast_snarf` times chapter 3's avatar step with both). With the
# body model's weights, as in AG3D, the grid is built once.
#
# ## 10. Closing experiment: chapter 6 with Fast-SNARF
#
# AG3D's deformer (`BodyDeformer`) already keeps its weights on this grid; `search="fast"`
# swaps chapter 2's search for this chapter's, same seeds. First, one generator step of the
# shipped model with each:

# %% tags=["experiment"]
from avatarlib.ag3d.discriminator import discriminator_inputs  # noqa: E402
from avatarlib.ag3d.triplane import eikonal_loss  # noqa: E402

model, _ = ag3d.load("normal")
_, disc = ag3d.build()
data = ag3d.image_data(4 if FAST else 16)
snarf_deformer = model.deformer
fast_deformer = snarf_deformer.with_search("fast")  # the same grid and seeds
z = torch.randn(4, 64, generator=torch.Generator().manual_seed(0))


def render(deformer):
    model.deformer = deformer
    return model.render(
        *model.generator(z),
        data.bones[:4],
        data.cameras[:4],
        generator=torch.Generator().manual_seed(1),
    )


def generator_step(deformer):
    out = render(deformer)
    logits = disc(
        discriminator_inputs(out.rgb, out.raw, out.normals, data.faces[:4]), data.condition[:4]
    )
    (torch.nn.functional.softplus(-logits).mean() + 0.1 * eikonal_loss(out.gradients)).backward()
    model.zero_grad()


model.requires_grad_(True)
step_time = {
    name: median_time(lambda: generator_step(d))
    for name, d in (("chapter 2", snarf_deformer), ("Fast-SNARF", fast_deformer))
}
with torch.no_grad():
    a, b = (render(d).rgb for d in (snarf_deformer, fast_deformer))
model.deformer = snarf_deformer
model.requires_grad_(False)
print(
    f"one generator step (4 images): chapter 2's search {step_time['chapter 2']:.2f} s, "
    f"Fast-SNARF {step_time['Fast-SNARF']:.2f} s; the images differ by at most "
    f"{(a - b).abs().max():.3f} (mean {(a - b).abs().mean():.1e})"
)

# %% [markdown]
# Then chapter 6's model trained again from scratch, the same seed and data, once with each
# search (a short run here; `python -m pipeline ag3d --variant fast` trains the full recipe):

# %% tags=["experiment"]
runs = {}
for name, search in (("chapter 2", "snarf"), ("Fast-SNARF", "fast")):
    run_model, run_disc = ag3d.build(search=search)
    tic = time.perf_counter()
    _, h = train_ag3d(run_model, run_disc, data, AG3DRecipe(steps=2 if FAST else 40, batch=4))
    runs[name] = (h, time.perf_counter() - tic)
fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3), width_ratios=(3, 2))
for name, (h, seconds) in runs.items():
    ax.plot(h["loss_d"], label=f"D, {name}")
    ax.plot(h["loss_g"], "--", label=f"G, {name}")
    print(
        f"{name}: {len(h['loss_g'])} steps in {seconds:.0f} s, {np.mean(h['seconds']):.2f} s a step"
    )
ax.set_xlabel("step")
ax.legend(fontsize=7)
labels = ["generator step,\nshipped model", "training step,\nfrom scratch"]
for i, name in enumerate(("chapter 2", "Fast-SNARF")):
    values = [step_time[name], np.mean(runs[name][0]["seconds"])]
    bx.bar(np.arange(2) + 0.38 * i, values, 0.38, label=f"{name}'s search")
bx.set_xticks(np.arange(2) + 0.19, labels, fontsize=8)
bx.set_ylabel("seconds")
bx.legend(fontsize=7)
plt.savefig(f"{OUT}/ag3d_runs.png", dpi=120, bbox_inches="tight")
plt.show()

# %% [markdown]
# The curves lie on each other for the first steps and then part: the roots agree to $10^{-4}$,
# and a GAN amplifies small differences. What the search changes is the time a step, printed
# above for each run. Besides the search, the generator step spends its time on the posed-space
# seeds (nearest posed vertices, a 4 x 4 inverse per seed) and the renderer.
#
# The full recipe with Fast-SNARF's search is `python -m pipeline ag3d --variant fast` (it writes
# `checkpoints/ag3d_fast.pt`, which the course does not ship: chapter 6's recipe takes hours of
# CPU a model); `python -m pipeline ag3d-measure` then measures it beside the shipped models.

# %% [markdown]
# ## Paper vs this course
#
# | | Fast-SNARF | this chapter |
# |---|---|---|
# | grid | 16 x 64 x 64 over SMPL's box grown by `global_scale` | the same over the stick figure's |
# | weights | an MLP at every node each step, or SMPL's nearest vertex, or a voxel parameter | the MLP at every node, or the body model (IDW, k = 10), or a voxel parameter (`LearnedWeightGrid`) |
# | first inverse Jacobian | transpose of the blended rotation | its inverse (adjugate) |
# | steps | 10, one CUDA thread per candidate | at most 10, a compiled PyTorch step over the active candidates |
# | stopping | converged at 1e-4, frozen | valid at 1e-4, polished to 1e-6 |
# | validity | converged, not diverged (0.5), inside the box | the same |
# | duplicates | a later copy within 1e-4 removes the earlier | the earlier kept, later copies removed |
# | gradient | Broyden's final inverse Jacobian | the same, or the exact inverse |
# | speed | 150 times SNARF's (abstract, Chen et al. 2023; GPU, CUDA) | more than ten times chapter 2's compiled, several times plain (2 CPU cores; section 9) |
# | training | the deformer inside every training step | a pose fitted through your search (section 8) and chapter 6's model retrained (section 10) |
#
# ## Recap
# - Blending is linear in the weights, so interpolating precomputed blended transforms on a
#   grid solves chapter 2's equation exactly, with the grid's weights as the skinning field.
# - With the network gone, a Broyden step is a lookup and a few 3 x 3 products: element-wise
#   code that a compiler fuses into one loop over the candidates.
# - The first inverse Jacobian is the inverse of the blended rotation, not its transpose; a
#   converged candidate is worth one or two more steps (polish) before duplicates are merged.
# - The roots need no gradient from the search: $x_c = x^* - J^{-1}(g - \mathrm{sg}[g])$
#   re-attaches them, with Broyden's final $J^{-1}$ for free or the exact one.
# - The grid has a price, measured against the MLP (sub-millimetre at 16 x 64 x 64 for most
#   roots, more in the joints); for weights from the body model the grid is the field.
#
# ## Questions (ungraded)
# 1. Your capstone inverts the exact Jacobian; Fast-SNARF reuses Broyden's estimate. When would
#    a training loop notice the difference, and how would you measure it?
# 2. The grid is thin along depth. What would go wrong with a grid thin along x for a person
#    lying down, and how would you choose the box for a moving subject?
# 3. Which joints would section 8's fit struggle to recover from surface points alone (think
#    of a twist about a limb's own axis), and what extra data would pin them down?
# 4. Where the MLP is evaluated at every node each step, the search is fast but the grid is
#    not. When is a learned voxel grid (`LearnedWeightGrid`) the better choice, and what does it
#    lose?
# 5. The chain rule of `drop_duplicates` drops C, which is near nothing that is kept. Construct
#    a case where this loses a real root, and say which tolerance prevents it.
#
# ## References
# - Chen et al., [Fast-SNARF: A Fast Deformer for Articulated Neural
#   Fields](https://arxiv.org/abs/2211.15601), TPAMI 2023 (arXiv 2022): the voxel grid of
#   weights, the precomputed blended transforms, the fixed budget of Broyden steps, the reuse of
#   Broyden's inverse Jacobian, and the 150 times speed-up of its abstract.
# - Chen et al., [SNARF: Differentiable Forward Skinning for Animating Non-Rigid Neural
#   Implicit Shapes](https://arxiv.org/abs/2104.03953), ICCV 2021: the root-finding
#   problem (Eq. 5) and the implicit gradient (Eq. 12-13) used in sections 7 and 8.
# - Dong et al., [AG3D: Learning to Generate 3D Avatars from 2D Image
#   Collections](https://arxiv.org/abs/2305.02312), ICCV 2023: weights from the body model on the
#   grid, the deformer of chapter 6 retrained in section 10.
#
# ## Design notes
# - Compacting the active set is a trade: a gather after every step costs more than it saves
#   once few candidates finish per step, and never compacting makes every step pay for the
#   finished candidates. The library compacts once a quarter of the active set has finished;
#   measure the threshold on your own machine before trusting it.
# - Freezing at the convergence threshold is what the official kernel does; it leaves copies of
#   one root too far apart to be merged. Polishing converged candidates costs little where the
#   loop is compacted, and makes the de-duplication and the comparison with chapter 2 sharp.

# %%
print(f"this notebook ran in {(time.time() - START) / 60:.1f} min (fast mode: {FAST})")
