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
#
# **What the exercises may not call.** Using the reference in an exercise cell scores zero for
# that exercise:
#
# - modules: `avatarlib` and `skimage` (importing them, or anything reached through them);
# - functions and classes of the library: `PositionalEncoding`, `active_cells`, `mise`,
#   `joint_weight_targets`, `training_points`, `near_surface_points`, `box_points` and `iou`,
#   however they are imported or reached.
#
# `torch` and `numpy` are yours to use. Names you choose yourself are always fine: a variable
# `iou = inter / union`, or a helper of your own called `active_cells`, is your code, not the
# reference.
#
# `AVATAR_FAST=1` runs everything fast.

# %%
from course import setup_notebook

FAST = setup_notebook()  # CPU settings for a Jupyter kernel, before torch loads; AVATAR_FAST

import os
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
import trimesh

from avatarlib.aggregation import hard_max
from avatarlib.lbs import lbs
from avatarlib.meshing import dense_grid, extract_mesh, field_normals, marching_cubes, mise
from avatarlib.occupancy import OccupancyNetwork, occupancy_loss
from avatarlib.skinning_field import SkinningField
from avatarlib.snarf import correspondences
from avatarlib.snarf_avatar import PoseOccupancy, Recipe, SnarfAvatar, train_avatar
from avatarlib.weight_grid import VertexWeights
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
canonical_nets = {}
for frequencies in (0, 4, 6):
    start = time.time()
    canonical_nets[frequencies], (near_iou, box_iou) = fit_canonical(frequencies)
    print(
        f"L = {frequencies}: IoU near the surface {near_iou:.3f}, in the box {box_iou:.3f} "
        f"({fit_steps} steps, {time.time() - start:.0f} s)"
    )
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
# Without the encoding the network cannot bend sharply enough (the head, the feet). In this run
# $L = 6$ was the best near the surface (0.86 against 0.74 for $L = 4$ after 400 steps), but
# higher frequencies also leave small floating blobs where few points were sampled, far from the
# body: they cost IoU in the box, and meshing drops them by keeping the largest connected
# component.

# %% [markdown]
# ## 3. MISE: meshing at a fraction of the cost
#
# A mesh of the network comes from marching cubes on a grid of its values. At $256^3$ that is
# 16.8 million evaluations, almost all far from the surface. MISE evaluates a $32^3$ grid, marks
# the **active** cells, those whose 8 corners are not all on the same side of the level, and
# subdivides only those (and the cells within two of them), three times, to $256^3$. Elsewhere
# values are interpolated from the coarser grid: far from the surface the sign is all marching
# cubes needs.
#
# **Exercise 3.** Write `find_active_cells(values, level)`: values (R+1, R+1, R+1) at the grid
# nodes, returns a (R, R, R) bool tensor, True for cells with corners on both sides (`> level`
# is inside).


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
# `avatarlib.snarf_avatar` holds the model (the two networks and the search, with repeated roots
# dropped), the same targets, and `train_avatar`, which runs the recipe. To train in minutes on
# a CPU rather than SNARF's 12 GPU hours, the recipe (`Recipe`) differs from SNARF's in a few
# places, each listed in the table at the end:
#
# - a **warm-up** of the bootstrapping losses alone (300 steps, no search: a few seconds), so the
#   first search already meets a skinning field that follows the skeleton;
# - the bootstrapping at full weight for 200 more steps, then kept at a tenth of it;
# - $L = 6$ encoding frequencies and Adam at 3e-3 with a cosine decay: together they raised the
#   near-surface IoU on held-out poses from 0.76 ($L = 4$, 1e-3) to 0.87 in a trial run (which of
#   the two matters more was not separated); gradients clipped at norm 0.1 as in SNARF.
#
# 48 scans: 40 to train, 8 held-out random poses.

# %% tags=["experiment"]
scans = subject.scans("random", 48)
train_scans, held_out = scans.subset(slice(0, 40)), scans.subset(slice(40, 48))
recipe = Recipe(steps=30, warmup=30, bootstrap_steps=10, points=200) if FAST else Recipe()
RUN = f"_seed{SEED}{'_fast' if FAST else ''}"  # checkpoints: a rerun resumes (or reloads) them


def new_avatar(seed=SEED):
    torch.manual_seed(seed)
    return SnarfAvatar(
        PARENTS,
        OccupancyNetwork(frequencies=6, width=128, depth=5, skips=(2,)),
        SkinningField(parents=PARENTS.tolist(), width=64),
    )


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
n_test = 500 if FAST else 3000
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
print(f"{'IoU near / box':>18} | " + " | ".join(f"{m:>17}" for m in models))
for set_name in test_sets:
    print(
        f"{set_name:>18} | "
        + " | ".join(f"{table[set_name, m][0]:8.3f} {table[set_name, m][1]:8.3f}" for m in models)
    )

# %% [markdown]
# SNARF's canonical networks do not know about poses, so what they learned from random poses
# carries to the walk, the wave and the squat; the pose-conditioned network has to guess what a
# pose it never saw does to the shape. In this budget it does not even fit its own training
# poses well (near-surface IoU about 0.5 to 0.6 on them, measured for seed 0): one network must
# hold 40 differently posed shapes, where SNARF's holds one canonical shape.
#
# SNARF is just under the ceiling, which is not a bound: the scans bulge and crease at the
# joints with the pose, and no skinning of one canonical shape does that. SNARF's answer is to
# give $f$ the pose as well (`OccupancyNetwork(cond_features=8)` in `SnarfAvatar` embeds
# $\theta / \pi$ to 8 numbers, as SNARF does on DFaust). In this budget it did not help: 0.873 and
# 0.874 on held-out poses for seeds 0 and 1, against 0.878 and 0.876 without (one trial each).
#
# **What the bootstrapping buys.** The same short run (150 steps after the warm-up) with and
# without the bootstrapping losses (and without the warm-up): without them the search starts from
# a random field, finds a tangle of wrong correspondences, and joint training has little to
# hold on to.

# %% tags=["experiment"]
short = Recipe(**{**vars(recipe), "steps": 150 if not FAST else 20, "bootstrap_steps": 75})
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

# %% [markdown]
# ## Paper vs this course
#
# | | SNARF | this chapter |
# |---|---|---|
# | occupancy network | 8 x 256, skip at 4, L = 4 | 5 x 128, skip at 2, L = 6 |
# | encoding | NeRF's, 4 frequencies (gDNA supp. Sec. 1.1 cites NeRF); NeRF's Eq. 4 has $\pi$ and no raw x, NeRF's and SNARF's released code drop the $\pi$ and put x first | the released code's form, section 1 |
# | skinning field | 4 x 128, hierarchical softmax | 4 x 64, hierarchical softmax |
# | batch | 8 scans x (2000 + 250) points | 4 scans x (500 + 62) points |
# | training | 45,000 steps (12 GPU hours), Adam 1e-3 | 300 + 800 steps (2 CPU cores), Adam 3e-3 |
# | bootstrapping | first epoch (gDNA too, following SNARF: supp. Sec. 1.2) | warm-up alone, 200 steps full, then a tenth |
# | candidates | all converged seeds | converged seeds, repeated roots dropped (Fast-SNARF) |
# | meshing | MISE 32 -> 256 (gDNA too: supp. Sec. 1.4) | the same (`avatarlib.meshing.mise`) |
