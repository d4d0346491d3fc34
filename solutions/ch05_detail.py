# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
#   course:
#     chapter: ch05
# ---

# %% [markdown]
# # Chapter 5: adversarial normal losses, gDNA's detail stage
#
# Chapter 4's people have the right clothes, but their surfaces are smooth: an occupancy
# network trained with BCE on points 1 cm around the surface has no reason to model
# wrinkles a few millimetres deep. gDNA adds the detail in a second stage, as **normals**: a
# normal field $N(x, z_{detail}, f)$ predicts the surface normal at each point of the frozen
# coarse shape, from a second, **detail code** per scan. Rendered as a normal map, it is
# trained against the true normal maps with a cosine loss and, so that the detail comes out
# sharp rather than averaged away, with an **adversarial loss**.
#
# | exercise | function | points |
# |---|---|---|
# | 1 | `gan_losses`: the non-saturating losses (gDNA supp. Eqs. 6-7) | 2 |
# | 2 | `r1_penalty`: the R1 gradient penalty (Eq. 8) | 2 |
# | 3 | `skin_normals`: normals under blend skinning | 2 |
# | 4 | `detail_gan_step`: one discriminator and one generator step with lazy R1 (capstone) | 3 |
# | 5 | `aggregate_normals`: predicted and coarse normals combined (Eq. 11) | 2 |
# | 6 | `frechet_distance`: the distance between two sets of normal maps | 2 |
#
# **What the exercises may not call.** Using the reference in an exercise cell scores zero for
# that exercise:
#
# - modules: `avatarlib` and `scipy` (importing them, or anything reached through them);
# - functions and classes of the library: `generator_loss`, `discriminator_loss`,
#   `blend_transforms`, `FeatureNet` and the `frechet` module; and a matrix square root
#   `sqrtm` (scipy's), however they are imported or reached.
#
# `torch` (`torch.linalg` included) and `numpy` are yours to use. Names you choose yourself are
# always fine: variables `generator_loss` and `discriminator_loss`, or a home-made helper
# `sqrtm`, are your code, not the reference.
#
# **Objectives.** After this chapter you can:
# - explain why a per-pixel loss averages unpredictable detail away, and show it on a toy;
# - write the non-saturating GAN losses and the R1 penalty, and assemble them into one
#   discriminator and one generator step with lazy regularisation;
# - derive how normals move under blend skinning ($M^{-T} n$) and why tangents differ;
# - measure detail: a power spectrum of normal maps and a Frechet distance of their features.
#
# **Prerequisites.** Chapter 1 (LBS, bone transforms), chapter 4 (the coarse gDNA model, loaded
# here from its shipped checkpoint); autograd's `torch.autograd.grad` with `create_graph`;
# Gaussians, covariance and eigen-decompositions for the Frechet distance.
#
# **Time** (an estimate): section 1, 35 min; section 2, 15 min; section 3, 20 min; section 4
# with the capstone, 40 min; sections 5 and 6, 20 min; section 7, 30 min; about 2.7 h in all,
# plus the notebook's own running time in student mode (printed at the end).
#
# `AVATAR_FAST=1` runs everything fast.

# %%
from course import setup_notebook, world_body

FAST = setup_notebook()  # CPU settings for a Jupyter kernel, before torch loads; AVATAR_FAST

import copy
import math
import os
import time

notebook_start = time.time()

import matplotlib.pyplot as plt
import numpy as np
import torch
import trimesh
from torch import nn
from torch.nn import functional as F

from avatarlib.frechet import FeatureNet
from avatarlib.gdna.detail import (
    DetailRecipe,
    DiscriminatorInput,
    camera_normals,
    cosine_loss,
    normal_consistency,
    paint,
    render_normal_maps,
    shared_figure,
    train_detail,
)
from avatarlib.gdna.latent_codes import LatentCodes
from avatarlib.gdna.raymarch import near_points_only, raymarch
from avatarlib.gdna.spectrum import dominant_wavelength, peak_wavelength, radial_power_spectrum
from avatarlib.rasterize import pixel_centres, rasterize, view_rotation
from course.checks.ch05 import check
from data_synth import normal_maps
from data_synth.identity import WRINKLE_WAVELENGTH
from data_synth.scans import scan_set, subject, subject_figure
from data_synth.subject import load_population
from pipeline import coarse, feature_net
from pipeline import detail as stage
from pipeline.detail_metrics import DETAIL_BAND, detail_energy_features, detail_spectrum

OUT = "out/ch05"
os.makedirs(OUT, exist_ok=True)
SUBJECTS = 2 if FAST else 16  # training people used in this notebook (of 64)
body = world_body()  # the stick figure: the world's scans and pictures are made of it
torch.manual_seed(0)
print(f"fast mode: {FAST}")


def show(maps, titles=None, crop=None, size=2.2):
    """Normal maps (B, 3, H, W) in a row, as RGB = (n + 1) / 2; crop: (rows, cols) slices."""
    fig, axes = plt.subplots(1, len(maps), figsize=(size * len(maps), size * 1.1), squeeze=False)
    for k, (ax, m) in enumerate(zip(axes[0], maps)):
        image = (m.permute(1, 2, 0) * 0.5 + 0.5).clamp(0, 1).numpy()
        ax.imshow(image if crop is None else image[crop])
        ax.axis("off")
        if titles:
            ax.set_title(titles[k], fontsize=9)
    plt.show()


# %% [markdown]
# ## 1. Why a regression loss blurs detail, and what a discriminator adds
#
# A wrinkle's exact place is not predictable from what the network sees: two people in the
# same clothes crease differently. Where the target varies in ways the input does not explain,
# a loss that compares each prediction with its target, L2 or $1 - \cos$, is minimised by the
# *average* over the possible targets, and the average of waves of random phase is flat. A
# discriminator asks another question: does the output look like a sample of the real data? A
# flat surface is easy to tell from a wrinkled one, so the generator must produce wrinkles,
# some wrinkles, even where it cannot know which ones.
#
# gDNA uses the **non-saturating logistic** GAN loss (Goodfellow et al. 2014). With
# $h(u) = -\log(1 + e^{-u})$, the log-probability that the discriminator $D$ calls a logit $u$
# real, and $\mathrm{softplus}(u) = \log(1 + e^u)$:
#
# $$L_G = -h(D(I)) = \mathrm{softplus}(-D(I)), \qquad
#   L_D = \mathrm{softplus}(D(I)) + \mathrm{softplus}(-D(I_{real})),$$
#
# each averaged over its batch. The supplement prints $L_D = h(D(I)) - h(D(I_{real}))$ (its
# Eq. 7). Since $h(u) = u - \mathrm{softplus}(u)$, its first term is
# $h(D(I)) = D(I) - \mathrm{softplus}(D(I))$: $D(I)$ minus the standard term, with gradient
# $\sigma(-D(I))$ where the standard term has $\sigma(D(I))$, so it pushes hardest on fakes
# the discriminator already rejects. A sign was lost inside $h$: the intended term is
# $-h(-D(I)) = \mathrm{softplus}(D(I))$, minus the log-probability that $D$ calls the fake
# fake, as in Goodfellow et al.; the official code (after StyleGAN2) uses it, and so do we.
# $L_G$ is "non-saturating": the saturating $\log(1 - \sigma(D(I)))$ has almost no gradient
# when $D$ confidently rejects the fakes, which is exactly when the generator needs one.
#
# **Exercise 1.** Write `gan_losses(real_logits, fake_logits)`: logits (B,) and (B',), returns
# the pair (discriminator loss, generator loss), each a 0-d tensor.


# %%
# EXERCISE gan_losses
def gan_losses(real_logits, fake_logits):
    """(L_D, L_G) of the non-saturating logistic GAN loss, batch means."""
    # BEGIN SOLUTION
    softplus = nn.functional.softplus
    d_loss = softplus(fake_logits).mean() + softplus(-real_logits).mean()
    g_loss = softplus(-fake_logits).mean()
    return d_loss, g_loss
    # END SOLUTION


# %%
check("gan_losses", gan_losses)

# %% [markdown]
# A discriminator that can tell real from fake by a steep slope in image space trains
# unstably. **R1** (Mescheder et al. 2018) penalises the gradient of $D$ on real images,
#
# $$L_{R_1} = \lVert \nabla_I D(I_{real}) \rVert^2,$$
#
# summed over the pixels and channels, averaged over images. (The supplement's Eq. 8 prints
# $\nabla D(I)$, the gradient at the predicted maps; R1, which it cites, and the official code
# take it at the real ones, as we do.) The course adds it to $L_D$ as StyleGAN2 and gDNA's
# released code do, with weight $\gamma / 2$ and $\gamma = 10$
# (`avatarlib.adversarial.GAMMA`), that is $5 \lVert \nabla D \rVert^2$ per step on average:
# half of what the supplement's Eq. 10 prints, $\lambda_{R_1} = 10$ on
# $\lVert \nabla D \rVert^2$ itself (the code reads the paper's 10 as StyleGAN2's $\gamma$). It
# is **lazy**: computed every 16 steps only, with the weight multiplied by 16 ($\gamma / 2
# \cdot 16 = 80$ on those steps), since it costs a double backward. The penalty must stay
# differentiable in $D$'s weights (`create_graph=True`): it is a loss that trains $D$.
#
# **Exercise 2.** Write `r1_penalty(discriminator, real)`: a callable from images (B, C, H, W)
# to logits (B,), and real images; returns a 0-d tensor.


# %%
# EXERCISE r1
def r1_penalty(discriminator, real):
    """Mean over real images of |dD/dI|^2, differentiable in D's weights."""
    # BEGIN SOLUTION
    real = real.detach().requires_grad_(True)
    (grad,) = torch.autograd.grad(discriminator(real).sum(), real, create_graph=True)
    return grad.square().flatten(1).sum(1).mean()
    # END SOLUTION


# %%
check("r1", r1_penalty)

# %% [markdown]
# A one-dimensional toy shows the difference. The "real" data are profiles of 32 samples,
# $x_t = \sin(2\pi t / 8 + \phi)$ with a random phase $\phi$: detail whose position nothing
# predicts. A regressor (one learned profile, trained with L2 against random real profiles)
# and a GAN generator (an MLP from noise to a profile, trained against an MLP discriminator with
# your two functions and lazy R1) get the same number of steps.


# %% tags=["experiment"]
def real_profiles(n, generator):
    phase = 2 * math.pi * torch.rand(n, 1, generator=generator)
    return torch.sin(2 * math.pi * torch.arange(32.0) / 8 + phase)


g = torch.Generator().manual_seed(0)
toy_steps = 50 if FAST else 1500
regressor = nn.Parameter(torch.zeros(32))
reg_opt = torch.optim.Adam([regressor], lr=1e-2)
G = nn.Sequential(
    nn.Linear(4, 64), nn.LeakyReLU(0.2), nn.Linear(64, 64), nn.LeakyReLU(0.2), nn.Linear(64, 32)
)
D = nn.Sequential(
    nn.Linear(32, 64), nn.LeakyReLU(0.2), nn.Linear(64, 64), nn.LeakyReLU(0.2), nn.Linear(64, 1)
)
d_of = lambda x: D(x)[:, 0]
g_opt = torch.optim.Adam(G.parameters(), lr=2e-3, betas=(0.0, 0.99))
d_opt = torch.optim.Adam(D.parameters(), lr=2e-3, betas=(0.0, 0.99))
for step in range(toy_steps):
    real = real_profiles(64, g)
    loss = (regressor - real).square().mean()
    reg_opt.zero_grad()
    loss.backward()
    reg_opt.step()
    fake = G(torch.randn(64, 4, generator=g))
    d_loss, _ = gan_losses(d_of(real), d_of(fake.detach()))
    if step % 16 == 0:
        d_loss = d_loss + 10 / 2 * 16 * r1_penalty(d_of, real)
    d_opt.zero_grad()
    d_loss.backward()
    d_opt.step()
    _, g_loss = gan_losses(d_of(real), d_of(fake))
    g_opt.zero_grad()
    g_loss.backward()
    g_opt.step()

with torch.no_grad():
    samples = G(torch.randn(200, 4, generator=g))
reference = real_profiles(200, g)
fig, axes = plt.subplots(1, 3, figsize=(12, 2.5), sharey=True)
for ax, data, title in (
    (axes[0], reference[:4], "real"),
    (axes[1], regressor.detach()[None], "L2 regression"),
    (axes[2], samples[:4], "GAN generator"),
):
    ax.plot(data.T.numpy(), lw=1)
    ax.set_title(title)
plt.show()
amplitude = lambda x: x.std(1).mean().item()
print(
    f"mean amplitude (std over t): real {amplitude(reference):.3f}, regression "
    f"{regressor.detach().std().item():.3f}, GAN {amplitude(samples):.3f}"
)
if not FAST:  # the trend the text reads
    assert regressor.detach().std() < 0.3 * amplitude(reference), "the regression is not flat"
    assert amplitude(samples) > 0.5 * amplitude(reference), "the GAN's profiles are flat"

# %% [markdown]
# The regression comes out almost flat, its amplitude (printed above) a small fraction of the
# real one's, and the GAN's profiles about as wavy as the real ones (the cell asserts both in
# student mode; in fast mode, 50 steps, the GAN has barely started). The regression is not
# wrong: flat *is* the L2-best guess of a wave of unknown phase. gDNA uses both losses: the
# cosine loss ties the normals to the training scans where they are predictable, the adversarial
# loss keeps the rest sharp.
#
# ## 2. Normal maps, true and coarse
#
# gDNA renders each posed scan from 18 views at 256 x 256 (supp. Sec. 1.2, which prints the
# azimuths as $\{0, 20, 40 \dots 160\}$ degrees: nine values for 18 views). The course turns
# the subject about the vertical axis by 0, 20, ..., 340 degrees, 18 views all round, with an
# orthographic camera, at 128 x 128. The world's maps
# (`data_synth.normal_maps`) rasterise the scan mesh for the visible surface, move each hit
# onto the exact surface of the figure and take the distance gradient there: the wrinkles are
# exact. Normals are in camera axes, shown as RGB = (n + 1) / 2; the background is 1.

# %% tags=["experiment"]
real_all = stage.real_maps(SUBJECTS, progress=not FAST)  # (SUBJECTS x 18, 3, H, W)
views = [0, 3, 6, 9, 12, 15]
show(real_all[views], [f"{20 * v} degrees" for v in views])
torso = (slice(25, 70), slice(40, 88))
show(real_all[[0, 18 if SUBJECTS > 1 else 1]], ["subject 0", "subject 1"], crop=torso, size=3.5)

# %% [markdown]
# Can a model learn the wrinkles from these maps? A wave needs at least 2 pixels a period to be
# seen at all (Nyquist) and about 4 to keep its shape. The world's wrinkles are three plane
# waves per person, 7 to 12 cm long (`data_synth.identity.WRINKLE_WAVELENGTH`); the cell prints
# the size of a pixel and the waves' length in pixels. Below: subject 1's map with and without
# its wrinkles (the same figure, the waves left out), their difference, and the difference's
# power by spatial frequency (`avatarlib.gdna.spectrum`, rings of equal |f| averaged), away from the
# outline.

# %% tags=["experiment"]
scan_1 = scan_set(2, 0, "random", 1, 20_000, 2_500, 0)[1]  # the scan the maps above come from
who, pose = subject(0, 1), scan_1["pose"]
v_1, f_1 = torch.as_tensor(scan_1["vertices"]), torch.as_tensor(scan_1["faces"]).long()
wrinkled, mask_1 = normal_maps.render_normal_map(subject_figure(who, pose), v_1, f_1, 0.0)
smooth, _ = normal_maps.render_normal_map(subject_figure(who, pose, wrinkled=False), v_1, f_1, 0.0)
residual = wrinkled - smooth
inside = (-F.max_pool2d(-mask_1[None, None].float(), 5, 1, 2)[0, 0] > 0.5) & (
    residual.abs().amax(-1) < 0.5
)  # 2 pixels off the outline
frequencies, power = radial_power_spectrum(residual[None], inside[None])
fig, axes = plt.subplots(1, 4, figsize=(13, 3.2))
for ax, (title, image) in zip(
    axes,
    [("with wrinkles", wrinkled), ("without", smooth), ("difference (x 3)", 0.5 + 1.5 * residual)],
):
    shown = (image + 1) / 2 if title != "difference (x 3)" else image
    ax.imshow(shown[5:125, 24:104].clamp(0, 1).numpy())
    ax.set_title(title)
    ax.axis("off")
axes[3].semilogy(1 / frequencies, power)
axes[3].axvline(4, color="k", ls="--", lw=0.6)
axes[3].axvline(2, color="r", ls=":", lw=0.6)
axes[3].set_xscale("log")
axes[3].set_xlabel("wavelength (pixels); dashed 4, dotted 2 (Nyquist)")
axes[3].set_title("power of the difference")
plt.tight_layout()
plt.show()
pixel_cm = 100 * normal_maps.EXTENT / normal_maps.RESOLUTION
shortest, longest = (100 * w / pixel_cm for w in WRINKLE_WAVELENGTH)
dominant = dominant_wavelength(residual[None], inside[None])
below_4 = float(power[frequencies > 0.25].sum() / power.sum())
print(
    f"a pixel is {pixel_cm:.2f} cm: the wrinkles are {shortest:.1f} to {longest:.1f} pixels a period"
)
print(f"dominant wavelength {dominant:.1f} pixels; power below 4 pixels {below_4:.1%}")
assert dominant >= 4 and below_4 < 0.2, "the maps no longer resolve the world's wrinkles"

# %% [markdown]
# The difference's power peaks at the waves' own wavelength, in the range printed above, and
# little of it lies below 4 pixels (outlines and surfaces seen edge-on, which compress any
# wave): the cell asserts both, and so does `tests/test_spectrum.py`. Wrinkles shorter than
# 4 pixels would be aliased, and no model could learn them from these maps (Design notes).

# %% [markdown]
# The fake maps come from the frozen chapter 4 model. gDNA ray marches the posed occupancy
# through the deformer once per training view (128 uniform steps, 8 secant steps, only near
# the body), caches the canonical surface point of each pixel, and trains the normal field on
# the cache. `avatarlib.gdna.raymarch` does the ray marching; here one view of subject 0 at 48 x 48.

# %% tags=["experiment"]
model, codes, _ = coarse.load()
scans = load_population(SUBJECTS)
# a person in trousers: LBS folds a skirt's mesh between the legs (see below)
person = next(i for i in range(SUBJECTS) if subject(0, i).bottom == "trousers")
z_p, betas_p = codes.codes[person : person + 1].detach(), scans.betas[person : person + 1]
bones_p = scans.bones[person : person + 1]
res = 48
R = view_rotation(0.0)
xy = pixel_centres(res, normal_maps.EXTENT, normal_maps.CENTRE).reshape(-1, 2)
origins = torch.cat([xy, torch.full((len(xy), 1), 1.2)], 1) @ R  # camera -> world
directions = torch.tensor([[0.0, 0.0, -1.0]]).expand(len(xy), 3) @ R
anchors = body(betas_p, scans.poses[person : person + 1]).vertices[0, ::10]
occupancy = near_points_only(lambda x: model(x[None], bones_p, z_p, betas_p).logits[0], anchors)
start = time.time()
hits = raymarch(occupancy, origins, directions, 0.0, 2.4, steps=128, secant=8)
march_time = time.time() - start

# the course's route: the canonical mesh, posed by LBS with its weights, rasterised
start = time.time()
mesh_p = model.mesh(z_p, betas_p, coarse.body_bounds(body, betas_p), 32 if FAST else 128)
canonical_p = torch.as_tensor(mesh_p.vertices, dtype=torch.float32)
posed_p = model.repose(canonical_p, z_p, bones_p)[0]
frags = rasterize(
    posed_p @ R.T,
    torch.as_tensor(mesh_p.faces, dtype=torch.long),
    res,
    normal_maps.EXTENT,
    normal_maps.CENTRE,
)
mesh_time = time.time() - start
both = frags.mask.flatten() & hits.hit
gap = ((1.2 - hits.depth[both]) - frags.depth.flatten()[both]).abs()
rays_per_person = normal_maps.RESOLUTION**2 * len(normal_maps.azimuths())
march_person = march_time * rays_per_person / res**2  # an estimate: the time goes with the rays
print(
    f"ray marching 18 views at {normal_maps.RESOLUTION} x {normal_maps.RESOLUTION}, scaled "
    f"from this view by the rays: about {march_person:.0f} s a person"
)
if not FAST:  # the mesh is built once a person; each further view is one rasterisation
    assert march_person > 3 * mesh_time, "ray marching is no longer the slow route"
print(
    f"subject {person}: ray marching {march_time:.1f} s, mesh + rasterising {mesh_time:.1f} s; "
    f"pixels seen by one route only: {(frags.mask.flatten() != hits.hit).float().mean():.1%}; "
    f"depth gap: median {1000 * gap.median():.2f} mm, within 5 mm "
    f"{(gap < 0.005).float().mean():.1%}"
)

# %% [markdown]
# Compare the two routes in the printout: on a person in trousers they should see the figure at
# the same pixels and agree in depth to well under a centimetre. They differ where LBS is not
# invertible: a skirt's mesh, reposed by LBS, stretches between the legs where the search
# through the deformer finds no canonical point (try a person in a skirt).
# At 128 x 128 and 18 views, ray marching would take many times longer a person than the
# mesh route, which meshes once and rasterises each view (the printout scales this view's time
# by the rays; `python -m benchmarks --only detail` times one 64 x 64 view). So the course
# caches with the mesh route (`avatarlib.gdna.detail.surface_cache`) and keeps the ray marcher
# for checking.
#
# ## 3. Skinning normals
#
# The cache stores, for each pixel, the canonical point, its features and coarse normal, and
# the transform from a canonical normal to the camera. A point moves with the blended transform
# $M = \sum_j w_j A_j$ (its 3 x 3 part); a tangent $t$ moves as $M t$. A normal must stay
# orthogonal to every moved tangent: $n'^T M t = 0$ for all $t$ with $n^T t = 0$, so
# $n' \propto M^{-T} n$. For a single rigid bone $M^{-T} = M$; blending makes the difference
# (gDNA's deformer: `(sum w R)^-T n`).
#
# **Exercise 3.** Write `skin_normals(normals, weights, bones)`: normals (B, N, 3) unit,
# weights (B, N, J), bones (B, J, 4, 4); returns unit posed normals (B, N, 3).


# %%
# EXERCISE skin_normals
def skin_normals(normals, weights, bones):
    """Unit posed normals M^-T n, M the weights' blend of the bones' 3 x 3 parts."""
    # BEGIN SOLUTION
    M = torch.einsum("bnj,bjrc->bnrc", weights, bones[..., :3, :3])
    moved = torch.linalg.solve(M.transpose(-1, -2), normals[..., None])[..., 0]
    return nn.functional.normalize(moved, dim=-1)
    # END SOLUTION


# %%
check("skin_normals", skin_normals)

# %% [markdown]
# On a coarse mesh: the canonical vertex normals skinned by your function against the normals of
# the posed mesh itself (trimesh's area-weighted face normals), and against the tangent rule
# $M n$, on the same person.

# %% tags=["experiment"]
vertex_normals = lambda v: torch.as_tensor(  # process=False keeps the vertex order
    trimesh.Trimesh(v, mesh_p.faces, process=False).vertex_normals.copy(), dtype=torch.float32
)
n_canonical, n_posed = vertex_normals(mesh_p.vertices), vertex_normals(posed_p.numpy())
with torch.no_grad():
    w = model.weights(canonical_p, z_p.expand(len(canonical_p), -1))
mine = skin_normals(n_canonical[None], w[None], bones_p)[0]
M = torch.einsum("nj,jrc->nrc", w, bones_p[0, :, :3, :3])
tangent_rule = nn.functional.normalize((M @ n_canonical[..., None])[..., 0], dim=-1)
blended = w.max(1).values < 0.9  # vertices that no bone holds alone
print(f"subject {person}: {blended.float().mean():.0%} of the vertices have no weight above 0.9")
for name, n in (("M^-T n", mine), ("M n", tangent_rule)):
    cos = (n * n_posed).sum(-1)
    print(
        f"{name:>6}: mean cos to the posed mesh's normals {cos.mean():.5f}, on the blended "
        f"vertices {cos[blended].mean():.5f}"
    )

# %% [markdown]
# $M^{-T} n$ should match the posed mesh's normals at least as well as $M n$, and better on the
# blended vertices, where the bones turn differently. The difference is small because the
# blended bones turn by similar rotations; it grows with the angle between them and with
# non-rigid bone transforms (the check uses a shear).
#
# ## 4. The detail stage
#
# The normal field (`avatarlib.gdna.detail.NormalField`) takes the positional encoding of the
# shape-neutral point $x_n$, the detail code, the feature volume's features there and the
# coarse normal, and predicts a correction to the coarse normal; its last layer starts at zero,
# so training starts from the coarse shape. Skinned (section 3) and turned to the view, its
# normals are painted into the map at the cached pixels. Only the field and the detail codes
# are trained; the coarse geometry is frozen (gDNA's `configure_optimizers`). A step:
#
# 1. draw 8 cached images (a person and a view each) and paint their fake maps;
# 2. one discriminator step: $L_D$ on the real and fake maps as it sees them (below: high-passed),
#    plus lazy R1; Adam, betas (0, 0.99), learning rate 2e-3;
# 3. one step of the field and codes on $1 - \cos$ (pixels both maps see) $+ \lambda L_G +
#    10^{-3} |z_{detail}|^2$ (gDNA supp. Eq. 9; $\lambda$ is `DetailRecipe.adversarial`, and
#    0 during the discriminator's warm-up); Adam, betas (0.9, 0.999), as gDNA's code.
#
# | | gDNA | this course |
# |---|---|---|
# | normal field | 8 x 256, 4 frequencies, 229 occupancy features | 4 x 128, 8 frequencies |
# | its other inputs | z_detail | z_detail, 16 volume features, the coarse normal |
# | detail code | 64 | 32 |
# | maps | 256 x 256, 18 views | 128 x 128, 18 views |
# | discriminator | StyleGAN2, 64 to 512 channels | the same blocks, 16 to 128 channels |
# | normal loss | 2000 scan points, found by root finding | the pixels of the cached views |
# | surface cache | ray marching | posed coarse mesh, rasterised |
# | training | about 1.5 days on 4 GPUs | 2000 steps on two threads (the short run below prints what they take at its pace) |
#
# (`python -m pipeline detail` trains both shipped models.) A short run on this notebook's people
# shows the start; the shipped models ran 2000 steps on all 64.
#
# Eight encoding frequencies, not gDNA's four: the world's wrinkles are waves of 7 to 12 cm, and
# the encoding's $\sin(2^l x)$, $x$ in metres, has a wavelength of $2 \pi / 2^l$ m. The cell
# below prints it for each $l$, in centimetres and in pixels: only the last frequencies are
# short enough to draw a wrinkle, and a ninth would reach waves under 4 pixels, which the
# 128 x 128 maps cannot show (the Design notes at the end say what such a field drew).

# %% tags=["experiment"]
pixel_cm = 100 * normal_maps.EXTENT / normal_maps.RESOLUTION
levels = 8  # the field's, l = 0 ... 7 (pipeline.detail.build); the last line is a ninth
for level in range(levels + 1):
    wavelength_cm = 100 * 2 * math.pi / 2**level
    print(
        f"l = {level}: wavelength {wavelength_cm:5.1f} cm, {wavelength_cm / pixel_cm:5.1f} pixels"
    )
shortest_wrinkle = 100 * WRINKLE_WAVELENGTH[0]
print(f"the shortest wrinkle: {shortest_wrinkle:.0f} cm, {shortest_wrinkle / pixel_cm:.1f} pixels")

# %% [markdown]
# One more difference: the discriminator sees the fake and the real map cut to the pixels both
# cover (`DetailRecipe.shared_figure`). The field cannot move the coarse outline, and a
# discriminator that sees the outline's errors (a skirt drawn a little too short, say) pushes
# the field to paint over them instead of drawing the wrinkles.
#
# **Exercise 4 (capstone).** Assemble steps 2 and 3 from your own two functions: write
# `detail_gan_step(step, generator, discriminator, g_opt, d_opt, real, fake_inputs, gan_losses,
# r1, gamma, r1_every, extra_loss=None)`.
#
# - `generator(fake_inputs)` gives the fake maps (B', C, H, W) (below: the normal field painted
#   into the cached views of a batch); `discriminator` is an `nn.Module` from maps to logits
#   (B,); `g_opt` and `d_opt` are their optimisers; `real` is (B, C, H, W).
# - `gan_losses` and `r1` have the signatures of exercises 1 and 2. The cell below passes in
#   yours; the check passes its own, so that a mistake in one exercise never costs another.
# - The discriminator's step: $L_D$ on the real maps and on the fakes, detached, plus the lazy
#   R1 on the real maps with the weight $\gamma / 2 \cdot k$ when `step % r1_every == 0`
#   ($k$ = `r1_every`, step 0 included); one step of `d_opt`.
# - Then the generator's step, with the discriminator as its step left it: $L_G$, plus
#   `extra_loss(fake)` when given (in the detail stage, the cosine loss and the codes'
#   regulariser); one step of `g_opt`. The discriminator's weights get no gradient from it.
# - Return a dict of floats: `d` ($L_D$ without R1), `g` ($L_G$), and `r1` (the penalty
#   before its weight) on the steps that compute it, the keys of `train_detail`'s history.
#
# <details><summary>Hint 1</summary>
#
# Two rounds of `zero_grad`, `backward`, `step`: the discriminator's first, the generator's
# second. Draw the fakes once. What the discriminator sees of them in its own step must not
# lead back into the generator's graph.
# </details>
#
# <details><summary>Hint 2</summary>
#
# The weight of R1 is $\gamma / 2 \cdot k$ on the R1 steps and 0 on the others. Over $k$
# steps it averages $\gamma / 2$ a step, the weight of an R1 taken every step. Log the
# penalty itself, and $L_D$ before R1 is added.
# </details>
#
# <details><summary>Hint 3</summary>
#
# In the generator's step the discriminator must pass gradients to its input and keep none
# for its own weights: switch them off on the module (`requires_grad_`) around that forward
# pass, and on again after. $L_G$ does not depend on the real logits, so `gan_losses` may get
# the discriminator step's real logits, detached.
# </details>


# %%
# EXERCISE gan_step
def detail_gan_step(
    step,
    generator,
    discriminator,
    g_opt,
    d_opt,
    real,
    fake_inputs,
    gan_losses,
    r1,
    gamma,
    r1_every,
    extra_loss=None,
):
    """One discriminator step (L_D + lazy R1 on the real maps) and one generator step (L_G +
    extra_loss); returns {"d", "g"} and "r1" on the R1 steps, floats."""
    # BEGIN SOLUTION
    fake = generator(fake_inputs)
    real_logits = discriminator(real)
    d_loss, _ = gan_losses(real_logits, discriminator(fake.detach()))
    loss, logs = d_loss, {"d": d_loss.item()}
    if step % r1_every == 0:
        penalty = r1(discriminator, real)
        loss = loss + gamma / 2 * r1_every * penalty
        logs["r1"] = penalty.item()
    d_opt.zero_grad()
    loss.backward()
    d_opt.step()
    discriminator.requires_grad_(False)  # L_G trains the generator only
    _, g_loss = gan_losses(real_logits.detach(), discriminator(fake))
    discriminator.requires_grad_(True)
    logs["g"] = g_loss.item()
    if extra_loss is not None:
        g_loss = g_loss + extra_loss(fake)
    g_opt.zero_grad()
    g_loss.backward()
    g_opt.step()
    return logs
    # END SOLUTION


# %%
check("gan_step", detail_gan_step)

# %% [markdown]
# Your step at work: a short run of the library's `train_detail`, and the same run with your
# `detail_gan_step` (and your `gan_losses` and `r1_penalty`), from the same weights and on the
# same batches. Below, the generator paints the field's normals into the batch's cached views,
# and the discriminator sees both maps as the library shows them (`DiscriminatorInput`: cut to
# the pixels both cover, then high-passed, section 4 says why), so `paint_fakes` returns what
# the discriminator sees and keeps the maps themselves for the cosine loss. The library's
# recipe lets the discriminator learn alone for its first steps (`DetailRecipe.warmup`);
# this short run turns the adversarial loss on from the first step, as your function does.

# %% tags=["experiment"]
cache = stage.population_cache(model, codes, SUBJECTS, progress=not FAST)
field, discriminator = stage.build()
assert field.encoding.frequencies == levels
short_codes = LatentCodes(SUBJECTS, stage.DETAIL_DIM)
mine = copy.deepcopy((field, short_codes, discriminator))  # the same start for your run
recipe = DetailRecipe(steps=2 if FAST else 33, batch=4 if FAST else 8, warmup=0)  # R1: 0, 16, 32
start = time.time()
history = train_detail(field, short_codes, discriminator, cache, real_all, recipe, progress=False)
library_time = time.time() - start

my_field, my_codes, my_discriminator = mine
adam = lambda parameters, betas: torch.optim.Adam(parameters, lr=recipe.lr, betas=betas)
g_opt = adam([*my_field.parameters(), *my_codes.parameters()], recipe.g_betas)  # (0.9, 0.999)
d_opt = adam(my_discriminator.parameters(), (0.0, 0.99))
shown = DiscriminatorInput(real_all, recipe)
shown_real = shown(real_all, stage.all_maps(None, cache))[0]  # within the coarse outline
painted = {}


def paint_fakes(batch):
    """What the discriminator sees of the field's normal maps of cached images `batch`; the
    maps themselves are kept in `painted` for the cosine loss."""
    painted["maps"] = render_normal_maps(my_field, cache, batch, my_codes.codes)
    return shown(real_all[batch], painted["maps"])[1]


batches = torch.Generator().manual_seed(0)  # train_detail's (its seed)
my_history = []
start = time.time()
for step in range(recipe.steps):
    batch = torch.randint(len(real_all), (recipe.batch,), generator=batches)
    subjects = cache.image_subject[batch]

    def cosine_and_codes(shown_fake):  # on the maps themselves, not what the discriminator sees
        fake = painted["maps"]
        return cosine_loss(fake, real_all[batch]) + recipe.code_reg * my_codes.regulariser(subjects)

    logs = detail_gan_step(
        step,
        paint_fakes,
        my_discriminator,
        g_opt,
        d_opt,
        shown_real[batch],
        batch,
        gan_losses,
        r1_penalty,
        recipe.gamma,
        recipe.r1_every,
        cosine_and_codes,
    )
    my_history.append(logs)
my_time = time.time() - start
print(
    f"{recipe.steps} steps: the library's in {library_time:.0f} s, yours in {my_time:.0f} s; "
    f"2000 at the library's pace: {library_time / recipe.steps * 2000 / 60:.0f} min"
)
early = min(4, recipe.steps)
for key in ("d", "g"):
    gaps = [abs(a[key] - b[key]) for a, b in zip(history, my_history)]
    print(
        f"{key}: the library's last {history[-1][key]:.4f}, yours {my_history[-1][key]:.4f}; "
        f"largest difference over the first {early} steps {max(gaps[:early]):.1e}, "
        f"over all {len(gaps)} {max(gaps):.1e}"
    )
gaps = [(a - b).abs().max().item() for a, b in zip(field.parameters(), my_field.parameters())]
print(f"the two fields' weights after the run differ by at most {max(gaps):.1e}")

# %% [markdown]
# If your functions pass their checks, the first steps agree to float rounding, about
# $10^{-7}$. Later the two runs drift apart, and that is no sign of a bug: two runs of the
# library itself differ in the last bits (sums over threads are not reproducible to the bit),
# and a GAN's two players amplify any difference, step after step. A step that disagrees from
# the start is a bug.
#
# **What the discriminator is shown.** The course's first detail runs showed the discriminator the
# maps themselves, as gDNA does, and its loss never left chance in 2000 steps: on whole maps, pose,
# view, body shape and the shading of the limbs vary far more from one map to the next than the
# wrinkles change a map, and a small discriminator on a few thousand maps does not find the faint
# texture among them. The same maps minus their blur over the figure (a high-pass,
# `avatarlib.gdna.spectrum.gaussian_high_pass`, of `DetailRecipe.high_pass` pixels, times one gain that
# gives the real residual unit spread) keep the wrinkles and little else. The cell below trains two
# copies of the detail discriminator against fixed fakes, the coarse shape's maps, on this
# notebook's first people, with your `gan_losses` and `r1_penalty`, and scores each on the last
# quarter of the people, whom it never saw: one on the maps as they are (both cut to the pixels both
# cover), one on the same maps high-passed, as `DiscriminatorInput` shows them.
# (`python -m pipeline.detail_audit --part ladder` climbs a longer ladder of such variants on
# all 64 people, `out/detail_audit.md`.)

# %% tags=["experiment"]
coarse_all = stage.all_maps(None, cache)
held_people = max(1, SUBJECTS // 4)
train_images = torch.arange((SUBJECTS - held_people) * 18)
held_images = torch.arange(len(train_images), SUBJECTS * 18)
ladder_steps = 4 if FAST else 150


def held_out_accuracy(shown_pair, steps, seed=0):
    """(step, held-out accuracy) every 25 steps of the detail discriminator trained on the
    training images of shown_pair = (real, fake) maps (N, 3, H, W) as it sees them."""
    real, fake = shown_pair
    torch.manual_seed(seed)
    _, d = stage.build(seed)
    d_opt = torch.optim.Adam(d.parameters(), lr=recipe.lr, betas=(0.0, 0.99))
    batches, curve = torch.Generator().manual_seed(seed), []
    for step in range(steps + 1):
        if step % 25 == 0 or step == steps:
            with torch.no_grad():
                right = torch.cat([d(real[held_images]) > 0, d(fake[held_images]) < 0])
            curve.append((step, right.float().mean().item()))
        if step == steps:
            break
        b = train_images[torch.randint(len(train_images), (8,), generator=batches)]
        loss = gan_losses(d(real[b]), d(fake[b]))[0]
        if step % recipe.r1_every == 0:
            loss = loss + recipe.gamma / 2 * recipe.r1_every * r1_penalty(d, real[b])
        d_opt.zero_grad()
        loss.backward()
        d_opt.step()
    return curve


views_of = {
    "whole maps": shared_figure(real_all, coarse_all),
    "high-passed": DiscriminatorInput(real_all, recipe)(real_all, coarse_all),
}
curves = {name: held_out_accuracy(pair, ladder_steps) for name, pair in views_of.items()}
fig, axes = plt.subplots(1, 3, figsize=(11, 3), gridspec_kw={"width_ratios": [1.3, 1, 1]})
for name, curve in curves.items():
    axes[0].plot(*zip(*curve), marker=".", label=name)
    print(f"{name}: held-out accuracy after {curve[-1][0]} steps {curve[-1][1]:.2f}")
rule = 0.0002 * real_all.shape[-1] ** 2 / stage.RECIPE.batch  # StyleGAN2-ADA's R1 rule of thumb
print(f"R1: gamma {recipe.gamma} (the rule of thumb 0.0002 x side^2 / batch = {rule:.2f})")
print(f"the shipped recipe: warm-up {stage.RECIPE.warmup} steps, high-pass {recipe.high_pass} px")
axes[0].axhline(0.5, color="k", lw=0.5, ls="--")
axes[0].set(xlabel="discriminator steps", ylabel="held-out accuracy", title="real vs coarse")
axes[0].legend(fontsize=8)
k = held_images[0]
for ax, (name, maps) in zip(
    axes[1:],
    (
        ("real, high-passed", views_of["high-passed"][0]),
        ("coarse, high-passed", views_of["high-passed"][1]),
    ),
):
    ax.imshow(maps[k].abs().sum(0).clamp(max=3), cmap="magma")
    ax.set_title(name, fontsize=9)
    ax.axis("off")
plt.show()

# %% [markdown]
# Read the printed accuracies against chance, 0.5 (dashed): on the whole maps the discriminator
# stays near it, on the high-passed maps it tells real from coarse on people it never saw. The two
# pictures show why: what is left after the high-pass is the texture of the surface, the real
# clothes' folds against the coarse shape's faint horizontal bands (the feature volume's cells,
# `python -m pipeline evaluate` measures them as `banding_ratio`). The library's recipe shows its
# discriminator the high-passed maps, lets it learn alone before the field feels it
# (`DetailRecipe.warmup`, printed above: the field starts at the coarse maps, the fakes it is to
# learn from), and uses R1 at StyleGAN2-ADA's rule of thumb for its map size and batch
# (`DetailRecipe.gamma`, printed above; gDNA's 10 is for 256 x 256 maps and a wider network, and
# slows learning on these, `out/detail_audit.md`). The shipped runs' curves:

# %% tags=["experiment"]
shipped = {name: stage.load(path) for name, path in stage.CHECKPOINTS.items()}
fig, axes = plt.subplots(1, 3, figsize=(13, 3))
smooth = lambda v: np.convolve(v, np.ones(25) / 25, "valid")
for name, (_, _, h) in shipped.items():
    axes[0].plot(smooth([x["normal"] for x in h]), lw=0.8, label=f"shipped, {name}")
axes[0].plot([x["normal"] for x in history], lw=0.6, label="the short run above")
axes[0].set_title("1 - cos")
axes[0].legend(fontsize=8)
h = shipped["adversarial"][2]
axes[1].plot(smooth([x["d"] for x in h]), lw=0.8, label="L_D")
axes[1].plot(smooth([x["g"] for x in h]), lw=0.8, label="L_G")
axes[1].axhline(2 * math.log(2), color="k", lw=0.5, ls="--")
axes[1].axvline(stage.RECIPE.warmup, color="k", lw=0.5, ls=":")  # the end of the warm-up
axes[1].set_title("shipped adversarial run (dashed: L_D at chance)")
axes[1].legend(fontsize=8)
axes[2].plot([x["r1"] for x in h if "r1" in x], lw=0.8)
axes[2].set_title("R1 (every 16 steps)")
plt.show()
for key, name in (("d", "L_D"), ("g", "L_G")):
    means = [np.mean([x[key] for x in h[i : i + 200]]) for i in range(0, len(h), 200)]
    print(f"shipped run, {name} in 200-step means:", " ".join(f"{m:.3f}" for m in means))
print(f"at chance: L_D = 2 log 2 = {2 * math.log(2):.3f}, L_G = log 2 = {math.log(2):.3f}")

# %% [markdown]
# Read the printed means against their values at chance. In the shipped run the
# discriminator's loss falls well below chance during the warm-up (dotted), when only it
# learns; once the field feels it, the field's texture pulls it back towards chance, and over
# the rest of the run the two settle into a game: $L_D$ below chance and $L_G$ above $\log 2$,
# neither player winning outright, which is what a working GAN looks like. The cosine loss
# rises when the adversarial loss comes on and recovers only a little: the field now draws
# a texture the cosine loss cannot ask for (a wrinkle's place is not predictable), and pays
# for it in consistency with the real maps (section 7 measures it). Now the three kinds of
# normals on two training people, whole and on the torso. The real wrinkles are waves 7 to
# 12 cm long, 4 to 7 pixels a period (section 2). Look at the skirt and the trousers: the
# cosine field smooths the coarse shape, the adversarial field draws waves across the clothes,
# like the real ones but not in their places (the cosine loss asks for the real ones' places,
# and can only get them on average).

# %% tags=["experiment"]
fields = {"coarse": (None, None)}
fields.update({name: (f, c.codes) for name, (f, c, _) in shipped.items()})
for k in range(min(2, SUBJECTS)):
    image = torch.tensor([18 * k])
    maps = [render_normal_maps(f, cache, image, c)[0].detach() for f, c in fields.values()]
    maps.append(real_all[18 * k])
    show(maps, [*fields, "real"])
    show(maps, [*fields, "real"], crop=torso, size=3.0)

# %% [markdown]
# ## 5. Detail codes swapped
#
# gDNA's supp. Fig. 7: the same coarse shape with the detail codes of other people. The coarse
# geometry and the pose stay; the pattern of the detail changes with the code.

# %% tags=["experiment"]
field_adv, detail_codes, _ = shipped["adversarial"]
image = torch.tensor([0])
swapped = detail_codes.codes.detach().clone()
maps = []
for donor in range(min(4, SUBJECTS)):
    swapped[0] = detail_codes.codes[donor].detach()
    with torch.no_grad():
        maps.append(render_normal_maps(field_adv, cache, image, swapped)[0])
show(maps, [f"detail code of subject {d}" for d in range(len(maps))], crop=torso, size=3.0)

# %% [markdown]
# ## 6. Predicted and coarse normals together
#
# At inference gDNA meshes the coarse shape and sets each vertex's normal from the field.
# Where the prediction disagrees with the coarse surface, it may be detail or it may be an
# error; gDNA's supp. Eq. 11 trusts it only when it is close:
#
# $$\bar n = \gamma\, n + (1 - \gamma)\, n_{coarse}, \qquad
#   \gamma = \exp\left(-\frac{(1 - n^T n_{coarse})^2}{8 \sigma^2}\right), \quad \sigma = 0.2,$$
#
# normalised. At $n = n_{coarse}$, $\gamma = 1$; at 90 degrees, $\gamma = e^{-3.125} = 0.044$.
#
# **Exercise 5.** Write `aggregate_normals(n, n_coarse, sigma)`: unit normals (..., 3) each;
# returns unit normals (..., 3).


# %%
# EXERCISE aggregate
def aggregate_normals(n, n_coarse, sigma):
    """gDNA supp. Eq. 11, normalised."""
    # BEGIN SOLUTION
    gamma = torch.exp(-((1 - (n * n_coarse).sum(-1, keepdim=True)) ** 2) / (8 * sigma**2))
    return nn.functional.normalize(gamma * n + (1 - gamma) * n_coarse, dim=-1)
    # END SOLUTION


# %%
check("aggregate", aggregate_normals)

# %% tags=["experiment"]
images = torch.arange(len(cache.offsets) - 1)
rows, batch = cache.rows(images)
with torch.no_grad():
    predicted = field_adv(
        cache.neutral[rows],
        detail_codes.codes[cache.image_subject[batch]],
        cache.features[rows],
        cache.coarse[rows],
    )
variants = {
    "coarse": cache.coarse[rows],
    "predicted": predicted,
    "aggregated": aggregate_normals(predicted, cache.coarse[rows], 0.2),
}
for name, n in variants.items():
    maps = paint(cache, images, (rows, batch), camera_normals(cache, rows, n))
    print(
        f"{name:>10}: normal consistency with the real maps "
        f"{normal_consistency(maps, real_all):.4f}"
    )
agreement = (predicted * cache.coarse[rows]).sum(-1)
gamma = torch.exp(-((1 - agreement) ** 2) / (8 * 0.2**2))
print(
    f"gamma: median {gamma.median():.3f}, below 0.5 at {(gamma < 0.5).float().mean():.1%} "
    f"of the pixels"
)

# %% [markdown]
# Read the printed consistencies. The shipped adversarial field's predicted normals are about
# as consistent with the real maps as the coarse ones: it corrects the coarse shape where it is
# wrong in the same way for everyone (skirts, shoulders), and draws wrinkles that are not in
# the real ones' places, which costs as much again. The aggregation does not buy accuracy
# either: where the prediction strays far from the coarse surface it is sometimes right, just
# where the coarse shape itself is wrong, and Eq. 11 distrusts it there. The printed median of
# $\gamma$ says that at most pixels the two agree and the blend changes little. Eq. 11 buys
# consistency between the mesh and its shading, not accuracy.
#
# ## 7. Closing experiment: the ablation of gDNA supp. Fig. 9, in miniature
#
# Which normals look most like the real ones? FID compares two sets of images through the
# statistics of their features: fit a Gaussian to each set's features and take the
# 2-Wasserstein distance between the Gaussians,
#
# $$FD = \lVert \mu_a - \mu_b \rVert^2 + \mathrm{tr}\left(\Sigma_a + \Sigma_b
#   - 2 (\Sigma_a \Sigma_b)^{1/2}\right).$$
#
# $\Sigma_a \Sigma_b$ is not symmetric, but its eigenvalues are those of the symmetric
# $\Sigma_a^{1/2} \Sigma_b \Sigma_a^{1/2}$, and the trace of the square root is the sum of
# their square roots.
#
# **Exercise 6.** Write `frechet_distance(a, b)`: features a (N, D), b (M, D); returns a number.
# Use the unbiased covariance (`torch.cov`, features as the columns) in float64.


# %%
# EXERCISE frechet
def frechet_distance(a, b):
    """Frechet distance between the Gaussians of two feature sets (N, D), (M, D)."""
    # BEGIN SOLUTION
    a, b = a.double(), b.double()
    cov_a, cov_b = torch.cov(a.T), torch.cov(b.T)
    e, V = torch.linalg.eigh(cov_a)
    root_a = (V * e.clamp_min(0).sqrt()) @ V.T
    trace_root = torch.linalg.eigvalsh(root_a @ cov_b @ root_a).clamp_min(0).sqrt().sum()
    mean_term = (a.mean(0) - b.mean(0)).square().sum()
    return float(mean_term + cov_a.trace() + cov_b.trace() - 2 * trace_root)
    # END SOLUTION


# %%
check("frechet", frechet_distance)

# %% [markdown]
# The features: FID uses an Inception network trained on ImageNet, which cannot be downloaded
# here and knows photographs, not normal maps. Three stand-ins, and the table shows what each
# sees:
#
# - **detail energy** (`pipeline.detail_metrics.detail_energy_features`, the course's detail
#   metric `detail_distance`): per map, the log of five quantiles, over the figure, of the
#   squared high-pass of the normals at two scales (3 x 3 and 5 x 5 boxes). Ten numbers a map,
#   made to read the texture of the cloth between the strong edges (hems, limbs, the face),
#   which the wrinkles raise several times;
# - `avatarlib.frechet.FeatureNet`, a fixed random network on the maps' high-pass residual
#   inside the figure (its docstring says why), which this chapter used before;
# - the world's feature network (`pipeline.feature_net`, whose siblings chapter 6 uses on
#   pictures): trained on 512 other people's maps to read their bottom garment, sleeves, hair,
#   body shape, pose and view. It sees what its labels need; the clothes' wrinkles are not
#   among them.
#
# The sets: new people (codes sampled for both stages, in the body shapes and poses of training
# scans) against the training people's real maps; and, for scale, held-out real people against
# the same, as they are and with their clothes' wrinkles smoothed away (the same scans, their
# surface found without the wrinkles): what a metric of detail must tell apart. The floor, the
# held-out real people's distance, is what "as close as real" reads: each entry is printed
# with its ratio to it.

# %% tags=["experiment"]
reading = feature_net.load()[1]["scan_normals"]
print(
    f"the world's network on {feature_net.SCAN_HELD_OUT[0]} held-out people (18 maps each): "
    f"bottom garment {reading['bottom']['accuracy']:.2f} (always guessing the commonest: "
    f"{reading['bottom']['chance']:.2f}), joints within {reading['joints_px']:.1f} pixels"
)
metrics = {
    "detail energy": detail_energy_features,
    "random high-pass": FeatureNet(),
    "world": lambda maps: feature_net.features("scan_normals", maps),
}
references = {k: net(real_all) for k, net in metrics.items()}
people = 2 if FAST else 8
held_out = stage.real_maps(people, first=coarse.SUBJECTS)
new_people = stage.sample_cache(model, codes, people, SUBJECTS)
unwrinkled = stage.unwrinkled_maps(people, coarse.SUBJECTS)
sets = {
    "real, held-out people": (held_out, None),
    "real, held-out, without wrinkles": (unwrinkled, None),
}
own_maps = {}
for name, (f, c) in fields.items():
    sampled = (
        None
        if f is None
        else shipped[name][1].sample(people, generator=torch.Generator().manual_seed(2))
    )
    with torch.no_grad():
        fakes = torch.cat(
            [
                render_normal_maps(f, new_people, i, sampled)
                for i in torch.arange(len(new_people.offsets) - 1).split(36)
            ]
        )
        own_maps[name] = render_normal_maps(f, cache, images, c)
    sets[name] = (fakes, normal_consistency(own_maps[name], real_all))
table = {
    name: {k: frechet_distance(net(maps), references[k]) for k, net in metrics.items()}
    for name, (maps, _) in sets.items()
}
floor = table["real, held-out people"]
print(
    "| normals | " + " | ".join(f"FD, {k} (x floor)" for k in metrics) + " | NC, training people |"
)
print("|---|---|---|---|---|")
for name, fd in table.items():
    nc = sets[name][1]
    print(
        f"| {name} | "
        + " | ".join(f"{fd[k]:.3g} ({fd[k] / floor[k]:.1f})" for k in metrics)
        + f" | {'-' if nc is None else f'{nc:.4f}'} |"
    )
for k in metrics:
    order = sorted(fields, key=lambda name: table[name][k])
    print(f"closest to the real maps on {k}, first to last: " + ", ".join(order))

# %% [markdown]
# Read the table row by row against the floor (held-out real people, 1.0 in each column):
#
# - **Without wrinkles.** A metric of detail must put the smoothed real maps far above the
#   floor. The detail energy does; the random high-pass network barely moves, and the world's
#   network puts them at the floor. A metric can only see what its features were made to see.
#   `python -m pipeline.detail_audit --part metric` measures the detail energy's separation on
#   32 held-out people, with blurred and noised maps beside (`out/detail_audit.md`). With this
#   notebook's few people the floor is itself noisy (fast mode's 2 people can put the smoothed
#   maps below it).
# - **The three normals.** gDNA's ablation (supp. Fig. 9) finds the adversarial detail closest
#   to real scans, before the coarse shape and the cosine-only detail; the last lines printed
#   are the order on this notebook's people on each metric. `python -m pipeline ablation`
#   measures the same on the detail energy with 24 new people, three samplings and two
#   trainings of each model, and reads an order only where a gap exceeds twice the spread
#   between seeds (`out/gdna_ablation.md`). It finds gDNA's order on the training people. On
#   new people the spread between samplings of people is as large as the gaps, and paired on
#   the same people the coarse shape comes first in every pair, then the adversarial detail,
#   then the cosine-only one: the field's texture, learned on 64 people in 2000 steps, carries
#   more energy at the finest scales than real cloth on shapes it has not seen (the same
#   happens with the training people's own detail codes, so the sampled codes are not the
#   cause).
# - **Normal consistency** on the training people: the cosine loss fixes the coarse shape's
#   errors where they are predictable (skirts) and raises it most; the adversarial loss trades
#   that away, and more, for its texture. Wrinkles drawn in the wrong places cost consistency
#   twice: the real ones are missing, and the drawn ones are where none are.
# - **On the world's features** the three normals sit close together: the same bodies, poses
#   and garments, which is all it reads.
#
# What does each detail model add to the coarse shape, and at which wavelengths? The radial
# power spectrum of section 2, now of the detail model's maps minus the coarse shape's on the
# training people (`pipeline.detail_metrics.detail_spectrum`: a 5 x 5 high-pass first), beside
# the held-out scans' maps minus the same scans without their wrinkles. A detail model also
# corrects the coarse shape at large scales (a skirt's flare, a shoulder), and that power can
# outweigh the wrinkles' even after the high-pass; the peak within the detail band, up to
# `DETAIL_BAND` = 16 pixels (the cell prints it in centimetres), leaves it out.

# %% tags=["experiment"]
added = {name: (own_maps[name], own_maps["coarse"]) for name in stage.CHECKPOINTS}
added["scans' wrinkles"] = (held_out, unwrinkled)
plt.figure(figsize=(6, 3.5))
for name, (maps, base) in added.items():
    frequencies, power = detail_spectrum(maps, base)
    plt.loglog(1 / frequencies, power, label=name)
    print(
        f"{name}: peak at {peak_wavelength(frequencies, power):.1f} pixels over the whole "
        f"spectrum, {peak_wavelength(frequencies, power, DETAIL_BAND):.1f} within the detail band"
    )
print(f"the detail band: up to {DETAIL_BAND} pixels, {DETAIL_BAND * pixel_cm:.0f} cm")
plt.axvline(DETAIL_BAND, color="k", lw=0.5, ls="--")
plt.xlabel("wavelength (pixels)")
plt.ylabel("power of what is added")
plt.legend(fontsize=8)
plt.show()

# %% [markdown]
# Read the printed peaks. Within the detail band the adversarial field's peak should sit near
# the scans' wrinkles, and the cosine field's has no such peak to find: it smooths, and within
# the band its spectrum is nearly flat. Over the whole spectrum a detail model's peak can be a
# correction of the coarse shape, far longer than any wrinkle: the cosine field's is.
# `python -m pipeline ablation` measures both peaks on its new people (`wavelengths_px` and
# `wavelengths_band_px` in `out/gdna_ablation.json`, their ratios to the scans' in
# `wavelength_ratio` and `wavelength_ratio_band`) and the power added in the wrinkle band
# against the scans' (`band_strength_ratio`): the adversarial detail has the scans'
# wavelength, within the band and over the whole spectrum, and their order of strength.
#
# ## Paper vs this course
#
# | | gDNA | this chapter |
# |---|---|---|
# | data | 588 scans (RenderPeople and 3DPeople, supp. Sec. 1.3), 18 views of 256 x 256 (Sec. 1.2) | 64 stick figures, 18 views of 128 x 128 |
# | networks | section 4's table, left column | section 4's table, right column |
# | discriminator loss | Eq. 7 as printed, $h(D(I)) - h(D(I_{real}))$: a sign lost inside $h$ | the intended $\mathrm{softplus}(D(I)) + \mathrm{softplus}(-D(I_{real}))$, as the official code |
# | R1 | Eq. 8 at the predicted maps $I$; Eq. 10, $\lambda_{R_1} = 10$ on $\lVert \nabla D \rVert^2$ (the official code: $\gamma = 10$ at the real maps) | at the real maps as the discriminator sees them, $\gamma$ by StyleGAN2-ADA's rule of thumb for 128 x 128 and batch 8, lazy every 16 steps |
# | what the discriminator sees | the whole map, outline included (the official code) | the pixels both maps cover, high-passed (`DiscriminatorInput`) |
# | schedule | the adversarial loss from the first step, on a field that starts crude | the discriminator alone for its first steps on a field that starts at the coarse shape (`DetailRecipe.warmup`) |
# | adversarial weight | 1 | `DetailRecipe.adversarial`, below 1: at 1 the field's texture carries more noise (`out/gdna_ablation.md` with `--adversarial`) |
# | code regulariser | Eq. 9, $10^{-3}$, printed on $z_{shape}$ | $10^{-3}$ on $z_{detail}$, the code this stage trains |
# | optimiser | Adam, $2 \times 10^{-3}$ (Sec. 1.2); the official code: (0.9, 0.999) for the field, (0, 0.99) for the discriminator | the same |
# | FID | pytorch-fid's Inception, 500 samples x 18 = 9000 fakes against 588 x 18 = 10584 reals (Sec. 2.1) | the detail energy's Frechet distance, 144 against 288 in this notebook |
# | training | about 1.5 days on 4 GPUs (the official README) | 2000 steps on two CPU threads |
#
# Chapter 6 learns avatars from 2D images alone, with volume rendering instead of a 3D scan.
#
# ## Recap
#
# - A per-pixel loss is minimised by the average of what it cannot predict; detail of random
#   phase averages to flat. A discriminator asks whether the output looks real instead.
# - The non-saturating losses are softplus terms of the logits; R1 penalises the
#   discriminator's gradient on real maps, lazily: every $k$ steps with $k$ times the weight.
# - A GAN step is two steps: the discriminator's on detached fakes, then the generator's
#   through a discriminator whose weights take no gradient.
# - What a discriminator is shown decides whether it can learn: on whole maps the wrinkles
#   drown in pose, view and shading; high-passed, they are most of what is left.
# - Normals move under blend skinning with $M^{-T}$, not $M$; they differ where bones blend.
# - Detail is measured, not only shown: the power spectrum says at which wavelengths a model
#   adds structure, and a Frechet distance is only as good as the features it compares.
#
# ## Questions (ungraded)
#
# 1. The toy's regressor is flat. What would an L1 regressor learn on the same data, and why?
# 2. Lazy R1 changes the penalty's weight on the steps it is on but not its average. Why can
#    that be harmless for the discriminator's training, and when might it not be?
# 3. Your step freezes the discriminator during the generator's step. What would go wrong, and
#    when, if it did not and the next discriminator step did not zero its gradients?
# 4. On the whole maps the discriminator stays near chance; high-passed, it learns. What else
#    could give it the wrinkles and not the pose (patches, a wider network, larger maps), and
#    how would you measure, before training any generator, whether it helped?
# 5. The world's feature network cannot tell wrinkled maps from smoothed ones. How would you
#    build features that can, without using the wrinkles' own parameters as labels?
#
# ## References
#
# - Chen et al., gDNA: Towards Generative Detailed Neural Avatars, 2022,
#   [arXiv:2201.04123](https://arxiv.org/abs/2201.04123): the detail stage (supp. Eqs. 5-10),
#   the normal aggregation (supp. Eq. 11), the ablation of supp. Fig. 9 and the 18 views of
#   supp. Sec. 1.2.
# - Goodfellow et al., Generative Adversarial Networks, 2014,
#   [arXiv:1406.2661](https://arxiv.org/abs/1406.2661): the non-saturating generator loss.
# - Mescheder et al., Which Training Methods for GANs do actually Converge?, 2018,
#   [arXiv:1801.04406](https://arxiv.org/abs/1801.04406): the R1 penalty on real data.
# - Karras et al., Analyzing and Improving the Image Quality of StyleGAN (StyleGAN2), 2020,
#   [arXiv:1912.04958](https://arxiv.org/abs/1912.04958): lazy regularisation and the
#   discriminator's blocks.
# - Heusel et al., GANs Trained by a Two Time-Scale Update Rule Converge to a Local Nash
#   Equilibrium, 2017, [arXiv:1706.08500](https://arxiv.org/abs/1706.08500): the Frechet
#   distance between feature Gaussians (FID).
# - Chen et al., SNARF, 2021, [arXiv:2104.03953](https://arxiv.org/abs/2104.03953): the
#   deformer through which the coarse shape is posed and ray marched.
#
# ## Design notes
#
# Lessons from building this chapter's world and models, for anyone who changes them.
#
# - **Check the detail against the sensor before training.** The world's wrinkles were first
#   shorter than 4 pixels a period of the 128 x 128 maps: aliased, they showed as a fine
#   checked texture that no model could learn. The wrinkles were lengthened until the
#   spectrum of section 2 put their peak above 4 pixels; `tests/test_spectrum.py` holds them
#   there.
# - **Give the field no frequencies the maps cannot show.** Detail models with a ninth encoding
#   frequency, trained on those first wrinkles, drew stripes: what the adversarial one added
#   peaked at a wavelength well under the scans' wrinkles' (measured with
#   `pipeline.detail_metrics.detail_wavelengths`). Eight frequencies reach the shortest
#   wrinkle and stop there (section 4's printout).
# - **Hide from the discriminator what the generator cannot change.** A discriminator that
#   sees the coarse outline pushes the field to paint over outline errors; cutting both maps to
#   the pixels both cover (`shared_figure`) removes that signal.
# - **Ask whether a discriminator can learn before asking a generator to fool it.** The first
#   shipped runs' discriminator stayed at chance for all 2000 steps, and the field it trained
#   drew only a faint texture. Trained alone against fixed fakes (`python -m pipeline.
#   detail_audit --part ladder`), it stayed at chance on whole maps at every learning rate and
#   R1 weight tried, with the outline visible, with the coarse map as extra channels, on
#   patches and four times wider; on high-passed maps it left chance within a few hundred
#   steps. A metric had to be checked the same way first: the feature distances of the first
#   ablations put real maps without their wrinkles at the floor (`--part metric`).

# %%
print(f"the notebook ran in {(time.time() - notebook_start) / 60:.1f} min")
