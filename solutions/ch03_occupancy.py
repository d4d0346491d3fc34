# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
#   course:
#     chapter: ch03
# ---

# %% [markdown]
# # Chapter 3: occupancy networks, MISE, and an animatable avatar
#
# A clothed body is hard to write as a mesh with a fixed template (skirts, hair, a hood), but easy
# to write as a function: $f(x) > 0$ inside, $f(x) < 0$ outside. An **occupancy network**
# (Mescheder et al. 2019) is a neural network $f$ that returns that *logit*; the surface is its
# zero level set, and a mesh of it comes from marching cubes. SNARF and gDNA put such a network in
# the canonical pose and pose it with the forward skinning of chapter 2. This chapter builds the
# network, its training points and loss, the multiresolution meshing that makes it cheap to
# look at, and then learns one subject's animatable avatar from 40 posed scans alone.
#
# | exercise | function | points |
# |---|---|---|
# | 1 | `encode`: NeRF positional encoding | 2 |
# | 2 | `sample_points`: near-surface and box training points | 2 |
# | 3 | `find_active_cells`: the cells MISE refines | 2 |
# | 4 | `joint_targets`: SNARF's bootstrapping targets | 2 |
# | 5 | `intersection_over_union`: the metric | 1 |
# | 6 | `posed_occupancy_loss`: SNARF's posed loss on your chapter-2 search (capstone) | 3 |
#
# **What the exercises may not call.** Using the reference in an exercise cell scores zero for
# that exercise:
#
# - modules: `avatarlib` and `skimage` (importing them, or anything reached through them);
# - functions and classes of the library: `PositionalEncoding`, `active_cells`, `mise`,
#   `joint_weight_targets`, `training_points`, `near_surface_points`, `box_points` and `iou`,
#   however they are imported or reached; in the capstone also `SnarfAvatar`, `SnarfSearch`,
#   `correspondences`, `implicit_points`, `hard_max`, `soft_blend` and `occupancy_loss` (the
#   search and the maximum it needs are passed in as arguments).
#
# `torch` and `numpy` are yours to use. Names you choose yourself are always fine: a variable
# `iou = inter / union`, or a helper of your own called `active_cells`, is your code, not the
# reference.
#
# `AVATAR_FAST=1` runs everything fast.
#
# **Objectives.** After this chapter you can:
# - write NeRF's positional encoding and explain what it does to an MLP's fit of a sharp shape;
# - sample training points near a surface and train an occupancy network with binary
#   cross-entropy;
# - mesh a network with MISE and measure what it saves against a dense grid;
# - assemble SNARF's posed occupancy loss from your chapter-2 search and train an animatable
#   avatar from posed scans with it;
# - measure an avatar on unseen poses against a pose-conditioned baseline.
#
# **Prerequisites.** Chapter 1 (LBS, bone transforms) and chapter 2 (`seeds`, `solve_broyden`,
# `implicit_root`, `max_over_candidates`: the capstone runs on yours); binary cross-entropy and
# the chain rule.
#
# **Time** (an estimate): section 1, 20 min; section 2, 25 min; section 3, 30 min; section 4
# with the capstone, 60 min; section 5, 20 min; about 2.5 h in all, plus the notebook's own
# running time in student mode (printed at the end).

# %%
from course import setup_notebook

FAST = setup_notebook()  # CPU settings for a Jupyter kernel, before torch loads; AVATAR_FAST

import copy
import os
import time

START = time.time()  # the notebook's running time is printed at the end

import matplotlib.pyplot as plt
import numpy as np
import torch
import trimesh

from avatarlib.body.lbs import lbs
from avatarlib.body.vertex_weights import VertexWeights
from avatarlib.meshing import dense_grid, extract_mesh, field_normals, marching_cubes, mise
from avatarlib.snarf.aggregation import hard_max
from avatarlib.snarf.avatar import (
    PoseOccupancy,
    Recipe,
    SnarfAvatar,
    bootstrap_losses,
    train_avatar,
)
from avatarlib.snarf.occupancy import OccupancyNetwork, occupancy_loss
from avatarlib.snarf.sampling import sample_scans
from avatarlib.snarf.search import (
    SNARF_SEED_BONES,
    blended_rows,
    correspondences,
    inverse3,
    skin_rows,
    skinning_jacobian,
)
from avatarlib.snarf.skinning_field import SkinningField
from course import load_my_solutions
from course.checks.ch03 import check
from data_synth.poses import motion
from data_synth.render import render_meshes
from data_synth.skeleton import PARENTS
from data_synth.subject import load_subject

OUT = "out/ch03"
os.makedirs(OUT, exist_ok=True)
SEED = int(os.environ.get("AVATAR_SEED", 0))  # the seed of the avatars' training runs
torch.manual_seed(0)
subject = load_subject()
figure = subject.canonical_figure()  # the true clothed shape, canonical pose
lo = subject.canonical_vertices.min(0).values - 0.1
hi = subject.canonical_vertices.max(0).values + 0.1
bounds = torch.stack([lo, hi])  # (2, 3) box around the canonical body
print(
    f"subject {subject.index}: {subject.identity.bottom}, sleeves {subject.identity.sleeve:.2f}"
    f"; fast mode: {FAST}"
)

# %% [markdown]
# ## 1. Positional encoding
#
# An MLP on raw coordinates is biased towards smooth functions; it blurs fingers and hems.
# Feeding it sines and cosines of the coordinates at several frequencies lets it represent
# sharper detail:
#
# $$\gamma(x) = \big(x,\ \sin(2^0 x), \cos(2^0 x),\ \dots,\ \sin(2^{L-1} x), \cos(2^{L-1} x)\big)$$
#
# This is NeRF's encoding (Mildenhall et al. 2020, Eq. 4) in the form its released code and
# SNARF's use, which differs from the equation as printed in two ways: Eq. 4 has
# $\sin(2^k \pi x)$ and $\cos(2^k \pi x)$, while here the $\pi$ is dropped (the lowest frequency
# is 1 rad per metre, not $\pi$), and Eq. 4 has no raw $x$, while here it comes first. gDNA cites
# NeRF for it and uses $L = 4$ (gDNA supp. Sec. 1.1), as SNARF does on CAPE; the avatar of
# section 4 uses $L = 6$.
#
# **Exercise 1.** Write `encode(x, frequencies)`: x (N, 3), returns (N, 3 (1 + 2L)), the raw
# input first, then for each frequency the three sines, then the three cosines.


# %%
# EXERCISE encode
def encode(x, frequencies):
    """NeRF positional encoding (N, 3) -> (N, 3 (1 + 2 L))."""
    # BEGIN SOLUTION
    features = [x]
    for level in range(frequencies):
        features += [torch.sin(2.0**level * x), torch.cos(2.0**level * x)]
    return torch.cat(features, -1)
    # END SOLUTION


# %%
check("encode", encode)

# %% [markdown]
# ## 2. Training points and the occupancy loss
#
# Occupancy is learned from labelled points: where is the network asked "inside or outside"?
# Uniform points are mostly far outside and teach little. SNARF and gDNA take most points
# *near the surface*, surface samples moved by $\mathcal{N}(0, \sigma^2)$ with $\sigma$ = 1 cm, and
# one eighth as many uniform in the bounding box. The loss is the binary cross-entropy of the
# logits against the labels.
#
# **Exercise 2.** Write `sample_points(surface, n, sigma, bounds, generator)`: surface (S, 3)
# samples, returns (n + n // 8, 3): first n near-surface points, then n // 8 box points, bounds
# (2, 3) = (min, max). Use the generator for every random draw.


# %%
# EXERCISE sample
def sample_points(surface, n, sigma, bounds, generator):
    """n near-surface points, then n // 8 uniform box points."""
    # BEGIN SOLUTION
    pick = torch.randint(len(surface), (n,), generator=generator)
    near = surface[pick] + sigma * torch.randn(n, 3, generator=generator)
    u = torch.rand(n // 8, 3, generator=generator)
    return torch.cat([near, bounds[0] + u * (bounds[1] - bounds[0])])
    # END SOLUTION


# %%
check("sample", sample_points)

# %% [markdown]
# Now fit occupancy networks to the subject's canonical shape, with and without the encoding.
# The labels come from the true shape (the figure's signed distance). The IoU on points near the
# surface is the number to watch; we measure it on fresh points.

# %% tags=["experiment"]
true_mesh = extract_mesh(lambda x: -figure.sdf(x), bounds, 128)
surface = torch.as_tensor(
    trimesh.sample.sample_surface(
        trimesh.Trimesh(true_mesh.vertices, true_mesh.faces), 50000, seed=0
    )[0],
    dtype=torch.float32,
)
g = torch.Generator().manual_seed(0)
test_points = sample_points(surface, 20000, 0.01, bounds, g)
test_inside = figure.sdf(test_points) < 0
fit_steps = 60 if FAST else 400


def fit_canonical(frequencies):
    torch.manual_seed(0)
    net = OccupancyNetwork(frequencies=frequencies, width=128, depth=5, skips=(2,))
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(fit_steps):
        x = sample_points(surface, 2000, 0.01, bounds, g)
        loss = occupancy_loss(net(x), figure.sdf(x) < 0)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        inside = net(test_points) > 0
    return net, [
        intersection_over_union(inside[:20000], test_inside[:20000]),
        intersection_over_union(inside[20000:], test_inside[20000:]),
    ]


# %% [markdown]
# **Exercise 5** comes first here, since we need it to score: write
# `intersection_over_union(predicted, target)` for two bool masks of the same shape; two empty
# masks agree perfectly (1.0).


# %%
# EXERCISE iou
def intersection_over_union(predicted, target):
    """|A and B| / |A or B| of two bool masks, 1.0 when both are empty."""
    # BEGIN SOLUTION
    union = (predicted | target).sum().item()
    return (predicted & target).sum().item() / union if union else 1.0
    # END SOLUTION


# %%
check("iou", intersection_over_union)

# %% tags=["experiment"]
canonical_nets, encoding_iou = {}, {}
for frequencies in (0, 4, 6):
    start = time.time()
    canonical_nets[frequencies], (near_iou, box_iou) = fit_canonical(frequencies)
    encoding_iou[frequencies] = near_iou
    print(
        f"L = {frequencies}: IoU near the surface {near_iou:.3f}, in the box {box_iou:.3f} "
        f"({fit_steps} steps, {time.time() - start:.0f} s)"
    )
if not FAST:  # the trend the text states (fast mode trains too little to show it)
    assert encoding_iou[6] > encoding_iou[4] > encoding_iou[0], encoding_iou
net = canonical_nets[6]

fig, axes = plt.subplots(1, 4, figsize=(14, 4.5))
ys, xs = torch.meshgrid(
    torch.linspace(-1.1, 0.9, 200), torch.linspace(-0.9, 0.9, 180), indexing="ij"
)
plane = torch.stack([xs, ys, torch.zeros_like(xs)], -1).reshape(-1, 3)
with torch.no_grad():
    panels = [
        (-figure.sdf(plane), "true shape (z = 0)"),
        (canonical_nets[0](plane), "occupancy, no encoding"),
        (canonical_nets[4](plane), "occupancy, L = 4"),
        (net(plane), "occupancy, L = 6"),
    ]
for ax, (value, title) in zip(axes, panels):
    ax.imshow(
        (value.view(200, 180) > 0).numpy(),
        origin="lower",
        cmap="Greys",
        extent=(-0.9, 0.9, -1.1, 0.9),
    )
    ax.set_title(title)
    ax.set_axis_off()
plt.savefig(f"{OUT}/encoding.png", dpi=110, bbox_inches="tight")
plt.show()

# %% [markdown]
# Without the encoding the network cannot bend sharply enough (the head, the feet). Near the
# surface $L = 6$ beats $L = 4$, which beats no encoding (the cell asserts it in student mode),
# but higher frequencies also leave small floating blobs where few points were sampled, far from
# the body: they cost IoU in the box, and meshing drops them by keeping the largest connected
# component.

# %% [markdown]
# ## 3. MISE: meshing at a fraction of the cost
#
# A mesh of the network comes from marching cubes on a grid of its values. At $256^3$ that is
# $257^3$ evaluations (one per grid node), almost all far from the surface. MISE evaluates a $32^3$ grid, marks
# the **active** cells, those whose 8 corners are not all on the same side of the level, and
# subdivides only those (and the cells within two of them), three times, to $256^3$. Elsewhere
# values are interpolated from the coarser grid: far from the surface the sign is all marching
# cubes needs.
#
# **Exercise 3.** Write `find_active_cells(values, level)`: values (R+1, R+1, R+1) at the grid
# nodes, returns a (R, R, R) bool tensor, True for cells with corners on both sides (`> level`
# is inside).
#
# <details><summary>Hint 1</summary>
#
# Cell (i, j, k) has the corners (i + a, j + b, k + c) for a, b, c in {0, 1}. Count, for every
# cell at once, how many of its 8 corners are inside: a cell is active when that count is
# neither 0 nor 8.
# </details>
#
# <details><summary>Hint 2</summary>
#
# The corners with a given offset (a, b, c) of all cells form one shifted slice of the node grid,
# `inside[a : a + R, b : b + R, c : c + R]`, of shape (R, R, R). Summing the 8 slices gives the
# count without a Python loop over cells.
# </details>


# %%
# EXERCISE active
def find_active_cells(values, level):
    """(R, R, R) bool: cells whose 8 corners are neither all inside nor all outside."""
    # BEGIN SOLUTION
    inside = (values > level).long()
    R = [n - 1 for n in values.shape]
    count = sum(
        inside[i : i + R[0], j : j + R[1], k : k + R[2]]  # one shifted grid per corner
        for i in (0, 1)
        for j in (0, 1)
        for k in (0, 1)
    )
    return (count > 0) & (count < 8)
    # END SOLUTION


# %%
check("active", find_active_cells)

# %% [markdown]
# The refined cells, level by level, in a slice through the body, and the evaluations each way:

# %% tags=["experiment"]
field = lambda x: net(x)
resolution = 64 if FAST else 128
start = time.time()
refined = mise(field, bounds, resolution)
mise_time = time.time() - start
start = time.time()
dense = dense_grid(field, bounds, resolution)
dense_time = time.time() - start
v_mise, f_mise = marching_cubes(refined.values, bounds)
v_dense, f_dense = marching_cubes(dense.values, bounds)
gap = torch.cdist(torch.as_tensor(v_mise), torch.as_tensor(v_dense)).amin(-1).max()
voxel = float((bounds[1] - bounds[0]).max()) / resolution
print(
    f"{resolution}^3: dense {dense.evaluations:,} evaluations ({dense_time:.1f} s), MISE "
    f"{refined.evaluations:,} ({mise_time:.1f} s), {dense.evaluations / refined.evaluations:.1f}"
    f" times fewer; farthest MISE vertex from the dense mesh: {gap / voxel:.2f} voxels"
)

fig, axes = plt.subplots(1, len(refined.active) + 1, figsize=(12, 4.2))
for ax, active in zip(axes, refined.active):
    r = active.shape[0]
    ax.imshow(active[:, :, r // 2].T.numpy(), origin="lower", cmap="Blues")
    ax.set_title(f"active cells at {r}^3 ({int(active.sum()):,})")
    ax.set_axis_off()
axes[-1].imshow(refined.evaluated[:, :, resolution // 2].T.numpy(), origin="lower", cmap="Greys")
axes[-1].set_title(f"evaluated nodes at {resolution}^3")
axes[-1].set_axis_off()
plt.savefig(f"{OUT}/mise.png", dpi=110, bbox_inches="tight")
plt.show()

normals = field_normals(field, torch.as_tensor(v_mise))
shade = ((normals.numpy() * 0.5 + 0.5) * 255).astype(np.uint8)  # normal map colours
plt.imshow(render_meshes([(v_mise, f_mise, shade)], size=(420, 420)))
plt.axis("off")
plt.title("canonical mesh by MISE, coloured by the field's normals")
plt.show()

# %% [markdown]
# ## 4. An animatable avatar from posed scans
#
# Now the shape is not given in canonical space. We have 40 scans of the subject in random poses
# (posed points with inside / outside labels) and the pose of each. SNARF learns the canonical
# occupancy $f$ and the canonical skinning field $w$ together: a posed point's occupancy is the
# largest occupancy of its canonical correspondences (chapter 2's search), and the BCE loss
# reaches $w$ through the implicit gradient of the roots.
#
# At the start $w$ is random and the search finds nonsense, so nothing can be learned. SNARF
# *bootstraps* the first epoch with two losses in canonical space: points on the bones are inside
# (bone occupancy), and the weights at each joint are one-hot on its bone, while at each child
# joint they are also one-hot on the parent bone, so the fit meets halfway there (joint weights).
#
# **Exercise 4.** Write `joint_targets(joints, parents)`: joints (J, 3), parents a list with -1 for
# the root, returns points (J + C, 3) and one-hot targets (J + C, J): first every joint with its
# own bone, then, for every joint j with a parent in order, joint j with its parent's bone.


# %%
# EXERCISE targets
def joint_targets(joints, parents):
    """SNARF's joint-weight bootstrapping targets."""
    # BEGIN SOLUTION
    J = len(joints)
    children = [j for j in range(J) if parents[j] >= 0]
    points = torch.cat([joints, joints[children]])
    bones = torch.tensor(list(range(J)) + [parents[j] for j in children])
    return points, torch.nn.functional.one_hot(bones, J).to(joints.dtype)
    # END SOLUTION


# %%
check("targets", joint_targets)

# %% [markdown]
# ### The posed occupancy loss (capstone)
#
# Now the loss that learns the avatar, on your own chapter-2 search. A scan gives posed points
# $x_d$ with labels $o \in \{0, 1\}$. The search finds the canonical candidates $x_c^k$ of each
# posed point under the scan's bones, with the implicit gradient of chapter 2 attached; the
# network gives each a logit $f(x_c^k)$, and the posed logit is the largest over the valid ones
# (a point is inside if any of its correspondences is):
#
# $$\hat f(x_d) = \max_{k\ \text{valid}} f(x_c^k), \qquad
# \mathcal{L} = \operatorname{mean}_{x_d}\ \text{BCE}\big(\hat f(x_d), o(x_d)\big).$$
#
# SNARF uses this hard maximum at test time and a soft one in training; gDNA trains with the hard
# one, as we do here. A posed point without any valid candidate gets the logit $-50$: outside,
# with a finite loss if the label says inside. Through the candidates the loss reaches the
# skinning field: a wrong label moves the roots, so it moves $w$.
#
# The search is built from your chapter-2 functions by `make_search` below: `seeds`,
# `solve_broyden`, and `implicit_root` at the converged roots. It answers
# `search(posed, bones, weights) -> (candidates (B, N, K, 3), valid (B, N, K))`.
#
# **Exercise 6 (capstone).** Write `posed_occupancy_loss(occupancy, weights, bones, posed_points,
# labels, search, max_over_candidates)`: `occupancy` maps canonical points (M, 3) to logits
# (M,), `weights` maps them to skinning weights (M, J), bones (B, J, 4, 4), posed_points
# (B, N, 3), labels (B, N) bool, `search` as above and `max_over_candidates(values, valid, empty)`
# your chapter-2 exercise 5. Return the scalar loss. The check passes the library's search and
# maximum and compares the loss and its gradient with respect to both networks' parameters with
# the library's.
#
# <details><summary>Hint 1</summary>
#
# Three steps: search, evaluate, aggregate. The search gives candidates of shape (B, N, K, 3);
# the network takes a flat list of points; the maximum wants values of shape (B, N, K).
# </details>
#
# <details><summary>Hint 2</summary>
#
# Evaluate `occupancy` on `candidates.reshape(-1, 3)` and view the result as `valid.shape`.
# Invalid candidates get some value too, which is fine: `max_over_candidates` ignores them if you
# pass `valid`, and gives `empty = -50` to points with none.
# </details>
#
# <details><summary>Hint 3</summary>
#
# The labels are bool: `torch.nn.functional.binary_cross_entropy_with_logits` wants them as
# floats of the logits' dtype. Keep everything differentiable: no `torch.no_grad()`, no
# `.detach()` on the candidates, or the skinning field learns nothing.
# </details>


# %%
def make_search(parts, seed_bones=SNARF_SEED_BONES, max_steps=50, cvg_thresh=1e-5):
    """SNARF's search on chapter-2 functions (``parts.seeds``, ``parts.solve_broyden``,
    ``parts.implicit_root``): ``search(posed (B, N, 3), bones (B, J, 4, 4), weights) ->
    (candidates (B, N, K, 3), valid (B, N, K))``, the valid candidates carrying the implicit
    gradient. Repeated roots are kept (the maximum does not mind them)."""

    def search(posed, bones, weights):
        B, N, _ = posed.shape
        K = len(seed_bones)
        fn = lambda x, batch: weights(x)  # one subject: the field ignores the batch index
        batch = torch.arange(B).repeat_interleave(N * K)  # the scan of each row
        target = posed[:, :, None].expand(-1, -1, K, -1).reshape(-1, 3)
        with torch.no_grad():
            x0 = parts.seeds(posed, bones, seed_bones).reshape(-1, 3)
            J0 = inverse3(blended_rows(weights(x0), bones, batch)[..., :3])  # blended rotation
            g = lambda x, rows: skin_rows(x, fn, bones, batch[rows]) - target[rows]
            roots, valid = parts.solve_broyden(g, x0, J0, max_steps, cvg_thresh)
        rows = valid.nonzero()[:, 0]
        x = roots[rows]
        J_inv = inverse3(skinning_jacobian(x, fn, bones, batch[rows]))  # exact, at the roots
        attached = parts.implicit_root(x, J_inv, skin_rows(x, fn, bones, batch[rows]))
        return roots.index_put((rows,), attached).view(B, N, K, 3), valid.view(B, N, K)

    return search


# %%
# EXERCISE posed_loss
def posed_occupancy_loss(
    occupancy, weights, bones, posed_points, labels, search, max_over_candidates
):
    """Mean BCE of the posed logits (max over valid canonical candidates) against the labels."""
    # BEGIN SOLUTION
    candidates, valid = search(posed_points, bones, weights)
    values = occupancy(candidates.reshape(-1, 3)).view(valid.shape)  # (B, N, K)
    logits = max_over_candidates(values, valid, -50.0)  # (B, N)
    return torch.nn.functional.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype))
    # END SOLUTION


# %%
check("posed_loss", posed_occupancy_loss)

# %% [markdown]
# `avatarlib.snarf.avatar` holds the model (the two networks and the search, with repeated roots
# dropped), the same targets, and `train_avatar`, which runs the recipe. To train in minutes on
# a CPU rather than SNARF's 12 GPU hours, the recipe (`Recipe`) differs from SNARF's in a few
# places, each listed in the table at the end:
#
# - a **warm-up** of the bootstrapping losses alone (300 steps, no search: a few seconds), so the
#   first search already meets a skinning field that follows the skeleton;
# - the bootstrapping at full weight for 200 more steps, then kept at a tenth of it;
# - $L = 6$ encoding frequencies and Adam at 3e-3 with a cosine decay (SNARF: $L = 4$, a constant
#   1e-3; see the design notes at the end); gradients clipped at norm 0.1 as in SNARF.
#
# 48 scans: 40 to train, 8 held-out random poses.

# %% tags=["experiment"]
scans = subject.scans("random", 48)
train_scans, held_out = scans.subset(slice(0, 40)), scans.subset(slice(40, 48))
recipe = Recipe(steps=30, warmup=30, bootstrap_steps=10, points=200) if FAST else Recipe(steps=600)
RUN = f"_seed{SEED}{'_fast' if FAST else ''}"  # checkpoints: a rerun resumes (or reloads) them


def new_avatar(seed=SEED):
    torch.manual_seed(seed)
    return SnarfAvatar(
        PARENTS,
        OccupancyNetwork(frequencies=6, width=128, depth=5, skips=(2,)),
        SkinningField(parents=PARENTS.tolist(), width=64),
    )


print(f"{len(train_scans.near)} training scans, {len(held_out.near)} held out")

# %% [markdown]
# **Your loss at work.** Before the library's trainer runs the whole recipe, a few steps of it
# side by side: the same avatar after the warm-up, the same batches, once with your
# `posed_occupancy_loss` on your chapter-2 search (`load_my_solutions` says which functions are
# yours; a function that fails its chapter-2 check is replaced by the reference and flagged) and
# once with the library's (`SnarfAvatar` with the hard maximum). With your functions correct, the
# two curves lie on each other.

# %% tags=["experiment"]
mine = load_my_solutions("ch02")
my_search = make_search(mine)


def library_loss(model, points, bones, inside):
    return torch.nn.functional.binary_cross_entropy_with_logits(
        model(points, bones, "hard").logits.clamp_min(-50.0), inside.float()
    )


def my_loss(model, points, bones, inside):
    return posed_occupancy_loss(
        model.occupancy, model.skinning, bones, points, inside, my_search, mine.max_over_candidates
    )


warm = new_avatar()  # the recipe's warm-up: the bootstrapping losses alone
optimiser = torch.optim.Adam(warm.parameters(), lr=recipe.lr)
for _ in range(recipe.warmup):
    b = bootstrap_losses(warm, subject.canonical_joints)
    loss = b["bone_occupancy"] + 10 * b["joint_weights"]
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()

side_steps = 3 if FAST else 10
curves, seconds = {}, {}
for name, posed_loss in (("yours", my_loss), ("library", library_loss)):
    model = copy.deepcopy(warm)
    optimiser = torch.optim.Adam(model.parameters(), lr=recipe.lr)
    torch.manual_seed(1)  # the same batches (and bone points) for both
    curves[name], start = [], time.time()
    for _ in range(side_steps):
        frames = torch.randint(len(train_scans.near), (recipe.batch,))
        points, inside = sample_scans(
            train_scans.near,
            train_scans.near_inside,
            train_scans.box,
            train_scans.box_inside,
            frames,
            recipe.points,
        )
        bce = posed_loss(model, points, train_scans.bones[frames], inside)
        b = bootstrap_losses(model, subject.canonical_joints)
        loss = bce + b["bone_occupancy"] + 10 * b["joint_weights"]
        optimiser.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), recipe.clip)
        optimiser.step()
        curves[name].append(bce.item())
    seconds[name] = (time.time() - start) / side_steps
gap = max(abs(a - b) for a, b in zip(curves["yours"], curves["library"]))
print(
    f"posed BCE over {side_steps} steps, yours: {curves['yours'][0]:.4f} -> "
    f"{curves['yours'][-1]:.4f}; library's: {curves['library'][0]:.4f} -> "
    f"{curves['library'][-1]:.4f}; largest gap {gap:.2e}; "
    f"{seconds['yours']:.2f} s and {seconds['library']:.2f} s per step"
)
plt.figure(figsize=(5, 3))
plt.plot(curves["yours"], "o-", label="your loss on your search")
plt.plot(curves["library"], "x--", label="the library's")
plt.xlabel("step after the warm-up")
plt.ylabel("posed BCE")
plt.legend()
plt.show()

# %% [markdown]
# Now the library's trainer runs the whole recipe on the same loss, with SNARF's soft maximum in
# training (`SnarfAvatar`'s default) and repeated roots dropped before the networks see them.

# %% tags=["experiment"]
avatar = new_avatar()
start = time.time()
history = train_avatar(
    avatar, train_scans, recipe, subject.canonical_joints, checkpoint=f"{OUT}/avatar{RUN}.pt"
)
print(f"trained in {time.time() - start:.0f} s")
bce = [(h["step"], h["bce"]) for h in history if "bce" in h]
plt.figure(figsize=(5, 3))
plt.plot(*zip(*bce), lw=0.5)
plt.xlabel("step")
plt.ylabel("posed BCE")
plt.show()

# %% [markdown]
# The canonical avatar is one MISE mesh; reposing it is LBS of its vertices with the learned
# weights (SNARF's "fast mode": no search needed to draw it).

# %% tags=["experiment"]
with torch.no_grad():
    avatar_mesh = extract_mesh(avatar.canonical, bounds, 64 if FAST else 128)
    verts = torch.as_tensor(avatar_mesh.vertices)
    weights = avatar.skinning(verts)
    new_poses = torch.as_tensor(
        np.stack([motion(m, 8)[3] for m in ("walk", "wave", "squat")]), dtype=torch.float32
    )
    posed_verts = lbs(verts[None].expand(3, -1, -1), weights, subject.relative_bones(new_poses))
if len(avatar_mesh.faces):
    colours = (plt.cm.tab20(weights.argmax(-1).numpy() % 20)[:, :3] * 255).astype(np.uint8)
    image = render_meshes(
        [(verts.numpy(), avatar_mesh.faces, colours)]
        + [(v.numpy(), avatar_mesh.faces, colours) for v in posed_verts],
        size=(900, 320),
    )
    plt.figure(figsize=(11, 4))
    plt.imshow(image)
    plt.axis("off")
    plt.title("learned canonical avatar (bone of largest weight) and three unseen poses")
    plt.savefig(f"{OUT}/reposed.png", dpi=110, bbox_inches="tight")
    plt.show()
else:
    print("the avatar has no surface yet (fast mode trains only a few steps)")

# %% [markdown]
# ## 5. Closing experiment: unseen poses
#
# We measure IoU near the surface and in the box on 4 of the 8 held-out random poses and on 4
# frames of the scripted walk, wave and squat, which leave the training distribution. Three
# models:
#
# - **SNARF** (the avatar above);
# - **pose-conditioned occupancy** (gDNA's "Pose ONet" baseline): one network of the posed point
#   and the pose, no deformation model, trained on the same scans for as many steps; it needs no
#   search, so it gets 8 scans x 1000 points per step (8 times SNARF's points) in a fraction of
#   SNARF's time;
# - **ceiling**: the true canonical shape and the body model's weights through the same search.
#   The scans are articulated figures, not skinned ones, so even the truth loses a little.

# %% tags=["experiment"]
torch.manual_seed(SEED)
baseline = PoseOccupancy(frequencies=6, width=128, depth=5, skips=(2,))
start = time.time()
train_avatar(
    baseline,
    train_scans,
    Recipe(**{**vars(recipe), "batch": 8, "points": 1000}),
    checkpoint=f"{OUT}/baseline{RUN}.pt",
)
print(f"baseline trained in {time.time() - start:.0f} s")

body_weights = VertexWeights(subject.canonical_vertices, subject.body.weights, k=10)


def ceiling(points, bones, poses):
    corr = correspondences(points, bones, body_weights)
    values = -figure.sdf(corr.points.reshape(-1, 3)).view(corr.valid.shape)
    return hard_max(values, corr.valid)


models = {
    "SNARF": lambda p, b, q: avatar(p, b, "hard").logits,
    "pose-conditioned": lambda p, b, q: baseline(p, q),
    "ceiling": ceiling,
}
frames = 2 if FAST else 4
test_sets = {"held-out random": held_out}
for name in ("walk", "wave", "squat"):
    test_sets[name] = subject.scans(name, 8)
n_test = 500 if FAST else 2000
table = {}
with torch.no_grad():
    for set_name, data in test_sets.items():
        pick = torch.linspace(0, len(data) - 1, frames).round().long()
        for model_name, predict in models.items():
            scores = []
            for f in pick.tolist():  # near and box points in one search
                points = torch.cat([data.near[f : f + 1, :n_test], data.box[f : f + 1, :n_test]], 1)
                inside = predict(points, data.bones[f : f + 1], data.poses[f : f + 1]) > 0
                scores.append(
                    (
                        intersection_over_union(
                            inside[:, :n_test], data.near_inside[f : f + 1, :n_test]
                        ),
                        intersection_over_union(
                            inside[:, n_test:], data.box_inside[f : f + 1, :n_test]
                        ),
                    )
                )
            table[set_name, model_name] = np.mean(scores, 0)
    fit_own = [  # the baseline on scans it was trained on
        intersection_over_union(
            baseline(train_scans.near[f : f + 1, :n_test], train_scans.poses[f : f + 1]) > 0,
            train_scans.near_inside[f : f + 1, :n_test],
        )
        for f in range(frames)
    ]
print(f"{'IoU near / box':>18} | " + " | ".join(f"{m:>17}" for m in models))
for set_name in test_sets:
    print(
        f"{set_name:>18} | "
        + " | ".join(f"{table[set_name, m][0]:8.3f} {table[set_name, m][1]:8.3f}" for m in models)
    )
print(
    f"the pose-conditioned baseline on {frames} of its own training scans: near-surface IoU "
    f"{np.mean(fit_own):.3f}"
)

fig, axes = plt.subplots(1, 2, figsize=(12, 3.6), sharey=True)
width = 0.8 / len(models)
for panel, (ax, where) in enumerate(zip(axes, ("near the surface", "in the box"))):
    for m, model_name in enumerate(models):
        heights = [table[set_name, model_name][panel] for set_name in test_sets]
        offset = (m - (len(models) - 1) / 2) * width
        ax.bar(np.arange(len(test_sets)) + offset, heights, width, label=model_name)
    ax.set_xticks(np.arange(len(test_sets)), list(test_sets))
    ax.set_title(f"IoU {where}")
    ax.set_ylim(0, 1)
axes[0].set_ylabel("IoU")
axes[1].legend(loc="lower right", fontsize=8)
plt.savefig(f"{OUT}/unseen_poses.png", dpi=110, bbox_inches="tight")
plt.show()
if not FAST:  # the trends the text states
    for set_name in ("walk", "wave", "squat"):
        assert table[set_name, "SNARF"][0] > table[set_name, "pose-conditioned"][0], set_name
    assert np.mean(fit_own) < table["held-out random", "SNARF"][0]
    for set_name in test_sets:
        assert abs(table[set_name, "SNARF"][0] - table[set_name, "ceiling"][0]) < 0.06, set_name

# %% [markdown]
# SNARF's canonical networks do not know about poses, so what they learned from random poses
# carries to the walk, the wave and the squat; the pose-conditioned network has to guess what a
# pose it never saw does to the shape. In this budget it does not even fit its own training
# poses as well as SNARF fits poses it never saw (the last line of the printout, asserted in
# student mode): one network must hold 40 differently posed shapes, where SNARF's holds one
# canonical shape.
#
# SNARF comes within a few hundredths of the ceiling on every set (asserted in student mode).
# The ceiling is not an upper bound, and a longer run can pass it: the scans bulge and crease
# at the joints with the pose, and no skinning of one canonical shape, not even the true one,
# does that. SNARF's answer is to give $f$ the pose as well (`OccupancyNetwork(cond_features=8)` in `SnarfAvatar` embeds
# $\theta / \pi$ to 8 numbers, as SNARF does on DFaust); in this budget it did not help (see the
# design notes).
#
# **What the bootstrapping buys.** The same short run (100 steps after the warm-up) with and
# without the bootstrapping losses (and without the warm-up): without them the search starts from
# a random field, finds a tangle of wrong correspondences, and joint training has little to
# hold on to.

# %% tags=["experiment"]
short = Recipe(**{**vars(recipe), "steps": 100 if not FAST else 20, "bootstrap_steps": 50})
ablation_scores = {}
for name, variant in (
    ("with bootstrapping", short),
    (
        "without",
        Recipe(**{**vars(short), "warmup": 0, "bootstrap_steps": 0, "bootstrap_after": 0.0}),
    ),
):
    model = new_avatar()
    start = time.time()
    train_avatar(
        model,
        train_scans,
        variant,
        subject.canonical_joints,
        checkpoint=f"{OUT}/short_{name.split()[0]}{RUN}.pt",
        progress=False,
    )
    with torch.no_grad():
        scores = [
            intersection_over_union(
                model(held_out.near[f : f + 1, :n_test], held_out.bones[f : f + 1], "hard").logits
                > 0,
                held_out.near_inside[f : f + 1, :n_test],
            )
            for f in range(frames)
        ]
    ablation_scores[name] = float(np.mean(scores))
    print(
        f"{name:>20}: near-surface IoU on held-out poses {ablation_scores[name]:.3f} "
        f"({time.time() - start:.0f} s)"
    )
if not FAST:  # the trend the text states
    assert ablation_scores["with bootstrapping"] > ablation_scores["without"], ablation_scores

# %% [markdown]
# ## Paper vs this course
#
# | | SNARF | this chapter |
# |---|---|---|
# | occupancy network | 8 x 256, skip at 4, L = 4 | 5 x 128, skip at 2, L = 6 |
# | encoding | NeRF's, 4 frequencies (gDNA supp. Sec. 1.1 cites NeRF); NeRF's Eq. 4 has $\pi$ and no raw x, NeRF's and SNARF's released code drop the $\pi$ and put x first | the released code's form, section 1 |
# | skinning field | 4 x 128, hierarchical softmax | 4 x 64, hierarchical softmax |
# | batch | 8 scans x (2000 + 250) points | 4 scans x (500 + 62) points |
# | training | 45,000 steps (12 GPU hours), Adam 1e-3 | 300 + 600 steps (2 CPU cores), Adam 3e-3 |
# | bootstrapping | first epoch (gDNA too, following SNARF: supp. Sec. 1.2) | warm-up alone, 200 steps full, then a tenth |
# | candidates | all converged seeds | converged seeds, repeated roots dropped (Fast-SNARF) |
# | maximum over candidates | soft in training, hard at test (gDNA: hard in both) | the capstone: hard; `train_avatar`: soft; tests: hard |
# | meshing | MISE 32 -> 256 (gDNA too: supp. Sec. 1.4) | the same (`avatarlib.meshing.mise`) |
#
# ## Recap
# - An occupancy network is a logit field; its zero level set is the surface, and a mesh of it
#   comes from marching cubes.
# - Positional encoding lets an MLP fit sharp shapes; too many frequencies leave floaters where
#   no points were sampled.
# - Training points go mostly near the surface, a few uniform in the box; the loss is BCE.
# - MISE evaluates the network densely only near the surface: far fewer evaluations, the same
#   mesh.
# - SNARF learns a canonical shape and a canonical skinning field from posed scans alone: the
#   posed occupancy is the maximum over the search's candidates, and the loss reaches the field
#   through the implicit gradient; bootstrapping makes the first searches meaningful.
# - A canonical avatar generalises to poses it never saw; a pose-conditioned network does not.
#
# ## Questions (ungraded)
# 1. The hard maximum sends the whole gradient to one candidate. What does the soft maximum of
#    `train_avatar` change early in training, when the candidates' logits are all close?
# 2. A posed point with no valid candidate gets the logit $-50$. What would a label "inside" at
#    such a point do to training if the empty logit were $-10^4$ and not clamped?
# 3. MISE keeps the cells within two of an active cell. What could go wrong with none, on a thin
#    part such as a finger or a hem?
# 4. Why does the pose-conditioned baseline do worse on the squat than on held-out random poses,
#    and why does SNARF not?
# 5. The skinning field is only ever evaluated at canonical candidates of posed points. Where in
#    canonical space does it stay untrained, and does that matter for reposing?
#
# ## References
# - Mescheder et al., [Occupancy Networks: Learning 3D Reconstruction in Function
#   Space](https://arxiv.org/abs/1812.03828), 2019: the occupancy network and its BCE on
#   labelled points (section 2 here), MISE (section 3 here).
# - Mildenhall et al., [NeRF: Representing Scenes as Neural Radiance Fields for View
#   Synthesis](https://arxiv.org/abs/2003.08934), 2020: the positional encoding, its Eq. 4
#   (section 1 here).
# - Chen et al., [SNARF: Differentiable Forward Skinning for Animating Non-Rigid Neural Implicit
#   Shapes](https://arxiv.org/abs/2104.03953), 2021: the canonical occupancy and skinning field
#   learned from posed scans, the maximum over candidates, the bootstrapping, the
#   pose-conditioned baseline (sections 4 and 5 here).
# - Chen et al., [gDNA: Towards Generative Detailed Neural Avatars](https://arxiv.org/abs/2201.04123),
#   2022: the encoding frequencies (supp. Sec. 1.1), the bootstrapping (supp. Sec. 1.2), MISE
#   (supp. Sec. 1.4), the hard maximum in training.
# - Chen et al., [Fast-SNARF: A Fast Deformer for Articulated Neural
#   Fields](https://arxiv.org/abs/2211.15601), 2022: dropping repeated roots.
#
# ## Design notes
# Lessons from building this chapter's recipe on a CPU budget:
# - Change one thing at a time. Raising the encoding from $L = 4$ to $L = 6$ and the learning
#   rate from 1e-3 to 3e-3 together clearly raised the near-surface IoU on held-out poses, but
#   since both changed at once, which of the two matters more is unknown.
# - A fix from the paper need not pay at a small budget: conditioning the canonical occupancy on
#   the pose (SNARF's DFaust setting) made no difference beyond the seed-to-seed spread on
#   held-out poses here; it is kept in the library, off by default.
# - A baseline must be given a fair budget: the pose-conditioned network needs no search, so it
#   gets 8 times SNARF's points per step for the same number of steps, and still trails.

# %%
print(
    f"the notebook ran in {(time.time() - START) / 60:.1f} min ({'fast' if FAST else 'student'} mode)"
)
