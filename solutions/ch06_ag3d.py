# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
#   course:
#     chapter: ch06
# ---

# %% [markdown]
# # Chapter 6: triplane volume rendering, AG3D learned from 2D images
#
# gDNA (chapters 4 and 5) learned people from 3D scans. Scans are rare and expensive;
# photographs of people are everywhere. AG3D (Dong et al. 2023) learns a generator of 3D clothed
# people from a collection of **2D images** alone, each labelled with the person's pose and the
# camera. It is a 3D-aware GAN: the generator draws a person as a field in canonical space, the
# body model's skinning poses it, a volume renderer photographs it with the real image's camera,
# and discriminators compare the photographs with real ones. Nothing is ever compared in 3D.
#
# | exercise | function | points |
# |---|---|---|
# | 1 | `sample_triplanes`: features at 3D points from three planes | 2 |
# | 2 | `composite`: the volume rendering equation, discretised | 2 |
# | 3 | `sample_pdf`: importance sampling by the inverse CDF | 2 |
# | 4 | `body_ray_bounds`: where each ray passes near the body (empty-space skipping) | 2 |
# | 5 | `render_triplane_rays`: EG3D's two-pass renderer from your four pieces (capstone) | 3 |
# | 6 | `idw_weights`: canonical skinning weights from the body model | 2 |
#
# **What the exercises may not call.** Using the reference in an exercise cell scores zero for
# that exercise:
#
# - modules: `avatarlib` (importing it, or anything reached through it);
# - functions and classes: the library's `sample_triplanes`, `composite`, `sample_pdf`,
#   `body_ray_bounds`, `VertexWeights` and `WeightGrid`, and scipy's k-d tree `cKDTree`, however
#   they are imported or reached; in the capstone also `render_rays`, `stratified_depths` and
#   `importance_depths` (the capstone calls the four pieces through its `parts` argument).
#
# `torch` (`F.grid_sample` included) and `numpy` are yours to use. Names you choose yourself
# are always fine: a variable `composite = ...` inside a helper, or a helper of your own called
# `sample_pdf`, is your code, not the reference.
#
# `AVATAR_FAST=1` runs everything fast.
#
# **Objectives.** After this chapter you can:
# - derive the discretised volume rendering equation (midpoint rule, exclusive transmittance)
#   and write it;
# - write a triplane lookup, inverse-CDF importance sampling and per-ray bounds around a body;
# - assemble EG3D's two-pass renderer from those pieces and check it against the library's;
# - explain why AG3D takes its skinning weights in canonical space, and measure what that does
#   to a skirt;
# - read a 3D-aware GAN's training curves and its closing measurement against a floor.
#
# **Prerequisites.** Chapter 2 (LBS, root finding from posed to canonical space: the deformer
# here is chapter 2's, with weights from the body model); chapter 5 (the Frechet distance, a
# GAN's losses). The maths: bilinear interpolation, the exponential of an integral, a CDF and
# its inverse, a ray-sphere intersection.
#
# **Time** (an estimate): section 1, 10 min; section 2, 20 min; section 3, 30 min; section 4,
# 30 min; section 5, 20 min; section 6 (capstone), 40 min; section 7, 20 min; section 8,
# 30 min; section 9, 20 min; about 3.7 h in all, plus the notebook's own running time in
# student mode (printed at the end).

# %%
from course import setup_notebook, world_body

FAST = setup_notebook()  # CPU settings for a Jupyter kernel, before torch loads; AVATAR_FAST

import json
import math
import os
import time
from types import SimpleNamespace

START = time.time()

import matplotlib.pyplot as plt
import numpy as np
import torch
from torch.nn import functional as F

from avatarlib import inverse_lbs, lbs
from avatarlib.ag3d.deformer import BodyDeformer
from avatarlib.ag3d.training import AG3DRecipe, train_ag3d
from avatarlib.ag3d.volume_rendering import importance_depths, render_rays, stratified_depths
from avatarlib.rasterize import pixel_rays
from course.checks.ch06 import LIBRARY_PARTS, check
from data_synth import images as collection
from data_synth.poses import walk
from data_synth.scans import subject, subject_figure
from data_synth.skeleton import DA_POSE, JOINT
from data_synth.subject import canonical_bones
from pipeline import ag3d, ag3d_measure

OUT = "out/ch06"
os.makedirs(OUT, exist_ok=True)
PEOPLE = 4 if FAST else 16  # people per measurement in this notebook
body = world_body()  # the stick figure: the world's scans and pictures are made of it
torch.manual_seed(0)
print(f"fast mode: {FAST}")


def show(images, titles=None, size=1.8, normals=False):
    """Images (B, 3, H, W) in a row; normal maps are drawn as (n + 1) / 2."""
    fig, axes = plt.subplots(
        1, len(images), figsize=(size * len(images), size * 1.15), squeeze=False
    )
    for k, (ax, im) in enumerate(zip(axes[0], images)):
        im = im.permute(1, 2, 0)
        ax.imshow(((im * 0.5 + 0.5) if normals else im).clamp(0, 1).numpy())
        ax.axis("off")
        if titles:
            ax.set_title(titles[k], fontsize=8)
    plt.show()


# %% [markdown]
# ## 1. The image collection
#
# `data_synth.images` photographs the world's clothed people in their scan poses: an RGB image
# (each garment its colour, lit from the camera), a mask and a normal map, with the pose, body
# shape and camera as labels. Like fashion photographs, the cameras look mostly at the front:
# 80% of the azimuths come from a von Mises distribution around the front (about 30 degrees of
# spread), the rest are uniform. The models below learn from 256 people x 4 photographs, at
# 64 x 64 (their raw renders are 32 x 32, super-resolved by two).

# %% tags=["experiment"]
data = ag3d.image_data(PEOPLE)
show(data.rgb[:8], [f"person {i // 4}" for i in range(8)])
show(data.normals[:8], normals=True)
angles = collection.sample_cameras(np.random.default_rng(0), 20000)
plt.figure(figsize=(4, 2.2))
plt.hist(np.degrees(angles[:, 0]), bins=72)
plt.xlabel("camera azimuth (degrees, 0 = front)")
plt.ylabel("count")
plt.title("the collection's cameras")
plt.show()
print(
    f"cameras within 45 degrees of the front: {np.mean(np.abs(angles[:, 0]) < np.pi / 4):.0%},"
    f" within 45 degrees of the back: {np.mean(np.abs(angles[:, 0]) > 3 * np.pi / 4):.0%}"
)

# %% [markdown]
# ## 2. Triplanes
#
# A 3D feature volume of side R costs R^3 C numbers; EG3D's **triplane** stores three
# axis-aligned planes instead, 3 R^2 C, which a 2D convolutional generator can produce. A point
# is projected onto each plane, each plane is read by bilinear interpolation, and the three
# features are combined; a small MLP decodes the result:
#
# $$f(x) = \tfrac{1}{3}\left(F_{xy}(x, y) + F_{xz}(x, z) + F_{zy}(z, y)\right)$$
#
# Two details matter. The third plane is (z, y): EG3D's released code reads (z, x) there, a bug
# its authors kept for reproducibility (EG3D issue #67); AG3D fixed it. And EG3D's code
# **averages** the planes where most write-ups say "sum". Coordinates are scaled by 2 / box into
# `grid_sample`'s [-1, 1]; the first coordinate of each pair indexes the plane's width.
#
# The projection, drawn: a point x in the cube (black) and its three feet on the planes, each
# plane drawn on the face of the cube it is read from.

# %% tags=["experiment"]
point = np.array([0.55, 0.6, 0.45])  # (x, y, z) in a unit cube, y up
fig = plt.figure(figsize=(3.6, 3.4))
ax = fig.add_subplot(projection="3d")
show3d = lambda p: (p[..., 0], p[..., 2], p[..., 1])  # matplotlib's vertical axis is our y
square = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]])
faces = {  # plane: the axis it holds at 0, its two coordinates, colour
    "(x, y)": (2, (0, 1), "tab:blue"),
    "(x, z)": (1, (0, 2), "tab:orange"),
    "(z, y)": (0, (2, 1), "tab:green"),
}
for name, (held, (i, j), colour) in faces.items():
    corners = np.zeros((5, 3))
    corners[:, i], corners[:, j] = square[:, 0], square[:, 1]
    ax.plot(*show3d(corners), color=colour, lw=1)
    foot = point.copy()
    foot[held] = 0.0
    ax.plot(*show3d(np.stack([point, foot])), "--", color=colour, lw=1)
    ax.scatter(*show3d(foot), color=colour, s=20)
    ax.text(*show3d(foot + 0.05), f"F{name}", color=colour, fontsize=8)
ax.scatter(*show3d(point), color="k", s=25)
ax.text(*show3d(point + 0.06), "x", fontsize=9)
ax.set_xlabel("x")
ax.set_ylabel("z")
ax.set_zlabel("y")
ax.view_init(elev=20, azim=-60)
ax.set_title("f(x): the mean of the three lookups", fontsize=9)
plt.show()

# %% [markdown]
# **Exercise 1.** Write `sample_triplanes(planes, x, box)`: planes (B, 3, C, R, R), points
# (B, N, 3) in the cube of side `box` around the origin -> mean features (B, N, C). Use
# `F.grid_sample` with `mode="bilinear"`, `padding_mode="zeros"`, `align_corners=False`.


# %%
# EXERCISE triplanes
def sample_triplanes(planes, x, box):
    """Mean bilinear features (B, N, C) of planes (B, 3, C, R, R) at points x (B, N, 3)."""
    # BEGIN SOLUTION
    B, _, C, R, _ = planes.shape
    pairs = ((0, 1), (0, 2), (2, 1))
    grid = torch.stack([x[..., list(p)] for p in pairs], 1) * (2 / box)  # (B, 3, N, 2)
    out = F.grid_sample(
        planes.reshape(B * 3, C, R, R),
        grid.reshape(B * 3, 1, -1, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=False,
    )
    return out.view(B, 3, C, -1).mean(1).transpose(1, 2)
    # END SOLUTION


# %%
check("triplanes", sample_triplanes)

# %% [markdown]
# The shipped generator's planes for one new person (the first three of 16 channels as RGB),
# and the person they hold. The body's canonical Da-pose is visible in the front plane (x, y);
# the side plane (z, y) holds the body's depth profile.

# %% tags=["experiment"]
model, history = ag3d.load("normal")
with torch.no_grad():
    planes, w = model.generator(
        torch.randn(1, model.config.latent_dim, generator=torch.Generator().manual_seed(3))
    )
fig, axes = plt.subplots(1, 3, figsize=(7, 2.6))
for ax, plane, name in zip(axes, planes[0], ("(x, y)", "(x, z)", "(z, y)")):
    rgb = plane[:3].permute(1, 2, 0)
    ax.imshow(((rgb - rgb.min()) / (rgb.max() - rgb.min())).numpy(), origin="lower")
    ax.set_title(f"plane {name}", fontsize=9)
    ax.axis("off")
plt.show()

# %% [markdown]
# ## 3. The volume rendering equation, discretised
#
# Along a camera ray x(t) = o + t d through a field of density sigma and colour c, the colour
# the camera sees is (NeRF)
#
# $$C = \int T(t)\, \sigma(t)\, c(t)\, dt + T(t_f) c_{bg}, \qquad
#   T(t) = \exp\left(-\int_{t_n}^{t} \sigma(s)\, ds\right).$$
#
# T is the transmittance, the chance that light travels from t to the camera unblocked. With
# sorted samples t_1 < ... < t_N, EG3D composites the N - 1 intervals by the midpoint rule:
# interval i has length delta_i = t_{i+1} - t_i, density and colour the means of its two ends,
#
# $$\alpha_i = 1 - e^{-\bar\sigma_i \delta_i}, \quad T_i = \prod_{j<i} (1 - \alpha_j), \quad
#   w_i = T_i \alpha_i, \quad C = \sum_i w_i \bar c_i + \Big(1 - \sum_i w_i\Big) c_{bg}.$$
#
# The transmittance is *exclusive* (T_1 = 1), so the weights are non-negative and sum to the
# opacity, at most one. AG3D's background is white, c_bg = 1 in every channel. In AG3D the
# density comes from a signed distance d (positive inside): sigma = sigmoid(d / beta) / beta,
# with beta learned; a small beta is a sharp surface.
#
# **Exercise 2.** Write `composite(depths, density, values, white_background)`: depths (R, N)
# sorted, density (R, N) >= 0, values (R, N, C) -> (colour (R, C), opacity (R,), weights
# (R, N - 1)). With `white_background=True` the colour is C above with c_bg = 1; with
# `white_background=False` it is $\sum_i w_i \bar c_i$ alone (a black background, c_bg = 0:
# nothing is added), which is what the coarse pass of section 6 uses, since only its weights
# matter. The opacity and the weights are the same in both cases.


# %%
# EXERCISE composite
def composite(depths, density, values, white_background):
    """Midpoint-rule compositing with exclusive transmittance; see the text."""
    # BEGIN SOLUTION
    delta = depths[:, 1:] - depths[:, :-1]
    sigma = (density[:, 1:] + density[:, :-1]) / 2
    colour = (values[:, 1:] + values[:, :-1]) / 2
    alpha = 1 - torch.exp(-sigma * delta)
    transmittance = torch.cumprod(
        torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], 1), 1
    )
    weights = transmittance * alpha
    opacity = weights.sum(1)
    out = (weights[..., None] * colour).sum(1)
    if white_background:
        out = out + (1 - opacity)[:, None]
    return out, opacity, weights
    # END SOLUTION


# %%
check("composite", composite)

# %% [markdown]
# A slab of constant density sigma and thickness d lets exp(-sigma d) of the light through. The
# composited transmittance against that curve, for two sample counts: with 16 samples over
# 1.5 m the slab's faces fall between samples, and the curve comes out in steps of a sample
# spacing (the midpoint rule counts each face's interval at half density).

# %% tags=["experiment"]
thickness = torch.linspace(0.02, 1.0, 50, dtype=torch.float64)
fig, ax = plt.subplots(figsize=(4.2, 2.6))
for n in (16, 256):
    t = torch.linspace(0, 1.5, n, dtype=torch.float64).expand(50, n)
    density = torch.where((t > 0.25) & (t < 0.25 + thickness[:, None]), 4.0, 0.0)
    _, opacity, _ = composite(
        t, density.double(), torch.zeros(50, n, 1, dtype=torch.float64), False
    )
    ax.plot(thickness, 1 - opacity, ".", label=f"{n} samples")
ax.plot(thickness, torch.exp(-4 * thickness), "k-", lw=1, label="exp(-sigma d)")
ax.set_xlabel("slab thickness d (sigma = 4)")
ax.set_ylabel("transmittance")
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# ## 4. Importance sampling
#
# Most of a ray is empty; the weights of a first, coarse pass show where the surface is. EG3D
# draws a second set of depths from those weights (smoothed: max-pool, average-pool, + 0.01), by
# inverting their cumulative distribution: if the interval [b_k, b_{k+1}] carries probability
# p_k, a uniform u falls in the interval where the CDF passes it, and lands inside by linear
# interpolation. Both sets, sorted together, are composited; the network is evaluated once per
# sample.
#
# **Exercise 3.** Write `sample_pdf(bins, weights, u)`: bin edges (R, M + 1), weights (R, M)
# >= 0, uniforms u (R, n) in [0, 1) -> depths (R, n) with the piecewise-constant density
# proportional to the weights. The weights need not sum to one (add 1e-5 to each before
# normalising, as the library does, so that all-zero weights give a uniform density).
#
# <details><summary>Hint 1</summary>
# Normalise the weights to a pdf (each row sums to one), then cumulate it into a CDF of M + 1
# values that starts at 0 and ends at 1 (set the last to exactly 1: rounding).
# </details>
#
# <details><summary>Hint 2</summary>
# <code>torch.searchsorted(cdf, u, right=True)</code> gives, for each u, the index k of the first
# CDF value above it: u lies in interval k - 1, between cdf[k - 1] and cdf[k] (clamp k to
# 1 .. M so that u = 0 and u near 1 stay inside). <code>gather</code> reads those two CDF values
# and the two bin edges along each row.
# </details>
#
# <details><summary>Hint 3</summary>
# Inside the interval the CDF is linear: the depth is b0 + (u - c0) / (c1 - c0) (b1 - b0);
# clamp c1 - c0 away from zero, for intervals of zero weight.
# </details>


# %%
# EXERCISE sample_pdf
def sample_pdf(bins, weights, u):
    """Inverse-CDF samples (R, n) of the piecewise-constant density ``weights`` on ``bins``."""
    # BEGIN SOLUTION
    pdf = (weights + 1e-5) / (weights + 1e-5).sum(1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, 1)], 1)
    cdf[:, -1] = 1.0
    k = torch.searchsorted(cdf, u.contiguous(), right=True).clamp(1, cdf.shape[1] - 1)
    c0, c1 = cdf.gather(1, k - 1), cdf.gather(1, k)
    b0, b1 = bins.gather(1, k - 1), bins.gather(1, k)
    return b0 + (u - c0) / (c1 - c0).clamp_min(1e-8) * (b1 - b0)
    # END SOLUTION


# %%
check("sample_pdf", sample_pdf)

# %% [markdown]
# One ray through the belly of a person drawn by the shipped model: the coarse pass's weights,
# and where the library's `importance_depths` puts 36 fine samples (the surface the ray meets
# first holds almost all the weight; EG3D's + 0.01 keeps a few samples everywhere).

# %% tags=["experiment"]
cam = collection.world_to_camera(0.0, 0.0)
R_, t_ = cam[:3, :3], cam[:3, 3]
origin = -R_.T @ t_
bones = data.bones[:1]
_, rest_body = ag3d.canonical_body()
belly = bones[0, 0] @ torch.cat(
    [rest_body.joints[0, 0] + torch.tensor([0.0, 0.1, 0.0]), torch.ones(1)]
)  # above the posed pelvis
direction = F.normalize(belly[:3] - origin, dim=0)
near, far = torch.tensor([collection.DISTANCE - 0.6]), torch.tensor([collection.DISTANCE + 0.6])
t0 = stratified_depths(near, far, 36, torch.Generator().manual_seed(0))
with torch.no_grad():
    x = origin + t0[0, :, None] * direction
    sdf, _, _, _ = model.posed_field(planes, bones, x)
    weights = composite(t0, model.density(sdf)[None], torch.zeros(1, 36, 1), False)[2]
t1 = importance_depths(t0, weights, 36, torch.Generator().manual_seed(1))
fig, ax = plt.subplots(figsize=(5, 2.4))
ax.bar(
    (t0[0, 1:] + t0[0, :-1]) / 2,
    weights[0],
    width=(t0[0, 1:] - t0[0, :-1]),
    alpha=0.5,
    label="coarse weights",
)
ax.plot(t1[0], np.full(36, -0.05), "r|", ms=12, label="fine samples")
ax.set_xlabel("depth along the ray (m)")
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# ## 5. Empty-space skipping
#
# A 32 x 32 image with 24 + 24 samples per ray is 49 152 points, each a trip through the
# deformer's root finding and the decoder. Most are in empty space. AG3D evaluates a point only
# if it lies within 0.15 m of one of every tenth SMPL vertex (AG3D supp. Sec. 1.1; its released
# code uses 0.12 m), and so does this course; the rest are given zero density without a network
# call. This course also bounds each ray to the stretch where it passes that close to the body,
# so that the samples are spent where the body is (AG3D's released code samples a fixed depth
# slab around the body's plane).
#
# For a ray o + t d and a sphere of radius r around p: with s = d . (p - o) the depth of p along
# the ray and q^2 = |p - o|^2 - s^2 its squared distance from the ray, the ray crosses the sphere
# where q < r, from s - sqrt(r^2 - q^2) to s + sqrt(r^2 - q^2).
#
# **Exercise 4.** Write `body_ray_bounds(origin, directions, points, radius)`: origin (3,),
# unit directions (R, 3), sphere centres (S, 3) -> (near (R,), far (R,), hit (R,) bool): the
# first entry into and last exit from the union of the spheres, counting only the part of each
# ray in front of the camera (t > 0; near = 0 if the camera is inside a sphere), and
# near = far = 0 where a ray misses every sphere.


# %%
# EXERCISE ray_bounds
def body_ray_bounds(origin, directions, points, radius):
    """(near, far, hit) of rays against the union of spheres around points."""
    # BEGIN SOLUTION
    rel = points - origin
    s = directions @ rel.T  # (R, S)
    q2 = rel.square().sum(-1) - s.square()
    half = (radius**2 - q2).clamp_min(0).sqrt()
    crossed = (q2 < radius**2) & (s + half > 0)
    inf = torch.tensor(float("inf"), dtype=s.dtype)
    near = torch.where(crossed, s - half, inf).amin(1)
    far = torch.where(crossed, s + half, -inf).amax(1)
    hit = crossed.any(1)
    zero = torch.zeros_like(near)
    return torch.where(hit, near, zero).clamp_min(0), torch.where(hit, far, zero), hit
    # END SOLUTION


# %%
check("ray_bounds", body_ray_bounds)

# %% [markdown]
# What skipping saves on the shipped model, for four people from the collection's cameras: the
# plain renderer (one sphere around the whole body, every sample evaluated), skipping alone
# (the same samples: only which points are evaluated differs) and skipping with the body's
# ray bounds.

# %% tags=["experiment"]
skip = ag3d_measure.skipping(model, data, count=2 if FAST else 4)
print("| renderer | evaluations / image | rays / s | PSNR against plain (dB) |")
print("|---|---|---|---|")
for name, row in skip.items():
    print(
        f"| {name} | {row['evaluations']:.0f} | {row['rays_per_second']:.0f} | {row['psnr']:.1f} |"
    )
fewer = skip["plain"]["evaluations"] / skip["skipping"]["evaluations"]
faster = skip["skipping"]["rays_per_second"] / skip["plain"]["rays_per_second"]
print(f"skipping evaluates {fewer:.1f} times fewer points, {faster:.1f} times the rays per second")
# where the pictures differ: one person, plain and skipping, the same samples
with torch.no_grad():
    z1 = torch.randn(1, model.config.latent_dim, generator=torch.Generator().manual_seed(0))
    planes1, w1 = model.generator(z1)
    haze = {
        name: model.render(
            planes1,
            w1,
            data.bones[:1],
            data.cameras[:1],
            skip=flag,
            bounds="sphere",
            generator=torch.Generator().manual_seed(0),
        ).opacity[0]
        for name, flag in (("plain", False), ("skipping", True))
    }
hazy = (haze["plain"] > 0.1) & (haze["skipping"] < 0.01)
print(
    f"one person: {int(hazy.sum())} of {hazy.numel()} pixels have opacity above 0.1 in the plain "
    f"image and below 0.01 with skipping; total opacity {float(haze['plain'].sum()):.0f} "
    f"(plain) against {float(haze['skipping'].sum()):.0f} (skipping)"
)
if not FAST:  # the trends the text states
    assert fewer > 3 and faster > 1.5, "skipping no longer saves most of the work"
    assert hazy.sum() > 0 and haze["plain"].sum() > haze["skipping"].sum(), "no haze any more"
    assert (
        skip["skipping"]["evaluations"]
        < skip["skipping + body bounds"]["evaluations"]
        < skip["plain"]["evaluations"]
    ), "the body's bounds no longer sit between skipping and the plain renderer"

# %% [markdown]
# Skipping alone evaluates several times fewer points and renders several times the rays per
# second. It also changes the picture (its PSNR against the plain renderer is low): with every
# sample evaluated, the plain renderer finds a faint haze away from the body, pixels with
# some opacity where skipping's image has none. The model was trained with skipping on, so
# nothing ever taught its field to be empty there: skipping is part of the model, not only a
# speed-up. The body's ray bounds spend more evaluations than skipping alone (the samples now
# fall on the body rather than in the empty sphere) for a sharper picture of the same field.

# %% [markdown]
# ## 6. The renderer, assembled (capstone)
#
# The four pieces make EG3D's renderer (`avatarlib.ag3d.volume_rendering.render_rays`, the one the
# model of section 8 uses). For the rays of one person's triplane field:
#
# 1. **bounds**: `near, far` from `body_ray_bounds` around the body's points (a ray that misses
#    has near = far = 0: all its samples sit at one depth, every interval has length zero, and
#    it comes out empty and white with no special case);
# 2. **coarse depths**, stratified: $t_k = \mathrm{near} + (k + u_k)\,(\mathrm{far} -
#    \mathrm{near}) / (n_c - 1)$ for $k = 0, \dots, n_c - 1$, $u_k$ uniform in [0, 1) (EG3D's
#    jitter; the last depth may pass `far` by up to a step);
# 3. **evaluate**: the points o + t d, their triplane features (`sample_triplanes`, all points
#    of all rays as one batch of one person), then `decoder(features, points)` -> density and
#    colour;
# 4. **fine depths**: composite the coarse samples (on black: only their weights are used), blur
#    the weights as EG3D does (a max-pool of 2 with padding 1, then an average-pool of 2, both of
#    stride 1, then + 0.01) and draw `fine` depths from them with `sample_pdf`, the coarse depths
#    being the bin edges;
# 5. **merge**: evaluate the fine samples, sort both sets together by depth (densities and
#    colours reordered alike) and composite on white;
# 6. **depth map**: the weights' mean interval midpoint, $\sum_i w_i m_i / \text{opacity}$ with
#    $m_i = (t_i + t_{i+1}) / 2$, and the ray's last depth where the opacity is below 1e-8.
#
# **Exercise 5 (capstone).** Write `render_triplane_rays(planes, decoder, box, origin,
# directions, body_points, radius, coarse, fine, generator, parts)`: planes (1, 3, C, R, R) in
# the cube of side `box`; `decoder(features (M, C), points (M, 3))` -> (density (M,), colour
# (M, K)); origin (3,), unit directions (R, 3), body points (S, 3), the skipping `radius`;
# `coarse` and `fine` samples per ray -> (colour (R, K) on white, opacity (R,), depth (R,)).
# Call the pieces through `parts` (`parts.sample_triplanes`, `parts.composite`,
# `parts.sample_pdf`, `parts.body_ray_bounds`, in your exercises' signatures): the check passes
# the library's, and the experiment below passes yours. So that the check can reproduce the
# library's render exactly, draw the jitter first, as `torch.rand(R, coarse,
# generator=generator, dtype=near.dtype)`, then the fine pass's uniforms, `torch.rand(R, fine,
# generator=generator, dtype=near.dtype)`.
#
# <details><summary>Hint 1</summary>
# Write a helper inside the function, <code>evaluate(t)</code>: depths (R, n) -> density (R, n)
# and colour (R, n, K). It makes the points (R, n, 3) by broadcasting, flattens them to
# (1, R n, 3) for <code>parts.sample_triplanes</code>, calls the decoder on the (R n, C)
# features and the (R n, 3) points, and reshapes back. Both passes use it.
# </details>
#
# <details><summary>Hint 2</summary>
# The coarse weights are (R, coarse - 1), one per interval. <code>F.max_pool1d</code> and
# <code>F.avg_pool1d</code> want a channel dimension: (R, 1, coarse - 1); the max-pool (kernel 2,
# stride 1, padding 1) gives coarse values, the average-pool (kernel 2, stride 1) brings them
# back to coarse - 1, one per interval again, which is what <code>sample_pdf(t0, w, u)</code>
# needs with the coarse depths as edges.
# </details>
#
# <details><summary>Hint 3</summary>
# <code>t, order = torch.cat([t0, t1], 1).sort(1)</code> sorts the depths; the densities need
# <code>.gather(1, order)</code> and the colours the same indices expanded over their last
# dimension. Then <code>parts.composite(t, density, colour, True)</code> gives the colour, the
# opacity and the weights the depth map needs.
# </details>


# %%
# EXERCISE capstone
def render_triplane_rays(
    planes, decoder, box, origin, directions, body_points, radius, coarse, fine, generator, parts
):
    """(colour (R, K), opacity (R,), depth (R,)) of rays through one triplane field."""
    # BEGIN SOLUTION
    near, far, _ = parts.body_ray_bounds(origin, directions, body_points, radius)
    R = len(directions)

    def evaluate(t):  # depths (R, n) -> density (R, n), colour (R, n, K)
        x = origin + t[..., None] * directions[:, None]  # (R, n, 3)
        features = parts.sample_triplanes(planes, x.reshape(1, -1, 3), box)[0]
        density, colour = decoder(features, x.reshape(-1, 3))
        return density.view(t.shape), colour.view(*t.shape, -1)

    jitter = torch.rand(R, coarse, generator=generator, dtype=near.dtype)
    step = (far - near) / (coarse - 1)
    t0 = near[:, None] + (torch.arange(coarse, dtype=near.dtype) + jitter) * step[:, None]
    d0, c0 = evaluate(t0)
    w = parts.composite(t0, d0, c0, False)[2]
    w = F.max_pool1d(w[:, None], 2, 1, padding=1)
    w = F.avg_pool1d(w, 2, 1)[:, 0] + 0.01
    u = torch.rand(R, fine, generator=generator, dtype=near.dtype)
    t1 = parts.sample_pdf(t0, w, u)
    d1, c1 = evaluate(t1)
    t, order = torch.cat([t0, t1], 1).sort(1)
    density = torch.cat([d0, d1], 1).gather(1, order)
    colour = torch.cat([c0, c1], 1).gather(1, order[..., None].expand(-1, -1, c0.shape[-1]))
    values, opacity, weights = parts.composite(t, density, colour, True)
    mid = (t[:, 1:] + t[:, :-1]) / 2
    depth = torch.where(opacity > 1e-8, (weights * mid).sum(1) / opacity.clamp_min(1e-8), t[:, -1])
    return values, opacity, depth
    # END SOLUTION


# %%
check("capstone", render_triplane_rays)

# %% [markdown]
# Your renderer on your own pieces, beside the same renderer on the library's: the shipped
# generator's person of section 2 in its canonical pose, seen from the front (colour and depth;
# the density is the model's, the body's distance plus the learned residual, without the
# deformer of section 7). Where every exercise of this chapter passes, the two agree to
# rounding, and the difference printed is tiny.

# %% tags=["experiment"]
cfg = model.config
_, rest_body = ag3d.canonical_body()
centre = model.centre  # the planes' cube is centred on the canonical body


def canonical_decoder(features, x):  # triplane features, points in the cube's frame
    raw, rgb = model.decoder(features)
    bound = torch.where(raw > 0, cfg.bound, cfg.inward)
    sdf = model.prior(x + centre) + bound * torch.tanh(raw / bound)
    return model.density(sdf), rgb[:, :3]


front = collection.world_to_camera(0.0, 0.0)
rays = pixel_rays(cfg.resolution, cfg.focal).reshape(-1, 3) @ front[:3, :3]
eye = -front[:3, :3].T @ front[:3, 3] - centre
mine = SimpleNamespace(
    sample_triplanes=sample_triplanes,
    composite=composite,
    sample_pdf=sample_pdf,
    body_ray_bounds=body_ray_bounds,
)
renders = {}
tic = time.perf_counter()
for name, parts in (("your pieces", mine), ("the library's pieces", LIBRARY_PARTS)):
    with torch.no_grad():
        rgb, alpha, depth = render_triplane_rays(
            planes,
            canonical_decoder,
            cfg.box,
            eye,
            rays,
            rest_body.vertices[0, ::10] - centre,
            cfg.threshold,
            cfg.coarse,
            cfg.fine,
            torch.Generator().manual_seed(0),
            parts,
        )
    renders[name] = (rgb, alpha, depth)
print(f"two renders of {len(rays)} rays in {time.perf_counter() - tic:.1f} s")
side = cfg.resolution
fig, axes = plt.subplots(1, 4, figsize=(7.2, 2.2))
for k, (name, (rgb, alpha, depth)) in enumerate(renders.items()):
    axes[2 * k].imshow(rgb.view(side, side, 3).clamp(0, 1).numpy())
    axes[2 * k].set_title(f"{name}: colour", fontsize=7)
    shown = torch.where(alpha > 0.5, depth, torch.nan).view(side, side)
    axes[2 * k + 1].imshow(shown.numpy(), cmap="viridis")
    axes[2 * k + 1].set_title("depth", fontsize=7)
for ax in axes:
    ax.axis("off")
plt.show()
(a_rgb, a_alpha, _), (b_rgb, b_alpha, _) = renders.values()
print(
    f"largest difference: colour {float((a_rgb - b_rgb).abs().max()):.2e}, "
    f"opacity {float((a_alpha - b_alpha).abs().max()):.2e}"
)

# %% [markdown]
# ## 7. Skinning weights from the body model, and a skirt
#
# gDNA learned a canonical skinning field from scans. AG3D has no scans and takes the weights
# from the body model: a canonical point gets the inverse-distance average of the weights of its
# k = 10 nearest body vertices,
#
# $$w(x) = \frac{\sum_i w_i / \lVert x - v_i \rVert}{\sum_i 1 / \lVert x - v_i \rVert},$$
#
# stored on a voxel grid once (AG3D: 16 x 64 x 64), so that chapter 2's root finding reads it
# with one trilinear lookup. The weights live in **canonical** space: a skirt's point takes the
# weights of the canonical body near it, and is found in posed space by root finding.
# The cheap alternative (AG3D's disabled `smpl_nn` route) takes weights in **posed** space from
# the nearest posed vertices and inverts LBS with them; between the legs of a walking person
# the nearest vertices belong to the other leg, and the skirt tears.
#
# **Exercise 6.** Write `idw_weights(x, vertices, weights, k)`: points (N, 3), vertices (V, 3),
# their weights (V, J) -> (N, J), the inverse-distance average over the k nearest vertices
# (clamp distances at 1e-9).


# %%
# EXERCISE idw
def idw_weights(x, vertices, weights, k):
    """Inverse-distance weights (N, J) of the k nearest vertices."""
    # BEGIN SOLUTION
    d, idx = torch.cdist(x, vertices).topk(k, largest=False)
    inv = 1 / d.clamp_min(1e-9)
    return (inv[..., None] * weights[idx]).sum(1) / inv.sum(1, keepdim=True)
    # END SOLUTION


# %%
check("idw", idw_weights)

# %% [markdown]
# The skirt. Person 0 of the world wears one; in chapter 5 (section 2) LBS of the coarse model's
# mesh of this person folded the skirt between the legs. Here its exact canonical shape (Da-pose) is
# posed in a long stride in two ways: (a) canonical weights, the posed point found by root finding
# (AG3D); (b) the weights of the nearest posed body vertex, inverted by inverse LBS (nearest
# neighbours in posed space). Each is drawn as a silhouette from the side (volume rendered) and as
# the occupancy of the body's middle plane (x = 0, between the legs), and scored by IoU against the
# exact posed person.

# %% tags=["experiment"]
who = subject(0, 0)
betas = torch.tensor([who.betas], dtype=torch.float32)
stride = walk(0.25)
stride[[JOINT["left_hip"], JOINT["right_hip"]], 0] *= 1.6  # a long step
pose = torch.as_tensor(stride[None], dtype=torch.float32)
rest = body(betas, torch.as_tensor(DA_POSE[None], dtype=torch.float32))
bones_s, _ = canonical_bones(body, betas, pose)  # from the Da-pose body to the posed one
deformer = BodyDeformer(rest.vertices[0], body.weights)
canonical_figure = subject_figure(who, DA_POSE)
posed_figure = subject_figure(who, pose[0].numpy())
posed_body = lbs(rest.vertices, body.weights, bones_s)[0]


def deepest(x):  # (a) canonical weights, root finding
    corr = deformer.canonical(x[None], bones_s)
    sdf = canonical_figure.sdf(corr.points[0].reshape(-1, 3)).view(corr.valid[0].shape)
    return torch.where(corr.valid[0], sdf, torch.full_like(sdf, 1.0)).amin(1)


def nearest_posed(x):  # (b) the nearest posed vertex's weights
    nearest = torch.cat([torch.cdist(c, posed_body).argmin(1) for c in x.split(8192)])
    return canonical_figure.sdf(inverse_lbs(x[None], body.weights[nearest][None], bones_s)[0])


routes = {
    "exact posed person": posed_figure.sdf,
    "(a) canonical weights": deepest,
    "(b) nearest posed vertex": nearest_posed,
}
res = 32 if FAST else 64
camera = collection.world_to_camera(math.pi / 2, 0.0)
R_, t_ = camera[:3, :3], camera[:3, 3]
origin = -R_.T @ t_
dirs = pixel_rays(res, 2.0 * res).reshape(-1, 3) @ R_  # the collection's field of view
near, far, hit = body_ray_bounds(origin, dirs, deformer.posed_vertices(bones_s)[0], 0.25)
density = lambda d: torch.sigmoid(-d / 0.005) / 0.005  # (figure: negative inside)
n = 48 if FAST else 96
yy, zz = torch.meshgrid(torch.linspace(0.0, -1.0, n), torch.linspace(-0.6, 0.6, n), indexing="ij")
plane = torch.stack([torch.zeros_like(yy), yy, zz], -1).reshape(-1, 3)
pictures = {}
for name, sdf_of in routes.items():
    out = render_rays(
        lambda x: (density(sdf_of(x)), torch.zeros(len(x), 1)),
        origin.expand(int(hit.sum()), 3),
        dirs[hit],
        near[hit],
        far[hit],
        48,
        48,
        generator=torch.Generator().manual_seed(0),
    )
    silhouette = torch.zeros(res * res)
    silhouette[hit] = out.composite.opacity
    pictures[name] = (silhouette.view(res, res) > 0.5, (sdf_of(plane) < 0).view(n, n))
truth = pictures["exact posed person"]
iou = lambda a, b: float((a & b).sum() / (a | b).sum())
fig, axes = plt.subplots(2, 3, figsize=(7, 4.8))
skirt_iou = {}
for k, (name, (sil, cut)) in enumerate(pictures.items()):
    skirt_iou[name] = (iou(sil, truth[0]), iou(cut, truth[1]))
    scores = f"IoU {skirt_iou[name][0]:.3f} / {skirt_iou[name][1]:.3f}"
    print(f"{name}: silhouette and middle-plane {scores}")
    axes[0, k].imshow(sil.numpy(), cmap="gray_r")
    axes[0, k].set_title(f"{name}\n{scores}", fontsize=7)
    axes[1, k].imshow(cut.numpy(), cmap="gray_r")
    for ax in axes[:, k]:
        ax.axis("off")
plt.show()
if not FAST:  # the text's claim: the two routes score about the same
    (sil_a, cut_a), (sil_b, cut_b) = (
        skirt_iou["(a) canonical weights"],
        skirt_iou["(b) nearest posed vertex"],
    )
    assert abs(sil_a - sil_b) < 0.03 and abs(cut_a - cut_b) < 0.05, skirt_iou

# %% [markdown]
# Both skinned versions carry the hem with the swinging legs: a skirt point takes the weights of
# the body near it in either space, the whole of the thigh's motion. The world's skirt hangs
# from the pelvis and its hem takes half of it (`data_synth.identity.SKIRT_FOLLOW`), the two
# halves of the skirt following their own thighs and its middle staying put, which no weights
# taken from the body reproduce: both routes split the skirt between the legs (the V in the
# middle plane). Both score about the same on both IoUs (printed above). They differ in
# *continuity*: (b)'s outline is jagged where the nearest posed vertex switches from one leg to
# the other, tearing the skirt along the seam; (a)'s weights vary smoothly in canonical space,
# so its skirt stretches instead. A smooth deformation is what a generator can correct with its
# residual; a tear that moves with every pose is not.

# %% [markdown]
# ## 8. The 3D-aware GAN
#
# The whole model (`avatarlib.ag3d.model`), at CPU size:
#
# - **generator**: z (64) -> mapping -> w -> a StyleGAN2 synthesis network (modulated 3 x 3
#   convolutions from a 4 x 4 constant) -> 3 planes x 16 channels x 64 x 64;
# - **field**: triplane features -> decoder (16 -> 64 -> 1 + 16); the signed distance is the
#   body model's (precomputed on a grid) plus a bounded residual (`AG3DConfig.bound` outward
#   for clothes and hair, `AG3DConfig.inward` inward: the training cell prints both), and 16
#   colour features, RGB first;
# - **deformer**: section 7's canonical weights, root finding from three seeds;
# - **renderer**: sections 3-6's, 24 + 24 samples per ray, 32 x 32 rays; normals from the
#   distance's gradient, skinned (M^-T n) and composited like colours;
# - **super-resolution**: two modulated blocks, 32 x 32 features -> 64 x 64 RGB;
# - **discriminators**, conditioned on camera, pose and body shape (EG3D's projection: the
#   logit is a dot product with an embedding of the label): the 64 x 64 image beside the
#   upsampled raw image (6 channels), the 32 x 32 normal map, and 16 x 16 and 8 x 8 crops around
#   the head in both;
# - **losses** (AG3D supp. Eq. 1): one non-saturating loss per discriminator, each with its
#   weight $\lambda_i$: image 1, face 1, normal 0.05, face normal 0.05; the normal
#   discriminators join in a second stage (`AG3DRecipe.normal_from`); R1 on each head's real
#   input inside its $\lambda_i$, $\gamma / 2 = 5$ (`AG3DRecipe.gamma` = 10), lazily every 16
#   steps (weighted by the interval); eikonal (0.1); Adam (0, 0.99), G 1e-3 (beta at a tenth
#   of that), D 2e-3; an EMA of G (0.998 a step). The generator takes z alone, not the pose.
#   The table at the end lists where AG3D differs.
#
# The shipped models (`checkpoints/ag3d.pt` with all four discriminators, `ag3d_no_normal.pt`
# with the image and face ones only) were trained by this recipe, 5000 steps each:
# `python -m pipeline ag3d` (resumable, over several sittings).
#
# A short run from scratch shows the beginning. The body is there from step 0 (the residual
# starts at zero, so the first field *is* the body); what the GAN has to learn is colour,
# clothing, hair and a sharper surface.

# %% tags=["experiment"]
run_model, run_disc = ag3d.build()
recipe = AG3DRecipe(steps=2 if FAST else 80, batch=4)
tic = time.perf_counter()
ema, short = train_ag3d(run_model, run_disc, data, recipe)
print(f"{recipe.steps} steps in {time.perf_counter() - tic:.0f} s")
print(
    f"the residual's bounds: {run_model.config.bound * 100:.0f} cm outward, "
    f"{run_model.config.inward * 100:.0f} cm inward; the EMA (decay {recipe.ema}) keeps "
    f"{recipe.ema**recipe.steps:.0%} of its start after {recipe.steps} steps"
)
with torch.no_grad():
    early = ema(
        torch.randn(4, 64, generator=torch.Generator().manual_seed(0)),
        data.bones[:4],
        data.cameras[:4],
    )
show(early.rgb, [f"after {recipe.steps} steps"] * 4)

# %% [markdown]
# After 80 steps the EMA generator still draws the grey body: EMA weights move slowly (most
# of the start is left after 80 steps, $0.998^{80}$, printed above), and the raw generator has
# only begun to colour the limbs.

# %% [markdown]
# The shipped models' curves (5000 steps of batch 4, on one core each):

# %% tags=["experiment"]
no_normal, history_no_normal = ag3d.load("no_normal")


def smooth(values, n=50):
    v = np.asarray(values)
    return np.convolve(v, np.ones(n) / n, mode="valid") if len(v) > n else v


fig, axes = plt.subplots(1, 3, figsize=(10, 2.6))
for name, h in (("all four D", history), ("no normal D", history_no_normal)):
    axes[0].plot(smooth(h["loss_d"]), label=f"D, {name}")
    axes[0].plot(smooth(h["loss_g"]), "--", label=f"G, {name}")
    axes[1].plot(h["beta"], label=name)
    axes[2].plot(smooth(h["opacity"]), label=name)
axes[0].axhline(2 * 2 * math.log(2), color="k", lw=0.5)  # D at chance: image and face heads
axes[0].set_title("losses (50-step means)", fontsize=9)
axes[1].set_title("beta (surface sharpness, m)", fontsize=9)
axes[2].set_title("mean opacity of the renders", fontsize=9)
for ax in axes:
    ax.set_xlabel("step")
axes[0].legend(fontsize=6)
plt.show()
figure = (data.normals != 1).any(1)  # off the figure, a normal map is 1 in every channel
print(f"the real images' opacity (figure share at 32 x 32): {figure.float().mean():.3f}")
for name, h in (("all four D", history), ("no normal D", history_no_normal)):
    last = slice(-500, None)
    print(
        f"{name}: {len(h['loss_d'])} steps, {sum(h['seconds']) / 3600:.1f} h of summed step "
        f"time; the last 500 steps' means: D {np.mean(h['loss_d'][last]):.2f}, "
        f"G {np.mean(h['loss_g'][last]):.2f}, opacity {np.mean(h['opacity'][last]):.3f}; "
        f"beta {h['beta'][0]:.3f} at the start, at most {max(h['beta']):.3f}, "
        f"{h['beta'][-1]:.3f} at the end"
    )

# %% [markdown]
# Neither side of either run won, and neither collapsed: D's summed loss stays a little under
# its value at chance (the line: $2 \log 2$ for each of the image and face heads; the normal
# heads add only $0.05 \cdot 2 \log 2$ each from step 1000, and R1 lifts every 16th step),
# and G's does not run away. The renders' opacity stays a little under the real figures'
# share (printed; the real share counts every 32 x 32 pixel the figure touches): the residual's
# small inward bound keeps the body from being carved away (see the design notes at the end).
# beta, the surface's blur in metres, first grows from its start and then falls back in the
# second half of both runs: a sharper surface again by the end.

# %% [markdown]
# New people from the shipped model, each seen from eight cameras around it (novel views;
# the collection showed the front far more often than the back):

# %% tags=["experiment"]
z = torch.randn(3, 64, generator=torch.Generator().manual_seed(5))
azimuths = torch.linspace(0, 2 * math.pi, 9)[:-1]
cams = torch.stack([collection.world_to_camera(float(a), 0.0) for a in azimuths])
for i in range(3):
    with torch.no_grad():
        turn = model(z[i : i + 1].expand(8, -1), data.bones[:1].expand(8, -1, -1, -1), cams)
    show(turn.rgb, [f"{math.degrees(a):.0f} deg" for a in azimuths] if i == 0 else None)
show(turn.normals, normals=True)

# %% [markdown]
# What 5000 steps learned: people who differ from one latent to the next in their clothes'
# colours and kinds (trousers, shorts, skirts that flare out from the legs), with a head, hair
# and skin, and who stay the same person as the camera goes round. What they do not have yet:
# the world's saturated colours (the samples' are muddier), and clean hems (a skirt's lower
# edge frays into loose blobs under it). The image border is white: the super-resolution pads
# by repeating the edge (the design notes at the end say why).

# %% [markdown]
# Novel poses: one new person walking (poses the collection never had: its people stand in
# random poses).

# %% tags=["experiment"]
frames = 4 if FAST else 8
poses = torch.as_tensor(np.stack([walk(i / frames) for i in range(frames)]), dtype=torch.float32)
walk_bones, _, _ = ag3d.labels(
    torch.zeros(frames, body.num_betas),
    poses,
    collection.world_to_camera(0.6, 0.0).expand(frames, 4, 4),
)
with torch.no_grad():
    walking = model(
        z[:1].expand(frames, -1),
        walk_bones,
        collection.world_to_camera(0.6, 0.0).expand(frames, 4, 4).clone(),
    )
show(walking.rgb)

# %% [markdown]
# ## 9. Closing experiment: what the normal discriminator adds, and the back
#
# AG3D's ablation (supp. Fig. 9) trains without the normal discriminators and finds worse
# geometry. With real photographs the paper could only judge geometry by eye; here the world
# has the ground truth. For each model, new people are rendered with the labels of held-out
# people and compared with the real pictures the model learned from by the Frechet distance
# (FID's convention: against the training set) on the features of **the world's feature
# network** (`pipeline.feature_net`): two small CNNs, one on pictures and one on normal maps,
# trained on 1024 other people to read what the world knows of them (the garments, sleeves,
# hair, colours, body shape, joints and camera), the course's Inception network.
# `python -m pipeline feature-net-sanity` (it writes `out/feature_net_sanity.md`) tests it on
# cases whose order is known (blurred, noised, recoloured, re-dressed people, silhouettes, the
# grey body), on 64 held-out people: its table (the "x floor" columns) puts each case at
# several times the real pictures' distance, where chapter 5's fixed random network cannot
# tell recoloured or re-dressed people from real ones. Its heads also read what the samples wear: the attribute distance is the
# total variation between the shares of garments, sleeves, hair and colours in the samples
# and in the training pictures. The first row is the floor: the held-out people's own
# pictures, measured the same way.

# %% tags=["experiment"]
untrained, _ = ag3d.build()
report = ag3d_measure.measure(
    {"untrained": untrained.eval(), "ag3d_no_normal": no_normal, "ag3d": model},
    people=PEOPLE,
    views=4,
    training=PEOPLE,
)
fd, attributes = report["fd"], report["attributes"]
print(
    "| renders | FD images | FD normal maps | normals, front | normals, back | attribute TV "
    "| skirts | long hair | border |"
)
print("|---|---|---|---|---|---|---|---|---|")
for name in fd["images"]:
    cells = " | ".join(f"{fd[k][name]:.1f}" for k in fd)
    shares = " | ".join(f"{attributes[a][name]:.2f}" for a in ("skirt_share", "long_hair_share"))
    print(
        f"| {name} | {cells} | {attributes[name]:.3f} | {shares} | {report['border'][name]:.3f} |"
    )
print(
    f"| training people | | | | | | {attributes['skirt_share']['training']:.2f} "
    f"| {attributes['long_hair_share']['training']:.2f} | |"
)
print("\nfront minus back (FD of normal maps; 5% to 95% over people drawn again):")
for name, d in report["front_minus_back"].items():
    print(f"  {name}: {d['mean']:+.1f} ({d['p05']:+.1f} to {d['p95']:+.1f})")
print("\nthe goals:")
for goal, g in ag3d_measure.goals(report).items():
    print(f"  [{'met' if g['met'] else 'NOT met'}] {goal}: {g['measured']}")
if not FAST:  # the trend the text reads first: the trained model beats its prior
    assert fd["images"]["ag3d"] < fd["images"]["untrained"], fd["images"]

# %% [markdown]
# Real held-out people (top) and new people from the shipped model with their labels (the
# same poses, bodies and cameras; middle), and what the feature network's heads read in each:

# %% tags=["experiment"]
from pipeline import feature_net  # noqa: E402

held = ag3d.held_out_data(min(8, PEOPLE), views=1)
count = len(held.rgb)
fakes, fake_normals = ag3d.generate(model, held)
nets, _ = feature_net.load()
for pictures in (held.rgb[:count], fakes[:count]):
    read = nets["images"].attributes(feature_net.network_input("images", pictures))
    titles = [
        f"{feature_net.BOTTOMS[b]}, {feature_net.SLEEVES[s]}" + (", long hair" if h else "")
        for b, s, h in zip(read["bottom"], read["sleeve"], read["long_hair"], strict=True)
    ]
    show(pictures, titles)
show(fake_normals[:count], normals=True)

# %% [markdown]
# Read the table against its floor (the first row), and the front against the back only
# where the interval excludes zero: with 16 people, and four pictures of each, the spread is
# wide, and so is the spread of every other difference here. `python -m pipeline ag3d-measure`
# measures 64 held-out people, 16 pictures each, against the 256 training people, and writes
# the same table and goals to `out/ag3d_measurements.md` and `out/ag3d_measurements.json`. It
# takes too long for this notebook (about half an hour), and the repository ships
# no measurement file: one would only describe the models it was run on. Run the command once
# (and again after retraining); the next cell prints its table when the file is there, and
# checks the readings below against it.

# %% tags=["experiment"]
measured = "out/ag3d_measurements.json"
if os.path.exists(measured):
    with open(measured) as f:
        big = json.load(f)
    bfd, batt = big["fd"], big["attributes"]
    print(f"{measured}: Frechet distances (images, normal maps), attribute TV, skirts, long hair")
    for name in bfd["images"]:
        extra = (
            f" | {batt[name]:.3f} | {batt['skirt_share'][name]:.2f} "
            f"| {batt['long_hair_share'][name]:.2f}"
            if name in batt
            else ""
        )
        print(f"| {name} | {bfd['images'][name]:.1f} | {bfd['normals'][name]:.1f}{extra} |")
    print(
        f"| training people | | | | {batt['skirt_share']['training']:.2f} "
        f"| {batt['long_hair_share']['training']:.2f} |"
    )
    for name, d in big["front_minus_back"].items():
        print(f"front minus back, {name}: {d['mean']:+.1f} ({d['p05']:+.1f} to {d['p95']:+.1f})")
    for goal, g in big["goals"].items():
        print(f"[{'met' if g['met'] else 'NOT met'}] {goal}: {g['measured']}")
    # the readings the text gives of the shipped models: a retrained model may break them
    for kind in ("images", "normals"):
        assert bfd[kind]["ag3d"] < bfd[kind]["untrained"], f"{kind}: no better than the prior"
        assert bfd[kind]["ag3d"] > 3 * bfd[kind]["real"], f"{kind}: close to the floor now"
    assert batt["ag3d"] < batt["untrained"], "the attributes: no better than the prior"
    assert bfd["images"]["ag3d_no_normal"] < bfd["images"]["ag3d"], "normal D helps images now"
    fmb = big["front_minus_back"]
    assert fmb["ag3d"]["p05"] > 0 and fmb["ag3d_no_normal"]["p05"] > 0, "front no longer worse"
    assert fmb["real"]["p05"] < 0 < fmb["real"]["p95"], "the real front and back differ"
else:
    print(f"no {measured}: run `python -m pipeline ag3d-measure` to write it")

# %% [markdown]
# What the course's AG3D does, as that command measured the shipped models (the cell above
# checks each reading when the file is there):
# - **it beats its prior**: both Frechet distances and the attribute distance are well below
#   the untrained body's, and skirts come at about the training people's rate (the grey body
#   has none): the GAN learned colours, garments and hair from pictures alone;
# - **it is not yet the world's people**: both distances are many times the floor, the colours
#   are muddier, the hems fray;
# - **the normal discriminators did not help here** (AG3D's supp. Fig. 9 is not reproduced):
#   without them the images are closer and the normal maps as close or closer, and the network
#   reads long hair on more of the people of the model with them than of the training
#   people (a reading to take with care: it reads long hair on about half of the grey,
#   hairless body too). On 16 people (this notebook's table) the order of the two can come out
#   either way. The normal heads join at step 1000 with a weight of 0.05, next to the image and
#   face heads' 1, and the world's normal maps are exact, where the paper's came from an
#   estimator; which of these matters is not measured;
# - **the front is worse than the back** for both trained models (the 5% to 95% interval of
#   front minus back, over people drawn again, lies above zero), where the real pictures'
#   difference is within its spread. The seed's point runs the other way: from a collection of
#   mostly fronts (section 1 printed the share of cameras within 45 degrees of the front),
#   AG3D's backs come out worse. Why the fronts are worse here is not measured (the front holds
#   the face, the most detail at 32 x 32). The two models' intervals overlap, so the course
#   does not claim the normal discriminators change it.
#
# The shipped model's front and back, for the same new people (front row: 0 degrees, back
# row: 180 degrees):

# %% tags=["experiment"]
front_back = torch.stack(
    [collection.world_to_camera(0.0, 0.0), collection.world_to_camera(math.pi, 0.0)]
).repeat(4, 1, 1)
z4 = torch.randn(4, 64, generator=torch.Generator().manual_seed(7)).repeat_interleave(2, 0)
with torch.no_grad():
    fb = model(z4, data.bones[:1].expand(8, -1, -1, -1), front_back)
show(fb.rgb[0::2], ["front"] * 4)
show(fb.rgb[1::2], ["back"] * 4)
show(fb.normals[1::2], normals=True)

# %% [markdown]
# ## Paper vs this course
#
# | | AG3D | this chapter |
# |---|---|---|
# | data | DeepFashion (8k images) and UBCFashion (40k video frames, cropped to 512^2); SMPL fits and normal maps from off-the-shelf estimators (supp. Sec. 1.2) | 256 stick figures x 4 pictures, exact labels |
# | generator | EG3D's, fed the pose with z, the pose replaced by a random one half of the time (supp. Sec. 1.1, Canonical Generator) | z alone, no pose |
# | triplanes | EG3D's (supp. Sec. 1.1): 3 x 32 x 256 x 256 in its code | 3 x 16 x 64 x 64 |
# | rendering | 256^2, 36 + 36 samples (supp. Sec. 1.1, Volume Renderer) | 32^2, 24 + 24 |
# | super-resolution | to 512^2: bilinear x 2, then two 3 x 3 convolutions (supp. Sec. 1.1); two StyleGAN2 blocks in the released code | to 64^2, two modulated blocks, as the released code |
# | field | SMPL distance + residual | the body model's distance + a bounded residual |
# | deformer | Fast-SNARF, weights the inverse-distance mean of the 10 nearest SMPL vertices (supp. Sec. 1.1, Deformer); 16 x 64 x 64 grid, 11 seeds in the code | that grid, Broyden, 3 seeds |
# | skipping | 0.15 m to every 10th SMPL vertex (supp. Sec. 1.1, Volume Renderer; 0.12 m in the released code) | the same 0.15 m, and per-ray bounds |
# | discriminators | image at 512^2 (with the raw image), face 64^2, normal 256^2, face normal 32^2 (supp. Sec. 1.1) | 64^2, 16^2, 32^2, 8^2 |
# | their conditioning | the pose, by modulating their convolutions (supp. Sec. 1.1, Discriminators) | camera, pose and body shape by projection (EG3D's) |
# | adversarial loss | one loss per discriminator, each with its weight: image 1, face 1, normal 0.05, face normal 0.05 (supp. Eq. 1) | the same |
# | stages | first image and face alone, then the normal discriminators added (supp. Sec. 1.1, after Eq. 1) | the same, the normal ones from step 1000 of 5000 |
# | R1 | $\lambda_{R_1} = 5$ on each discriminator's $\lVert \nabla D_i \rVert^2$, inside its weight $\lambda_i$ (supp. Eq. 1) | the same, lazily every 16 steps |
# | eikonal | 0.1 (supp. Sec. 1.1, after Eq. 1) | 0.1 |
# | training | not given in the supplement (the released code: 1 to 8 GPUs) | 5000 steps of 4 images on one core (the hours: section 8's curves) |
#
# Chapter 7 makes the deformer fast (Fast-SNARF): the search that costs about half of every
# training step here.

# %% [markdown]
# ## Recap
# - A triplane stores a 3D field as three axis-aligned feature planes; a point's feature is the
#   mean of three bilinear lookups, decoded by a small MLP.
# - Volume rendering composites the intervals between sorted samples: midpoint density and
#   colour, alpha = 1 - exp(-sigma delta), exclusive transmittance; the weights sum to the
#   opacity, and the background fills the rest.
# - Two passes: stratified coarse samples find the surface, inverse-CDF samples from their
#   blurred weights refine it, and both sets are composited together, sorted.
# - Empty-space skipping and per-ray bounds around the body spend the field's evaluations where
#   the body is.
# - AG3D's skinning weights come from the body model in canonical space and are found in posed
#   space by root finding; a 3D-aware GAN learns clothed people from posed images alone.
#
# ## Questions (ungraded)
# 1. Why does the midpoint rule see a thin slab between two samples at half its density, and
#    what does that do to a surface sharper than the sample spacing?
# 2. The fine samples are drawn from the blurred coarse weights plus a constant. What would go
#    wrong in training with the raw weights, on a ray whose coarse samples all miss a thin
#    surface?
# 3. The triplane averages three lookups. Which fields can three planes not represent that a
#    full voxel grid can, and why does the decoder MLP help?
# 4. The body's ray bounds changed the picture (a lower PSNR against the plain renderer), where
#    skipping alone did not. Which is closer to the field's true image, and how would you
#    measure it?
# 5. Both skirt routes split the skirt between the legs. What would a skinning field need to
#    know to make the hem follow half of the thighs' motion?
#
# ## References
# - Dong et al., AG3D: Learning to Generate 3D Avatars from 2D Image Collections, 2023,
#   [arXiv:2305.02312](https://arxiv.org/abs/2305.02312): supp. Sec. 1.1 (generator, deformer,
#   renderer, skipping radius, discriminators), supp. Eq. 1 (the losses), supp. Fig. 9 (the
#   normal-discriminator ablation).
# - Chan et al., Efficient Geometry-aware 3D Generative Adversarial Networks (EG3D), 2022,
#   [arXiv:2112.07945](https://arxiv.org/abs/2112.07945): the triplane representation and the
#   two-pass renderer (its released code: the averaged planes, the midpoint rule, the blurred
#   importance weights).
# - Mildenhall et al., NeRF: Representing Scenes as Neural Radiance Fields for View Synthesis,
#   2020, [arXiv:2003.08934](https://arxiv.org/abs/2003.08934): the volume rendering equation
#   and its quadrature, hierarchical sampling.
# - Chen et al., Fast-SNARF, 2022, [arXiv:2211.15601](https://arxiv.org/abs/2211.15601): the
#   skinning-weight grid and the root finding the deformer uses (chapter 7).
# - Karras et al., Analyzing and Improving the Image Quality of StyleGAN (StyleGAN2), 2020,
#   [arXiv:1912.04958](https://arxiv.org/abs/1912.04958): the modulated convolutions of the
#   generator and the super-resolution.
# - Mescheder et al., Which Training Methods for GANs do actually Converge?, 2018,
#   [arXiv:1801.04406](https://arxiv.org/abs/1801.04406): the R1 penalty.
# - Heusel et al., GANs Trained by a Two Time-Scale Update Rule Converge to a Local Nash
#   Equilibrium, 2017, [arXiv:1706.08500](https://arxiv.org/abs/1706.08500): the Frechet
#   distance (FID), here on the world's feature network.
#
# ## Design notes
# Lessons from building this chapter's models:
# - **Bound the residual asymmetrically.** A residual allowed as far inward as outward, with
#   beta learned at the generator's full rate, let the GAN carve the body away: the people
#   became blank images within the first hundred steps. A small inward bound (the body cannot
#   be carved away) and beta at a tenth of G's learning rate keep the body.
# - **Pad the super-resolution by repeating the edge.** With zero padding the convolutions see a
#   dark border, and the models drew a frame round every picture; replicate padding keeps the
#   white background white up to the edge (the goals check the border).
# - **Measure on a network that knows the world.** A fixed random feature network could not
#   tell recoloured or re-dressed people from real ones; the world's feature network, trained on
#   other people of the same world, can, and its heads read the samples' garments too.

# %%
print(f"the notebook ran in {(time.time() - START) / 60:.1f} min (fast mode: {FAST})")
