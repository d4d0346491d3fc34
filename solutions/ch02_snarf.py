# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
#   course:
#     chapter: ch02
# ---

# %% [markdown]
# # Chapter 2: SNARF root finding
#
# Chapter 1 moved *rest* points to *posed* points. To learn an avatar from posed scans we need
# the way back: for a point of a posed scan, where was it in the canonical body? Backward
# skinning answers with weights that depend on the pose, and it must learn them anew for every
# pose it meets. **SNARF** (Chen et al. 2021) keeps the weights in canonical space, where they do
# not depend on the pose, and *searches* for the canonical points that forward skinning sends to
# the posed point:
#
# $$\text{find all } x_c \text{ with } \; g(x_c) = \sum_j w_j(x_c)\, A_j\, x_c - x_d = 0.$$
#
# | exercise | function | points |
# |---|---|---|
# | 1 | `seeds`: initial guesses from the inverse bone transforms | 2 |
# | 2 | `broyden_update`: the good-Broyden rank-one update | 2 |
# | 3 | `solve_broyden`: batched Broyden with validity | 3 |
# | 4 | `implicit_root`: gradients by the implicit function theorem | 2 |
# | 5 | `max_over_candidates`: combining several correspondences | 1 |
#
# **What the exercises may not call.** Using the reference in an exercise cell scores zero for
# that exercise:
#
# - modules: `avatarlib` and `scipy` (importing them, or anything reached through them);
# - functions of the library: `correspondences`, `seed_points`, `broyden`, `implicit_points`,
#   `hard_max`, `soft_blend` and `skinning_jacobian`, however they are imported or reached.
#
# `torch` and `numpy` are yours to use. Names you choose yourself are always fine: a variable,
# argument or helper of your own called `broyden` or `seeds` is your code, not the reference.
#
# **Objectives.** After this chapter you can:
# - state forward skinning's correspondence search as root finding, $g(x_c) = 0$, and start it
#   from one seed per bone;
# - derive the good-Broyden update of an inverse Jacobian and write a batched solver that
#   evaluates only the rows still searching and never returns NaN;
# - differentiate through the search by the implicit function theorem, without unrolling it;
# - compare forward and backward skinning on poses outside the training set.
#
# **Prerequisites.** Chapter 1 (bone transforms, `skin`); Newton's method, the Jacobian of a map
# from $\mathbb{R}^3$ to $\mathbb{R}^3$, the Sherman–Morrison formula (stated in section 2).
# Chapters 3 and 7 call your `seeds`, `solve_broyden` and `max_over_candidates` again, through
# `course.load_my_solutions("ch02")`.
#
# **Time** (an estimate): section 1, 15 min; section 2, 45 min; sections 3 and 4, 15 min;
# section 5, 25 min; section 6, 10 min; section 7, 15 min; about 2 h in all, plus the notebook's
# own running time (printed by its last cell).
#
# `AVATAR_FAST=1` runs everything fast (chapter 1 defines fast and student mode).

# %%
from course import course_body, setup_notebook

FAST = setup_notebook()  # CPU settings for a Jupyter kernel, before torch loads; AVATAR_FAST

import os
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
import trimesh

from avatarlib.snarf.search import (
    SNARF_SEED_BONES,
    blended_rows,
    correspondences,
    implicit_points,
    skin_rows,
)
from avatarlib.snarf.skinning_field import SkinningField
from course.checks.ch02 import check
from data_synth.poses import motion, sample_poses
from data_synth.skeleton import DA_POSE, JOINT, JOINT_NAMES, PARENTS

START = time.time()  # the notebook's running time is printed at the end
OUT = "out/ch02"
os.makedirs(OUT, exist_ok=True)
torch.manual_seed(0)
body = course_body()  # the stick figure, or your SMPL file: AVATAR_BODY_MODEL
betas = torch.zeros(1, body.num_betas)
canonical = body(betas, torch.tensor(DA_POSE[None], dtype=torch.float32))
canonical_vertices = canonical.vertices[0]  # (V, 3)


def relative_bones(pose):
    """Bone transforms (B, 24, 4, 4) that move the canonical Da-pose body into ``pose``."""
    posed = body(betas.expand(len(pose), -1), pose)
    return posed.bones @ torch.linalg.inv(canonical.bones)


print(f"canonical body: {len(canonical_vertices)} vertices in the Da-pose; fast mode: {FAST}")

# %% [markdown]
# ## 1. Seeds: where to start looking
#
# Broyden's method converges to a root near its starting point, so SNARF starts one search per
# bone that could own the point: if the point belonged rigidly to bone $k$, it came from
# $x_c^{(k)} = A_k^{-1} x_d$. SNARF uses nine bones (pelvis, hips, knees, shoulders, elbows);
# more seeds find more roots near hands and feet at a higher cost.
#
# **Exercise 1.** Write `seeds(posed, bones, seed_bones)`: posed (B, N, 3), bones (B, J, 4, 4),
# a list of K bone indices, returns (B, N, K, 3).


# %%
# EXERCISE seeds
def seeds(posed, bones, seed_bones):
    """Initial canonical guesses (B, N, K, 3): each posed point moved back by each seed bone."""
    # BEGIN SOLUTION
    inverse = torch.linalg.inv(bones[:, list(seed_bones)])  # (B, K, 4, 4)
    return torch.einsum("bkij,bnj->bnki", inverse[..., :3, :3], posed) + inverse[:, None, :, :3, 3]
    # END SOLUTION


# %%
check("seeds", seeds)

# %% [markdown]
# ## 2. Broyden's method
#
# Newton's method would solve $g(x) = 0$ with $x \leftarrow x - J^{-1} g(x)$, but the Jacobian
# $J = \partial g / \partial x_c$ of a neural skinning field costs three backward passes per
# step. Broyden keeps an estimate of $J^{-1}$ and corrects it after each step with the
# information the step gave, $\Delta x$ and $\Delta g$, so that the estimate maps $\Delta g$ to
# $\Delta x$ (the secant condition). Many updates satisfy it. The "good Broyden" update is the
# least change of the Jacobian itself: of all $J'$ with $J' \Delta x = \Delta g$, the one
# closest to $J$ in the Frobenius norm, the rank-one
# $J' = J + (\Delta g - J\Delta x)\,\Delta x^\top / (\Delta x^\top \Delta x)$. Its inverse
# follows by the Sherman–Morrison formula, so the loop updates $J^{-1}$ directly and never
# inverts a matrix:
#
# $$J^{-1} \leftarrow J^{-1} + \frac{(\Delta x - J^{-1}\Delta g)\,(\Delta x^\top J^{-1})}
# {\Delta x^\top J^{-1} \Delta g}.$$
#
# (The least change of $J^{-1}$ instead, $J^{-1} + (\Delta x - J^{-1}\Delta g)\,\Delta g^\top
# / (\Delta g^\top \Delta g)$, is "bad Broyden"; SNARF and Fast-SNARF use the good one.)
#
# **Exercise 2.** Write `broyden_update(J_inv, dx, dg)`: (M, 3, 3), (M, 3), (M, 3) -> (M, 3, 3).


# %%
# EXERCISE update
def broyden_update(J_inv, dx, dg):
    """The good-Broyden update of M inverse Jacobians."""
    # BEGIN SOLUTION
    J_dg = (J_inv @ dg[..., None])[..., 0]  # (M, 3)
    denominator = (dx * J_dg).sum(-1)[:, None, None]
    return J_inv + (dx - J_dg)[..., None] * (dx[:, None, :] @ J_inv) / denominator
    # END SOLUTION


# %%
check("update", broyden_update)

# %% [markdown]
# Now the whole solver, for M independent rows at once (every point times every seed). Rows
# stop when their residual $|g|$ falls under `cvg_thresh` (a valid root) or rises above 1 (the
# search diverged); only the rows still active are evaluated again, which matters when each
# evaluation runs a network. A row whose residual becomes NaN must stop too, keeping its last
# finite iterate: **the solver never returns NaN**, it flags the row invalid.
#
# **Exercise 3.** Write `solve_broyden(g, x0, J_inv0, max_steps, cvg_thresh)` where
# `g(x, rows)` returns the residual (m, 3) of the rows listed in `rows` (m,) at points x (m, 3).
# Return the roots (M, 3) and a bool validity flag (M,).
#
# <details><summary>Hint 1</summary>
#
# Keep three things per row: the current iterate `x`, its residual, and a bool `active`. Evaluate
# all rows once before the loop; inside it, evaluate only `rows = active.nonzero()[:, 0]`.
# </details>
#
# <details><summary>Hint 2</summary>
#
# One step on the active rows: `dx = -J_inv[rows] @ residual[rows]`, `new = g(x[rows] + dx,
# rows)`. Only where `new` is finite do you move `x`, store the residual and update `J_inv` with
# your `broyden_update(J_inv, dx, new - old)`. A row stays active while its new residual is
# finite, at least `cvg_thresh` and under 1.
# </details>
#
# <details><summary>Hint 3</summary>
#
# Validity at the end is a property of the residual you kept: finite and under `cvg_thresh`. A
# row that turned NaN was never moved to the NaN point, so its `x` is its last finite iterate.
# </details>


# %%
# EXERCISE broyden
def solve_broyden(g, x0, J_inv0, max_steps=50, cvg_thresh=1e-5):
    """Batched Broyden: roots (M, 3) and validity (M,)."""
    # BEGIN SOLUTION
    x, J_inv = x0.clone(), J_inv0.clone()
    residual = g(x, torch.arange(len(x)))
    norm = residual.norm(dim=-1)
    active = torch.isfinite(norm) & (norm >= cvg_thresh) & (norm < 1.0)
    for _ in range(max_steps):
        rows = active.nonzero()[:, 0]
        if len(rows) == 0:
            break
        dx = -(J_inv[rows] @ residual[rows, :, None])[..., 0]
        new = g(x[rows] + dx, rows)
        finite = torch.isfinite(new).all(-1)
        ok = rows[finite]
        J_inv[ok] = broyden_update(J_inv[ok], dx[finite], new[finite] - residual[ok])
        x[ok], residual[ok] = x[ok] + dx[finite], new[finite]
        n = new.norm(dim=-1)
        active[rows] = finite & (n >= cvg_thresh) & (n < 1.0)
    norm = residual.norm(dim=-1)
    return x, torch.isfinite(norm) & (norm < cvg_thresh)
    # END SOLUTION


# %%
check("broyden", solve_broyden)

# %% [markdown]
# ## 3. A skinning field, and the search on the body
#
# The field $w(x_c)$ is an MLP (4 layers of 128) whose 25 outputs, scaled by 20, go through
# SNARF's hierarchical softmax along the kinematic tree. Here we fit it directly to the body
# model's weights on canonical points near the surface; chapter 3 learns it from scans alone.

# %% tags=["experiment"]
mesh = trimesh.Trimesh(canonical_vertices.numpy(), body.faces.numpy(), process=False)
from avatarlib.body.vertex_weights import VertexWeights

body_weights = VertexWeights(canonical_vertices, body.weights, k=10)
surface = torch.tensor(mesh.sample(20000, seed=0), dtype=torch.float32)
train_points = torch.cat([surface, surface + 0.02 * torch.randn_like(surface)])
train_weights = body_weights(train_points)

field = SkinningField(parents=PARENTS)
optimiser = torch.optim.Adam(field.parameters(), lr=1e-3)
fit_steps = 150 if FAST else 1500
for _ in range(fit_steps):
    batch = torch.randint(len(train_points), (4096,))
    w = field(train_points[batch])
    loss = -(train_weights[batch] * torch.log(w + 1e-8)).sum(-1).mean()  # cross-entropy
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()
with torch.no_grad():
    err = (field(surface) - body_weights(surface)).abs().sum(-1)
print(
    f"skinning field after {fit_steps} steps: mean L1 weight error {err.mean():.3f} on the surface"
)
weights_fn = lambda x, batch: field(x)  # (one field for the whole batch)

# %% [markdown]
# Your seeds and your solver now find canonical points for a posed body. Each posed vertex should
# come back to its canonical vertex. The left plot shows how the residual falls step by step for
# a few seeds: Broyden converges superlinearly once it is close. The right one follows the nine
# seeds of one posed point through canonical space (front view): each starts where one bone
# alone would have put the point, and most walk to the same root, the true canonical point;
# seeds of bones far from the point may stop elsewhere or fail.

# %% tags=["experiment"]
test_pose = torch.tensor(sample_poses(np.random.default_rng(3), 1, spread=0.5), dtype=torch.float32)
bones = relative_bones(test_pose)
with torch.no_grad():
    idx = torch.randperm(len(canonical_vertices))[: 300 if FAST else 2000]
    xc_true = canonical_vertices[idx][None]
    xd = skin_rows(xc_true[0], weights_fn, bones, torch.zeros(len(idx), dtype=torch.long))[None]
    x0 = seeds(xd, bones, SNARF_SEED_BONES)  # (1, N, 9, 3)
    K = x0.shape[2]
    target = xd[:, :, None].expand(-1, -1, K, -1).reshape(-1, 3)
    batch = torch.zeros(len(target), dtype=torch.long)
    # the inverse of the blended rotation at each seed starts the inverse Jacobian
    J0 = torch.linalg.inv(blended_rows(weights_fn(x0.reshape(-1, 3), batch), bones, batch)[..., :3])
    history = []
    paths = [[] for _ in range(K)]  # the iterates of each of them

    def g(x, rows):
        r = skin_rows(x, weights_fn, bones, batch[rows]) - target[rows]
        history.append((rows[:5000].clone(), r.norm(dim=-1)[:5000].clone()))
        for i, row in enumerate(rows.tolist()):
            if row < K:
                paths[row].append(x[i].clone())
        return r

    roots, valid = solve_broyden(g, x0.reshape(-1, 3), J0, 50, 1e-5)
roots, valid = roots.view(1, -1, K, 3), valid.view(1, -1, K)
found = ((roots - xc_true[:, :, None]).norm(dim=-1) < 1e-4) & valid
print(
    f"{found.any(-1).float().mean():.1%} of posed vertices recovered their canonical vertex "
    f"within 0.1 mm; {valid.float().sum(-1).mean():.2f} valid candidates per point"
)

curves = {}
for rows, norms in history:
    for r, n in zip(rows.tolist(), norms.tolist()):
        if r < 40:
            curves.setdefault(r, []).append(n)
fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4.5), gridspec_kw={"width_ratios": [1, 1]})
for c in curves.values():
    ax.semilogy(c, alpha=0.7)
ax.axhline(1e-5, color="k", ls="--", lw=1)
ax.set_xlabel("evaluation")
ax.set_ylabel("residual |g| (m)")
ax.set_title("Broyden iterations of 40 seeds")
cv = canonical_vertices.numpy()
ax2.scatter(cv[:, 0], cv[:, 1], s=0.2, c="0.8")
for k, path in enumerate(paths):
    xy = torch.stack(path).numpy()[:, :2]
    ok = bool(valid[0, 0, k])
    ax2.plot(xy[:, 0], xy[:, 1], "-", lw=1, color="tab:blue" if ok else "tab:orange")
    ax2.scatter(xy[0, 0], xy[0, 1], s=18, facecolors="none", edgecolors="k")
    ax2.scatter(
        xy[-1, 0],
        xy[-1, 1],
        s=30,
        marker="*" if ok else "x",
        color="tab:blue" if ok else "tab:orange",
    )
ax2.scatter(
    *xc_true[0, 0, :2].numpy(), s=80, marker="+", color="tab:red", label="true canonical point"
)
ax2.set_aspect("equal")
ax2.legend(loc="lower right", fontsize=7)
ax2.set_title("one posed point: 9 seeds (o), their iterates, roots (*), failures (x)", fontsize=9)
plt.savefig(f"{OUT}/convergence.png", dpi=120, bbox_inches="tight")
plt.show()

# %% [markdown]
# ## 4. Several roots where limbs touch
#
# When the left hand rests on the left thigh, a posed point at the contact is both a hand point
# and a thigh point: two canonical points map onto it. Forward skinning sees both; an occupancy
# network then decides which one is inside the body (chapter 3).

# %% tags=["experiment"]
touch = torch.zeros(1, 24, 3)
touch[0, JOINT["left_shoulder"], 2] = -1.6  # the arm down, hand on thigh
bones_touch = relative_bones(touch)
posed_touch = body(betas, touch).vertices[0]
hand = posed_touch[body.weights[:, JOINT["left_wrist"]] > 0.5]
thigh = posed_touch[body.weights[:, JOINT["left_hip"]] > 0.5]
gap = torch.cdist(hand, thigh)
i, j = divmod(int(gap.argmin()), gap.shape[1])
contact = ((hand[i] + thigh[j]) / 2)[None, None]
print(f"the hand is {100 * gap.min():.1f} cm from the thigh at the contact point")
corr = correspondences(contact, bones_touch, weights_fn, seed_bones=tuple(range(24)))
candidates = corr.points[0, 0][corr.valid[0, 0]]
roots = []  # seeds that converge to the same root count once
for c in candidates:
    if all((c - r).norm() > 0.01 for r in roots):
        roots.append(c)
candidates = torch.stack(roots)
with torch.no_grad():
    owners = [JOINT_NAMES[int(field(c[None]).argmax())] for c in candidates]
print(f"{len(candidates)} distinct roots; the bone that owns each: {owners}")
fig, ax = plt.subplots(figsize=(4, 5))
cv = canonical_vertices.numpy()
ax.scatter(cv[:, 0], cv[:, 1], s=0.3, c="0.7")
ax.scatter(candidates[:, 0], candidates[:, 1], c="tab:red", s=30, label="canonical candidates")
ax.set_aspect("equal")
ax.legend(loc="lower right", fontsize=8)
ax.set_title("one posed point, several canonical roots")
plt.savefig(f"{OUT}/multiple_roots.png", dpi=120, bbox_inches="tight")
plt.show()

# %% [markdown]
# ## 5. Implicit differentiation
#
# Learning the field through the search needs $\partial x_c / \partial \theta$ for the field's
# parameters $\theta$ (and the bones). Back-propagating through 50 Broyden steps would be slow
# and unstable; at a root $g(x_c^*, \theta) = 0$, so differentiating gives (SNARF Eq. 12-13)
#
# $$\frac{\partial x_c^*}{\partial \theta} = -J^{-1} \frac{\partial g}{\partial \theta}, \qquad
# J = \frac{\partial g}{\partial x_c}\Big|_{x_c^*}.$$
#
# A one-line trick gives exactly this gradient to autograd while keeping the value: with
# $x_d' = \text{LBS}(x_c^*; \theta)$ computed *with* gradients,
# $x_c = x_c^* - J^{-1}\,(x_d' - \text{detach}(x_d'))$. The bracket is zero in value, and its
# gradient is $\partial g / \partial \theta$.
#
# **Exercise 4.** Write `implicit_root(x_opt, J_inv, xd)`: the detached roots (M, 3), the inverse
# Jacobians at the roots (M, 3, 3, detached) and the re-skinned roots xd (M, 3) with their graph.


# %%
# EXERCISE implicit
def implicit_root(x_opt, J_inv, xd):
    """The roots, carrying implicit gradients."""
    # BEGIN SOLUTION
    return x_opt - (J_inv @ (xd - xd.detach())[..., None])[..., 0]
    # END SOLUTION


# %%
check("implicit", implicit_root)

# %% [markdown]
# `avatarlib.snarf.search.implicit_points` does the same for the search above, with the gradient also
# flowing into the bones and the posed points. `torch.autograd.gradcheck` compares it with finite
# differences in float64 on a small field:

# %% tags=["experiment"]
small = SkinningField(width=16, depth=2).double()
fn = lambda x, b: small(x)
bones64 = relative_bones(test_pose).double()
xc_small = canonical_vertices[:6].double()[None]
xd_small = skin_rows(xc_small[0], fn, bones64, torch.zeros(6, dtype=torch.long))[None]
corr_small = correspondences(xd_small, bones64, fn, cvg_thresh=1e-10, max_steps=100)
ok = corr_small.valid[0].any(-1)
weight = dict(small.named_parameters())["mlp.layers.1.bias"]  # the output layer's bias


def roots_of(param):
    with torch.no_grad():
        weight.copy_(param.detach())
    params = {k: (param if v is weight else v) for k, v in small.named_parameters()}
    f = lambda x, b: torch.func.functional_call(small, params, (x,))
    c = correspondences(xd_small, bones64, f, cvg_thresh=1e-10, max_steps=100)
    return implicit_points(c, xd_small, bones64, f)[c.valid].sum(0)


passed = torch.autograd.gradcheck(
    roots_of, (weight.detach().clone().requires_grad_(True),), eps=1e-6, atol=1e-5
)
print(
    f"gradcheck of the implicit gradient w.r.t. the field's output bias: {passed} "
    f"({int(ok.sum())} of 6 points with valid roots)"
)

# %% [markdown]
# ## 6. Several candidates, one answer
#
# Each posed point ends with up to K valid candidates. A network evaluated at each candidate
# (occupancy in chapter 3) gives K values; at test time SNARF keeps the largest over the valid
# candidates (a point is inside if any of its canonical correspondences is inside). A point with
# no valid candidate is outside.
#
# **Exercise 5.** Write `max_over_candidates(values, valid, empty)`: values (B, N, K), valid
# (B, N, K) bool, returns (B, N), with `empty` where no candidate is valid.


# %%
# EXERCISE aggregate
def max_over_candidates(values, valid, empty):
    """The largest valid value of each point (B, N)."""
    # BEGIN SOLUTION
    best = values.masked_fill(~valid, float("-inf")).amax(-1)
    return torch.where(valid.any(-1), best, torch.full_like(best, empty))
    # END SOLUTION


# %%
check("aggregate", max_over_candidates)

# %% [markdown]
# ## 7. Closing experiment: forward against backward skinning on unseen poses
#
# Both methods learn from the same posed body meshes in random poses (the training set): for
# each posed vertex we know its canonical vertex and its weights.
#
# - **Backward skinning** (the baseline): an MLP maps a posed point *and the pose* to weights,
#   and inverse LBS with them gives the canonical point. Its weights live in posed space, so they
#   depend on the pose.
# - **Forward skinning** (SNARF): the field above lives in canonical space, pose-free; the search
#   finds the canonical point. Of several valid candidates we keep the one closest to the true
#   canonical body surface. That is an oracle: SNARF has no true surface and lets its occupancy
#   network choose (chapter 3), so the forward numbers below are an **upper bound** on the
#   search's accuracy, not what a trained SNARF reaches.
#
# We measure the correspondence error, the distance between the found and the true canonical
# point, on held-out random poses and on the scripted motions, which leave the training
# distribution (the squat bends hips and knees far beyond it).

# %% tags=["experiment"]
rng = np.random.default_rng(10)
n_train = 10 if FAST else 40
train_poses = torch.tensor(sample_poses(rng, n_train, spread=0.5), dtype=torch.float32)
pose_features = lambda pose: pose[:, 1:].reshape(len(pose), -1) / np.pi  # (B, 69)
with torch.no_grad():
    posed_train = body(betas.expand(n_train, -1), train_poses).vertices  # (T, V, 3)
backward_net = torch.nn.Sequential(
    torch.nn.Linear(3 + 69, 256),
    torch.nn.Softplus(beta=100),
    torch.nn.Linear(256, 256),
    torch.nn.Softplus(beta=100),
    torch.nn.Linear(256, 256),
    torch.nn.Softplus(beta=100),
    torch.nn.Linear(256, 24),
)
optimiser = torch.optim.Adam(backward_net.parameters(), lr=1e-3)
V = len(canonical_vertices)
features = pose_features(train_poses)
for _ in range(200 if FAST else 3000):
    t = torch.randint(n_train, (4096,))
    v = torch.randint(V, (4096,))
    logits = backward_net(torch.cat([posed_train[t, v], features[t]], -1))
    loss = -(body.weights[v] * torch.log_softmax(20 * logits, -1)).sum(-1).mean()
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()


def backward_skinning(xd, pose):
    """Canonical points (N, 3) of posed points (N, 3) by the pose-conditioned baseline."""
    w = torch.softmax(
        20 * backward_net(torch.cat([xd, pose_features(pose).expand(len(xd), -1)], -1)), -1
    )
    T = (w @ relative_bones(pose)[0, :, :3].reshape(24, 12)).view(-1, 3, 4)
    return torch.linalg.solve(T[..., :3], (xd - T[..., 3])[..., None])[..., 0]


def forward_skinning(xd, pose):
    """Canonical points (N, 3) by the SNARF search; None where no candidate is valid."""
    corr = correspondences(xd[None], relative_bones(pose), weights_fn)
    to_surface = torch.cdist(corr.points[0].reshape(-1, 3), canonical_vertices).amin(-1)
    to_surface = to_surface.view(len(xd), -1).masked_fill(~corr.valid[0], float("inf"))
    pick = to_surface.argmin(-1)
    return corr.points[0, torch.arange(len(xd)), pick], corr.valid[0].any(-1)


frames = 2 if FAST else 4
test_sets = {
    "held-out random": torch.tensor(
        sample_poses(np.random.default_rng(11), frames, spread=0.5), dtype=torch.float32
    )
}
for name in ("walk", "wave", "squat"):
    test_sets[name] = torch.tensor(
        motion(name, 8)[1 :: max(1, 8 // frames)][:frames], dtype=torch.float32
    )
n_points = 200 if FAST else 1000
rows = []
with torch.no_grad():
    for name, poses in test_sets.items():
        errors = {"backward": [], "forward": []}
        misses = 0
        for pose in poses:
            v = torch.randperm(V)[:n_points]
            xd = body(betas, pose[None]).vertices[0, v]
            errors["backward"].append(
                (backward_skinning(xd, pose[None]) - canonical_vertices[v]).norm(dim=-1)
            )
            found, has = forward_skinning(xd, pose[None])
            misses += int((~has).sum())
            errors["forward"].append((found - canonical_vertices[v]).norm(dim=-1)[has])
        e_b, e_f = torch.cat(errors["backward"]), torch.cat(errors["forward"])
        rows.append(
            (
                name,
                100 * e_b.median().item(),
                (e_b < 0.01).float().mean().item(),
                100 * e_f.median().item(),
                (e_f < 0.01).float().mean().item(),
                misses / (n_points * len(poses)),
            )
        )
print(
    f"{'poses':>16} | backward: median cm, within 1 cm | forward: median cm, within 1 cm, no root"
)
for name, mb, fb, mf, ff, miss in rows:
    print(f"{name:>16} | {mb:8.2f} {fb:8.1%} | {mf:8.2f} {ff:8.1%} {miss:8.1%}")

fig, ax = plt.subplots(figsize=(6, 3))
at = np.arange(len(rows))
ax.bar(at - 0.2, [r[1] for r in rows], 0.4, label="backward (pose-conditioned MLP)")
ax.bar(at + 0.2, [r[3] for r in rows], 0.4, label="forward (SNARF search, oracle choice)")
ax.set_xticks(at, [r[0] for r in rows])
ax.set_ylabel("median correspondence error (cm)")
ax.legend(fontsize=8)
plt.savefig(f"{OUT}/forward_vs_backward.png", dpi=120, bbox_inches="tight")
plt.show()
if not FAST:  # the trend the text states; fast mode trains too little to show it
    far = [r for r in rows if r[0] != "held-out random"]
    assert all(r[3] < r[1] for r in far), (
        f"forward skinning should beat backward skinning on every scripted motion: {far}"
    )

# %% [markdown]
# The backward model is accurate on poses like its training poses and degrades on the motions
# that leave them; the forward field does not know about poses at all, so its error stays at the
# level of its fit to the weights. That is SNARF's argument, measured (the cell asserts that
# forward beats backward on every scripted motion, in student mode).
#
# ## Paper vs this course
#
# | | SNARF | this chapter |
# |---|---|---|
# | field | MLP 4 x 128, hierarchical softmax, learned from scans with the shape | the same MLP, fitted to the body's weights (chapter 3 learns it from scans) |
# | seeds | 9 bones | 9 bones, 24 as an option |
# | search | Broyden, 50 steps, cvg 1e-5, dvg 1, CUDA | the same, batched PyTorch on a CPU |
# | gradients | implicit function theorem | the same, checked by gradcheck |
# | aggregation | soft max in training, hard max at test | both in `avatarlib.snarf.aggregation` |
# | choice among candidates (closing experiment) | the occupancy network | the nearest to the true canonical surface: an upper bound |
#
# ## Recap
#
# - Forward skinning keeps pose-free weights in canonical space and finds a posed point's
#   canonical correspondences as the roots of $g(x_c) = \mathrm{LBS}(x_c) - x_d$.
# - Each search starts from a seed $A_k^{-1} x_d$, the point's place had it belonged to bone $k$
#   alone; several seeds find several roots where limbs touch.
# - Good Broyden updates the inverse Jacobian by a rank-one correction that satisfies the
#   secant condition; batching means evaluating only the rows still searching.
# - The implicit function theorem gives the roots' gradients from one linear solve at the root:
#   $\partial x_c / \partial \theta = -J^{-1} \partial g / \partial \theta$.
# - Of the valid candidates, a network's largest value decides; a point with none is outside.
#
# ## Questions (ungraded)
#
# 1. Broyden starts from $J^{-1}$ of the blended rotation at the seed. What would happen with the
#    identity instead, and for which points would it matter most?
# 2. The solver stops a row whose residual rises above 1 m. Why is a fixed threshold safe for a
#    body, and what would you use for a scene the size of a room?
# 3. Exercise 4 never back-propagates through the Broyden iterations. What would it cost in
#    memory to do so for 50 steps, and would the gradient be the same?
# 4. In the closing experiment the forward search chose the candidate nearest the true surface.
#    Describe a pose where that oracle and an occupancy network would choose differently.
#
# ## References
#
# - X. Chen et al., *SNARF: Differentiable Forward Skinning for Animating Non-Rigid Neural
#   Implicit Shapes*, ICCV 2021 ([arXiv:2104.03953](https://arxiv.org/abs/2104.03953)): Sec. 3
#   (the correspondence search, seeds, Broyden) and Eq. 12-13 (implicit gradients).
# - C. G. Broyden, *A class of methods for solving nonlinear simultaneous equations*,
#   Mathematics of Computation, 1965: the update of section 2.
# - X. Chen et al., *Fast-SNARF*, 2022 ([arXiv:2211.15601](https://arxiv.org/abs/2211.15601)):
#   the same search on a voxel grid, chapter 7.

# %%
print(f"this notebook ran in {time.time() - START:.0f} s ({'fast' if FAST else 'student'} mode)")
