# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
#   course:
#     chapter: ch01
# ---

# %% [markdown]
# # Chapter 1: Linear blend skinning
#
# Every avatar in this course, gDNA's scans and AG3D's images alike, is posed by the same
# machine: a **skeleton** of 24 joints whose rotations move the surface through **linear blend
# skinning** (LBS). In this chapter you build that machine from scratch and then look at where it
# breaks, because the rest of the course is about learning what LBS cannot express.
#
# You will write five functions; each has a check cell right after it that compares your code
# with the reference on random and tricky inputs and tells you what is off.
#
# | exercise | function | points |
# |---|---|---|
# | 1 | `rodrigues`: axis-angle to rotation matrix | 2 |
# | 2 | `chain_transforms`: forward kinematics on the kinematic tree | 3 |
# | 3 | `skin`: linear blend skinning | 2 |
# | 4 | `unskin`: inverse skinning with known weights | 2 |
# | 5 | `mesh_volume`: the volume of a closed mesh | 1 |
#
# Write your code between the marked lines only.
#
# **Objectives.** After this chapter you can:
# - turn axis-angle vectors into rotations (Rodrigues' formula) and chain them down a kinematic
#   tree into bone transforms;
# - pose a mesh by linear blend skinning, and undo it when the weights are known;
# - measure, on a mesh, the two artefacts LBS is known for (volume loss at bent joints, the
#   candy-wrapper twist) and say why they happen.
#
# **Prerequisites.** Rotation matrices and homogeneous 4 x 4 transforms; PyTorch tensors,
# broadcasting and `einsum`. No earlier chapter.
#
# **Time** (an estimate): sections 1 and 2, 20 min; section 3, 25 min; sections 4 and 5, 25 min;
# sections 6 and 7, 20 min; about 1.5 h in all, plus the notebook's own running time (printed by
# its last cell).
#
# **What the exercises may not call.** Using the reference in an exercise cell scores zero for
# that exercise:
#
# - modules: `avatarlib`, `kornia`, `scipy` and `smplx` (importing them, or anything reached
#   through them), and in exercise 5 also `trimesh`;
# - functions and classes: the library's `axis_angle_to_matrix`, `forward_kinematics`, `lbs`,
#   `inverse_lbs` and `blend_transforms`, smplx's `lbs` and scipy's `Rotation`, however they are
#   imported or reached.
#
# `torch` and `numpy` are yours to use. Names you choose yourself are always fine: a variable
# `rotation` or a helper of your own called `lbs` is your code, not the reference.
#
# Every chapter runs in one of two modes. **Student mode**, the default, runs every experiment
# at its full size: a few minutes a chapter on 2 cores. **Fast mode** (`AVATAR_FAST=1` in the
# environment) shrinks every training loop and every sample to seconds; CI and the grader run
# the chapters that way, and its numbers are too small to show the trends the text describes.
# The first cell prints which mode is on. Cells tagged `experiment` build the figures and
# measurements; no exercise depends on them.

# %%
from course import course_body, setup_notebook

FAST = setup_notebook()  # CPU settings for a Jupyter kernel, before torch loads; AVATAR_FAST

import os
import time

import matplotlib.pyplot as plt
import numpy as np
import torch

from course.checks.ch01 import check
from data_synth.render import render_meshes
from data_synth.skeleton import JOINT, JOINT_NAMES, PARENTS

START = time.time()  # the notebook's running time is printed at the end
OUT = "out/ch01"
os.makedirs(OUT, exist_ok=True)
body = course_body()  # the stick figure, or your SMPL file: AVATAR_BODY_MODEL
print(
    f"{len(body.v_template)} vertices, {len(body.faces)} faces, {body.num_joints} joints, "
    f"{body.num_betas} shape parameters; fast mode: {FAST}"
)

# %% [markdown]
# ## 1. The body model and its kinematic tree
#
# The stick figure is stored exactly like SMPL: template vertices `v_template` (V, 3), shape
# directions (V, 3, K), a joint regressor (J, V) that places the joints inside the body, skinning
# weights (V, J) and the **kinematic tree**, one parent per joint. Joints are ordered so that a
# parent always comes before its children, which lets us walk the tree in one pass.

# %% tags=["experiment"]
_, rest_joints = body.shaped(torch.zeros(1, body.num_betas))
j = rest_joints[0].numpy()
fig, ax = plt.subplots(figsize=(5, 5))
for child, parent in enumerate(PARENTS):
    if parent >= 0:
        ax.plot(j[[parent, child], 0], j[[parent, child], 1], "k-", lw=2)
ax.scatter(j[:, 0], j[:, 1], c="tab:red", zorder=3)
for i in (0, 4, 7, 12, 15, 18, 20):
    ax.annotate(
        f"{i} {JOINT_NAMES[i]}", j[i, :2], fontsize=7, xytext=(4, 2), textcoords="offset points"
    )
ax.set_aspect("equal")
ax.set_title("the 24 joints of the rest pose (front view)")
plt.show()

# %% [markdown]
# ## 2. Rotations from axis-angle vectors
#
# A pose gives each joint a rotation as an **axis-angle** vector $\omega = \theta k$ (unit axis
# $k$, angle $\theta = |\omega|$). Rodrigues' formula turns it into a matrix:
#
# $$R = I + \sin\theta\, K + (1 - \cos\theta)\, K^2, \qquad
# K = \begin{pmatrix} 0 & -k_z & k_y \\ k_z & 0 & -k_x \\ -k_y & k_x & 0 \end{pmatrix}$$
#
# where $K v = k \times v$. Careful at $\theta = 0$: $k$ is undefined there, but $R = I$.
#
# **Exercise 1.** Write `rodrigues(axis_angle)`: (N, 3) -> (N, 3, 3), in the input's dtype.


# %%
# EXERCISE rodrigues
def rodrigues(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (N, 3, 3) from axis-angle vectors (N, 3)."""
    # BEGIN SOLUTION
    theta = axis_angle.norm(dim=-1, keepdim=True)  # (N, 1)
    k = axis_angle / theta.clamp_min(1e-12)  # unit axis (any at 0)
    zero = torch.zeros_like(k[:, 0])
    K = torch.stack(
        [zero, -k[:, 2], k[:, 1], k[:, 2], zero, -k[:, 0], -k[:, 1], k[:, 0], zero], dim=-1
    ).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    return eye + s * K + (1 - c) * (K @ K)
    # END SOLUTION


# %%
check("rodrigues", rodrigues)

# %% [markdown]
# ## 3. Forward kinematics
#
# Joint $j$ rotates everything below it in the tree about its rest position $J_j$. Its **world
# transform** chains the local transforms from the root (SMPL, Eq. 4):
#
# $$G_0 = \begin{bmatrix} R_0 & J_0 \\ 0 & 1 \end{bmatrix}, \qquad
# G_j = G_{p(j)} \begin{bmatrix} R_j & J_j - J_{p(j)} \\ 0 & 1 \end{bmatrix}$$
#
# so the posed joint is the translation of $G_j$. Skinning needs the transform that takes a
# *rest* point to its posed place, the **bone transform** $A_j = G_j \begin{bmatrix} I & -J_j \\
# 0 & 1 \end{bmatrix}$: first move the joint to the origin, then apply $G_j$.
#
# **Exercise 2.** Write `chain_transforms(rotations, joints, parents)`:
# rotations (B, J, 3, 3), rest joints (B, J, 3), parents (J,) with -1 at the root, returns the
# posed joints (B, J, 3) and the bone transforms (B, J, 4, 4). A loop over the joints is fine.
#
# <details><summary>Hint 1</summary>
#
# Build every joint's *local* 4 x 4 first: rotation $R_j$, translation $J_j - J_{p(j)}$ (the
# root's is $J_0$), last row $[0, 0, 0, 1]$. Then walk the joints in order, multiplying each
# local transform onto its parent's world transform.
# </details>
#
# <details><summary>Hint 2</summary>
#
# The order is $G_{p(j)} \cdot L_j$, parent on the left. The posed joint is $G_j$'s translation.
# For the bone, $G_j [I \mid -J_j]$ keeps $G_j$'s rotation and changes only its translation, to
# $t_j - R^{world}_j J_j$.
# </details>


# %%
# EXERCISE chain
def chain_transforms(rotations, joints, parents):
    """Posed joints (B, J, 3) and bone transforms A (B, J, 4, 4) of a kinematic tree."""
    # BEGIN SOLUTION
    B, J = joints.shape[:2]
    local = torch.zeros(B, J, 4, 4, dtype=joints.dtype)
    local[..., :3, :3] = rotations
    local[..., 3, 3] = 1
    local[:, 0, :3, 3] = joints[:, 0]
    local[:, 1:, :3, 3] = joints[:, 1:] - joints[:, parents[1:]]
    world = [local[:, 0]]
    for j in range(1, J):
        world.append(world[int(parents[j])] @ local[:, j])
    world = torch.stack(world, dim=1)
    bones = world.clone()
    bones[..., :3, 3] -= (world[..., :3, :3] @ joints[..., None])[..., 0]
    return world[..., :3, 3], bones
    # END SOLUTION


# %%
check("chain", chain_transforms)

# %% [markdown]
# ## 4. Linear blend skinning
#
# A vertex near the elbow should follow both the upper arm and the forearm. LBS gives each
# vertex weights $w_j \ge 0$, $\sum_j w_j = 1$, and moves it with the **blend of the bone
# transforms** (SMPL, Eq. 2):
#
# $$x' = \Big(\sum_j w_j A_j\Big) \begin{bmatrix} x \\ 1 \end{bmatrix}$$
#
# Here are the stick figure's weights, one colour per bone, blended like the transforms are.

# %% tags=["experiment"]
palette = plt.get_cmap("tab20")(np.arange(24) % 20)[:, :3]
palette[20:] = [[0.2, 0.2, 0.2], [0.6, 0.6, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]]
weight_colours = (body.weights.numpy() @ palette * 255).astype(np.uint8)
v_rest = body.v_template.numpy()
image = render_meshes(
    [(v_rest, body.faces.numpy(), weight_colours)], size=(640, 480), view=(0.3, 0.2, 1.0)
)
plt.figure(figsize=(7, 5))
plt.imshow(image)
plt.axis("off")
plt.title("skinning weights: a colour per bone, blended at the joints")
plt.show()

# %% [markdown]
# **Exercise 3.** Write `skin(points, weights, bones)`: points (B, N, 3), weights (B, N, J),
# bones (B, J, 4, 4), returns the posed points (B, N, 3). Blend first, then apply: one (3 x 4)
# matrix per point.


# %%
# EXERCISE skin
def skin(points, weights, bones):
    """Linear blend skinning: posed points (B, N, 3)."""
    # BEGIN SOLUTION
    T = torch.einsum("bnj,bjkl->bnkl", weights, bones[..., :3, :])  # (B, N, 3, 4)
    return (T[..., :3] @ points[..., None])[..., 0] + T[..., 3]
    # END SOLUTION


# %%
check("skin", skin)

# %% [markdown]
# With your three functions the body moves. A body model adds one step in front: the shape
# parameters move the template and the joints (`body.shaped`), then the pose skins it. Below,
# three shapes walk; the animation is shown below and written to `out/ch01/walk.gif`.

# %% tags=["experiment"]
from data_synth.poses import motion
from data_synth.shape_space import SHAPE_NAMES


def pose_body(betas, pose):
    """Posed vertices (B, V, 3) and joints (B, J, 3) with your functions."""
    v, joints = body.shaped(betas)
    posed_joints, bones = chain_transforms(
        rodrigues(pose.reshape(-1, 3)).reshape(*pose.shape, 3), joints, body.parents
    )
    return skin(v, body.weights.expand(len(v), -1, -1), bones), posed_joints


frames = 6 if FAST else 24
walk = torch.tensor(motion("walk", frames), dtype=torch.float32)
shapes = torch.zeros(3, body.num_betas)
shapes[1, SHAPE_NAMES.index("height")] = 2.0
shapes[2, SHAPE_NAMES.index("girth")] = 2.0
faces = body.faces.numpy()
movie = []
for t in range(frames):
    v, _ = pose_body(shapes, walk[t].expand(3, -1, -1))
    movie.append(
        render_meshes(
            [(x, faces, weight_colours) for x in v.numpy()], size=(600, 320), view=(1.0, 0.2, 0.9)
        )
    )
import imageio.v2 as imageio
from IPython.display import Image

imageio.mimsave(f"{OUT}/walk.gif", movie, duration=1000 / 8, loop=0)
print("average, tall (height +2) and broad (girth +2) bodies walking")
Image(filename=f"{OUT}/walk.gif")

# %% [markdown]
# ## 5. Inverse skinning with known weights
#
# When the weights of a point are known, skinning is an affine map with matrix
# $T = \sum_j w_j A_j$, and undoing it is one 3x3 solve: $x = R_T^{-1}(x' - t_T)$. This is
# *backward* skinning. It needs the weights of the rest point, which we do not know for a new
# posed point: chapter 2 is about that problem.
#
# **Exercise 4.** Write `unskin(posed, weights, bones)` with the shapes of `skin`, such that
# `unskin(skin(x, w, A), w, A) == x`. Invert the blended transform, not each bone.


# %%
# EXERCISE unskin
def unskin(posed, weights, bones):
    """Rest points (B, N, 3) whose skinned position is ``posed``."""
    # BEGIN SOLUTION
    T = torch.einsum("bnj,bjkl->bnkl", weights, bones[..., :3, :])
    return torch.linalg.solve(T[..., :3], (posed - T[..., 3])[..., None])[..., 0]
    # END SOLUTION


# %%
check("unskin", unskin)

# %% [markdown]
# ## 6. Where LBS breaks: volume loss at bent joints
#
# Blending matrices is not blending rotations. Halfway between a rotation by 0 and by 150
# degrees, the average matrix is no rotation at all: it shrinks space. Vertices weighted between
# two bones are pulled towards the joint, and a bent elbow or knee loses volume.
#
# To measure it we need the volume of a closed triangle mesh. By the divergence theorem it is the
# sum of the signed volumes of the tetrahedra that each face makes with the origin:
#
# $$V = \frac{1}{6} \sum_{(a, b, c)} a \cdot (b \times c)$$
#
# (faces wound counter-clockwise seen from outside).
#
# **Exercise 5.** Write `mesh_volume(vertices, faces)`: vertices (B, V, 3), faces (F, 3) integer,
# returns (B,).


# %%
# EXERCISE volume
def mesh_volume(vertices, faces):
    """Volume (B,) enclosed by closed meshes sharing ``faces``."""
    # BEGIN SOLUTION
    a, b, c = (vertices[:, faces[:, i]] for i in range(3))
    return (a * torch.linalg.cross(b, c)).sum(dim=(-1, -2)) / 6
    # END SOLUTION


# %%
check("volume", mesh_volume)

# %% [markdown]
# Now bend the left elbow and the left knee step by step and measure the body's volume. For
# comparison, the *articulated* figure that `data_synth` builds its scans from moves each body
# part rigidly, so it keeps its volume apart from the overlap at the joint: its volume change is
# what a real, incompressible arm would do.

# %% tags=["experiment"]
from data_synth.anatomy import body_primitives
from data_synth.figure import Figure
from data_synth.meshing import extract_mesh
from data_synth.sdf import Primitives

angles = np.linspace(0, 120, 4 if FAST else 9)
nude = Primitives.from_list(body_primitives())
bends = {"elbow": (JOINT["left_elbow"], 1, -1.0), "knee": (JOINT["left_knee"], 0, 1.0)}
volume_change = {}
for name, (joint, axis, sign) in bends.items():
    poses = torch.zeros(len(angles), 24, 3)
    poses[:, joint, axis] = sign * torch.tensor(np.radians(angles), dtype=torch.float32)
    v, _ = pose_body(torch.zeros(len(angles), body.num_betas), poses)
    lbs_volume = mesh_volume(v.double(), body.faces).numpy()
    rigid_volume = []
    for pose, posed in zip(poses.numpy(), v.numpy()):
        figure = Figure(nude, np.zeros(10), pose)
        fv, ff = extract_mesh(
            figure.sdf, posed.min(0) - 0.1, posed.max(0) + 0.1, 0.015 if FAST else 0.008
        )
        rigid_volume.append(mesh_volume(torch.tensor(fv)[None], torch.tensor(ff))[0].item())
    rigid_volume = np.array(rigid_volume)
    volume_change[name] = (
        1e6 * (lbs_volume - lbs_volume[0]),
        1e6 * (rigid_volume - rigid_volume[0]),
    )

fig, ax = plt.subplots(figsize=(6, 4))
for name, (lbs_dv, rigid_dv) in volume_change.items():
    ax.plot(angles, lbs_dv, "o-", label=f"{name}, LBS")
    ax.plot(angles, rigid_dv, "s--", label=f"{name}, articulated figure")
ax.set_xlabel("bend angle (degrees)")
ax.set_ylabel("volume change (cm$^3$)")
ax.legend()
ax.set_title("volume lost by bending one joint")
plt.savefig(f"{OUT}/volume_loss.png", dpi=120, bbox_inches="tight")
plt.show()
for name, (lbs_dv, rigid_dv) in volume_change.items():
    print(
        f"{name} bent {angles[-1]:.0f} degrees: LBS {lbs_dv[-1]:+.0f} cm^3, "
        f"articulated figure {rigid_dv[-1]:+.0f} cm^3"
    )

# %% [markdown]
# ## 7. The candy-wrapper twist
#
# Twisting is worse. Turn the left wrist about the forearm's axis: a vertex halfway along the
# forearm, weighted half to the elbow and half to the wrist, gets the average of a rotation by 0
# and by $\phi$ about the same axis. At $\phi = 180$ degrees that average is the projection onto
# the axis: the forearm collapses like the twisted end of a sweet wrapper. We measure the
# forearm's thickness (the mean distance of its vertices from the bone axis) along its length.

# %% tags=["experiment"]
twists = np.linspace(0, 180, 4 if FAST else 10)
poses = torch.zeros(len(twists), 24, 3)
poses[:, JOINT["left_wrist"], 0] = torch.tensor(np.radians(twists), dtype=torch.float32)
v, _ = pose_body(torch.zeros(len(twists), body.num_betas), poses)
elbow, wrist = rest_joints[0, JOINT["left_elbow"]], rest_joints[0, JOINT["left_wrist"]]
axis = (wrist - elbow) / (wrist - elbow).norm()
along = ((body.v_template - elbow) @ axis) / (wrist - elbow).norm()  # 0 at elbow, 1 at wrist
forearm = ((along > 0.05) & (along < 1.0) & (body.v_template[:, 0] > 0)).nonzero()[:, 0]
slices = torch.linspace(0.05, 1.0, 9)


def thickness(points):
    """Mean distance from the forearm axis in each slice along the forearm."""
    rel = points[forearm] - elbow
    radial = (rel - (rel @ axis)[:, None] * axis).norm(dim=-1)
    bins = torch.bucketize(along[forearm], slices)
    return torch.stack([radial[bins == i].mean() for i in range(1, len(slices))])


radius = torch.stack([thickness(x) for x in v])  # (twists, slices)
fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
centres = (slices[1:] + slices[:-1]) / 2
for i in sorted({*range(0, len(twists), max(1, len(twists) // 4)), len(twists) - 1}):
    axes[0].plot(centres, 100 * radius[i], label=f"twist {twists[i]:.0f} deg")
axes[0].set_xlabel("position along the forearm (0: elbow, 1: wrist)")
axes[0].set_ylabel("thickness (cm)")
axes[0].legend(fontsize=7)
image = render_meshes(
    [(v[-1].numpy(), faces, weight_colours)],
    size=(500, 300),
    view=(0.2, 0.4, 1.0),
    centre=(0.55, 0.46, 0.0),
    extent=0.35,
)
axes[1].imshow(image)
axes[1].axis("off")
axes[1].set_title("the left wrist twisted 180 degrees")
plt.savefig(f"{OUT}/candy_wrapper.png", dpi=120, bbox_inches="tight")
plt.show()
shrink = (radius[-1] / radius[0]).min().item()
print(
    f"at a {twists[-1]:.0f} degree twist the thinnest slice keeps {100 * shrink:.0f}% of its "
    "thickness"
)

# %% [markdown]
# ## Paper vs this course
#
# | | SMPL / SNARF / gDNA | this chapter |
# |---|---|---|
# | body model | SMPL: 6,890 vertices, learned from thousands of scans | stick figure: about 5,500 vertices, built from primitives |
# | shape space | 10 PCA components of registered scans | 10 hand-made linear components (height, girth, ...) |
# | pose correctives | 207 learned pose blend shapes reduce the artifacts above | none: the artifacts are left for you to see |
# | weights | learned with the model | distance to each bone, smoothed on the mesh |
#
# The file format is SMPL's: `python -m data_synth body` writes the stick figure as a pickle
# that the `smplx` package loads, and `avatarlib.BodyModel.from_file` reads a real SMPL file.
#
# ## Recap
#
# - A pose is one axis-angle rotation per joint; Rodrigues' formula makes each a matrix, and the
#   kinematic tree chains them into world transforms $G_j$ in one pass from the root.
# - The bone transform $A_j = G_j [I \mid -J_j]$ takes a rest point to its posed place as if it
#   belonged to bone $j$ alone; LBS blends these transforms with per-vertex weights.
# - With the weights known, LBS is undone by inverting the blended transform of each point.
# - Blending matrices is not blending rotations: bent joints lose volume and twisted limbs
#   collapse (the candy wrapper). SMPL hides this with learned pose correctives; the stick
#   figure has none, so the later chapters' learned fields see it.
#
# ## Questions (ungraded)
#
# 1. Why does `chain_transforms` need the parents to come before their children, and what would
#    you do with a tree stored in another order?
# 2. The blended transform of a vertex with weights 0.5 / 0.5 on two bones rotated by +90 and
#    -90 degrees about the same axis: what is it, and what happens to the vertex?
# 3. Rodrigues' formula has a removable singularity at $\theta = 0$. Where else in this chapter
#    could a division by a small number appear, and how would a check catch it?
# 4. Inverse skinning with known weights worked here. Why can it not work on a posed *scan*?
#
# ## References
#
# - M. Loper et al., *SMPL: A Skinned Multi-Person Linear Model*, SIGGRAPH Asia 2015
#   ([project page](https://smpl.is.tue.mpg.de/)): Sec. 3, the model (forward kinematics, the
#   bone transforms, LBS) whose format this chapter's stick figure copies.
# - X. Chen et al., *SNARF: Differentiable Forward Skinning for Animating Non-Rigid Neural
#   Implicit Shapes*, ICCV 2021 ([arXiv:2104.03953](https://arxiv.org/abs/2104.03953)): Sec. 3,
#   LBS as the forward map that chapter 2 inverts.
#
# **Where next.** LBS maps rest points to posed points. Learning an avatar from *posed* scans
# needs the opposite: for a posed point, which rest point did it come from? Backward skinning
# (exercise 4) needs weights we do not have. Chapter 2 finds the answer by root finding.

# %%
print(f"this notebook ran in {time.time() - START:.0f} s ({'fast' if FAST else 'student'} mode)")
