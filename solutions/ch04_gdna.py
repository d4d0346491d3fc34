# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
#   course:
#     chapter: ch04
# ---

# %% [markdown]
# # Chapter 4: auto-decoding and gDNA's coarse stage
#
# Chapter 3 learned one person from 40 scans of that person. gDNA (Chen et al. 2022) learns a
# *space* of clothed people from scans of many people, each seen once, in one pose: a model you
# can sample new people from, change the body size of, repose, and fit to a new scan. Each scan
# gets a **shape code** $z$, learned with the networks (**auto-decoding**); a 3D **generator**
# turns $z$ into a feature volume that the occupancy network reads; the skinning field depends
# on $z$; and a **warp** moves bodies of every size $\beta$ to one neutral size, so that the
# code has to hold only what the body model cannot: the clothes and the hair.
#
# | exercise | function | points |
# |---|---|---|
# | 1 | `sample_codes`: new codes from the learned ones | 2 |
# | 2 | `adain`: adaptive instance normalisation | 2 |
# | 3 | `sample_features`: trilinear lookup in the feature volume | 2 |
# | 4 | `chamfer_distance`: the fitting score | 2 |
# | 5 | `auto_decoder_step`: one training step of the coarse stage (capstone) | 4 |
#
# **What the exercises may not call.** Using the reference in an exercise cell scores zero for
# that exercise:
#
# - modules: `avatarlib` (importing it, or anything reached through it);
# - functions and classes: the library's `LatentCodes`, `AdaIN`, `sample_volume`,
#   `mesh_distances` and `surface_distances`; PyTorch's `instance_norm` and `InstanceNorm3d`;
#   the k-d trees `cKDTree` and `KDTree` (scipy's, scikit-learn's), however they are imported or
#   reached.
#
# The rest of `torch` (`grid_sample` included) and `numpy` are yours to use. Names you choose
# yourself are always fine: a variable or helper of your own called `adain` or `tree` is your
# code, not the reference.
#
# The capstone (exercise 5) may call the model's networks (`model.occupancy`, `model.skinning`,
# `model.warp`, the layers inside `model.generator`) and its search `model.deformer`, but not
# the assembled pieces: `model(...)`, `model.canonical`, `model.generator(z)` itself (the
# library's `ShapeGenerator`, `CoarseModel`), `occupancy_loss`, `warp_loss`, `hard_max`,
# `train_coarse`, `coarse_bootstrap`, `fit_recipe`, `descend`.
#
# **Objectives.** After this chapter you can:
# - explain what auto-decoding buys against an encoder, and measure it on a toy;
# - write the pieces of gDNA's shape generator: code sampling, AdaIN, the trilinear lookup;
# - assemble one training step of gDNA's coarse stage from them (supp. Eq. 4) and check it
#   against the library's;
# - measure shape-code against body-size disentanglement, and fit the model to a new scan.
#
# **Prerequisites.** Chapter 2 (the SNARF search, here `model.deformer`) and chapter 3
# (occupancy networks, the BCE, bootstrapping, MISE); PyTorch autograd and optimisers; the
# normal distribution and the sample standard deviation.
#
# **Time** (an estimate): section 1, 15 min; section 2, 30 min; section 3, 10 min; section 4
# (the capstone), 45 min; sections 5 to 7, 30 min; about 2 h 10 min in all, plus the
# notebook's own running time in student mode (printed at the end).
#
# `AVATAR_FAST=1` runs everything fast.

# %%
from course import setup_notebook, world_body

FAST = setup_notebook()  # CPU settings for a Jupyter kernel, before torch loads; AVATAR_FAST

import copy
import dataclasses
import os
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
from torch import nn

from avatarlib.gdna.coarse import CoarseRecipe, train_coarse
from avatarlib.gdna.latent_codes import LatentCodes
from avatarlib.gdna.warp import warp_error
from avatarlib.snarf.sampling import sample_scans
from avatarlib.training import cosine_schedule
from course.checks.ch04 import check
from data_synth.identity import sample_betas
from data_synth.render import render_meshes
from data_synth.scans import scan_set, subject
from data_synth.skeleton import DA_POSE
from data_synth.subject import load_population
from pipeline import coarse, measure
from pipeline.pictures import bone_colours

OUT = "out/ch04"
os.makedirs(OUT, exist_ok=True)
RES = 32 if FAST else 128  # meshing resolution (MISE from 32^3)
body = world_body()  # the stick figure: the world's scans and pictures are made of it
torch.manual_seed(0)
notebook_start = time.time()
print(f"fast mode: {FAST}")

# %% [markdown]
# ## 1. Auto-decoding against an encoder
#
# A model of many shapes needs a code per shape. An **encoder** computes it from the data (a
# network from the scan's points to $z$); an **auto-decoder** (DeepSDF, Park et al. 2019) has no
# encoder: the codes are free parameters, one row of a table per training shape, optimised with
# the decoder by the same loss. At test time a new shape's code is found by optimisation, the
# decoder fixed. gDNA auto-decodes: an encoder of raw posed scans would have to undo the pose and
# the body size itself, and it caps how well the training shapes fit by what one forward pass can
# see.
#
# A toy makes the difference concrete: 64 ellipses in 2D (two radii and an angle), a decoder
# $f(x, z)$ from a point and a code to an occupancy logit, trained once with a PointNet-style
# encoder (a shared MLP on labelled points, then the max over points) and once with a code table.


# %%
def ellipses(n, generator):
    """(n, 3): radii in [0.2, 0.8] and an angle per ellipse."""
    u = torch.rand(n, 3, generator=generator)
    return torch.stack([0.2 + 0.6 * u[:, 0], 0.2 + 0.6 * u[:, 1], np.pi * u[:, 2]], 1)


def ellipse_points(shapes, n, generator):
    """(S, n, 2) points uniform in [-1, 1]^2 and (S, n) inside labels."""
    x = 2 * torch.rand(len(shapes), n, 2, generator=generator) - 1
    c, s = shapes[:, 2:].cos(), shapes[:, 2:].sin()
    u, v = c * x[..., 0] + s * x[..., 1], -s * x[..., 0] + c * x[..., 1]
    return x, (u / shapes[:, :1]) ** 2 + (v / shapes[:, 1:2]) ** 2 < 1


def mlp(a, b, width=64):
    return nn.Sequential(
        nn.Linear(a, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(), nn.Linear(width, b)
    )


g = torch.Generator().manual_seed(0)
toy_train, toy_test = ellipses(64, g), ellipses(16, g)
decode = lambda net, x, z: net(torch.cat([x, z[:, None].expand(-1, x.shape[1], -1)], -1))[..., 0]
toy_steps, Z = (100 if FAST else 2000), 8


def toy_iou(net, z, shapes):
    x, inside = ellipse_points(shapes, 4096, torch.Generator().manual_seed(1))
    with torch.no_grad():
        pred = decode(net, x, z) > 0
    return ((pred & inside).sum(1) / (pred | inside).sum(1)).mean().item()


def toy_fit_codes(net, shapes, steps):
    """Auto-decoding at test time: codes optimised, decoder fixed."""
    z = torch.zeros(len(shapes), Z, requires_grad=True)
    opt = torch.optim.Adam([z], lr=1e-2)
    for _ in range(steps):
        x, inside = ellipse_points(shapes, 256, g)
        loss = nn.functional.binary_cross_entropy_with_logits(decode(net, x, z), inside.float())
        opt.zero_grad()
        loss.backward()
        opt.step()
    return z.detach()


torch.manual_seed(0)
encoder, enc_decoder = nn.ModuleDict({"point": mlp(3, 64), "out": mlp(64, Z)}), mlp(2 + Z, 1)


def encode(x, inside):
    return encoder["out"](encoder["point"](torch.cat([x, inside[..., None].float()], -1)).amax(1))


auto_decoder, table = mlp(2 + Z, 1), nn.Parameter(torch.zeros(64, Z))
opt_enc = torch.optim.Adam([*encoder.parameters(), *enc_decoder.parameters()], lr=1e-3)
opt_auto = torch.optim.Adam([*auto_decoder.parameters(), table], lr=1e-3)
start = time.time()
for _ in range(toy_steps):
    pick = torch.randint(64, (16,), generator=g)
    x, inside = ellipse_points(toy_train[pick], 256, g)
    for net, z, opt in (
        (enc_decoder, encode(x, inside), opt_enc),
        (auto_decoder, table[pick], opt_auto),
    ):
        loss = nn.functional.binary_cross_entropy_with_logits(decode(net, x, z), inside.float())
        loss = loss + 1e-3 * z.square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
probe = {
    split: ellipse_points(s, 256, torch.Generator().manual_seed(2))
    for split, s in (("train", toy_train), ("test", toy_test))
}
with torch.no_grad():
    toy = {
        "encoder": [
            toy_iou(enc_decoder, encode(*probe[s]), shapes)
            for s, shapes in (("train", toy_train), ("test", toy_test))
        ]
    }
fit_steps = 20 if FAST else 300
test_codes = toy_fit_codes(auto_decoder, toy_test, fit_steps)
toy["auto-decoder"] = [
    toy_iou(auto_decoder, table.detach(), toy_train),
    toy_iou(auto_decoder, test_codes, toy_test),
]
for name, (train_iou, test_iou) in toy.items():
    print(f"{name:>13}: IoU on its training ellipses {train_iou:.3f}, on new ones {test_iou:.3f}")
print(
    f"({toy_steps} steps each, {time.time() - start:.0f} s; new codes of the auto-decoder: "
    f"{fit_steps} steps of optimisation)"
)
if not FAST:  # the trend the text below reads: the code table fits its own shapes better
    assert toy["auto-decoder"][0] > toy["encoder"][0], toy

# the same results as pictures: 3 training and 3 new ellipses, the truth and both models
u = torch.linspace(-1, 1, 96)
pixels = torch.stack(torch.meshgrid(u, u, indexing="xy"), -1).reshape(1, -1, 2)
shown = [("train", i) for i in range(3)] + [("test", i) for i in range(3)]
fig, axes = plt.subplots(3, 6, figsize=(11, 5.6))
with torch.no_grad():
    for col, (split, i) in enumerate(shown):
        shapes = (toy_train if split == "train" else toy_test)[i : i + 1]
        c, s_ = shapes[0, 2].cos(), shapes[0, 2].sin()
        a, b = pixels[0, :, 0], pixels[0, :, 1]
        truth = ((c * a + s_ * b) / shapes[0, 0]) ** 2 + ((-s_ * a + c * b) / shapes[0, 1]) ** 2 < 1
        z_enc = encode(*(t[i : i + 1] for t in probe[split]))
        z_auto = (table if split == "train" else test_codes)[i : i + 1]
        images = (
            truth,
            decode(enc_decoder, pixels, z_enc)[0] > 0,
            decode(auto_decoder, pixels, z_auto)[0] > 0,
        )
        for row, image in enumerate(images):
            axes[row, col].imshow(image.reshape(96, 96).numpy(), origin="lower", cmap="gray")
            axes[row, col].set_xticks([])
            axes[row, col].set_yticks([])
        axes[0, col].set_title(f"{'training' if split == 'train' else 'new'} ellipse {i}")
for row, name in enumerate(("truth", "encoder", "auto-decoder")):
    axes[row, 0].set_ylabel(name)
plt.tight_layout()
plt.show()

# %% [markdown]
# The encoder answers a new shape in one pass; the auto-decoder pays an optimisation for it, and
# in exchange each shape gets the code that fits it best: compare the printed IoUs, on the
# training ellipses and on new ones, and the pictures (rows: the true ellipse, the encoder's,
# the auto-decoder's): look for where the encoder's shapes miss the radii or the angle.
# A table of codes is also what gDNA samples from: new people are codes drawn from the
# distribution of the learned ones, a Gaussian per dimension,
#
# $$z = \mu + s\,\sigma \odot \epsilon, \qquad \epsilon \sim \mathcal{N}(0, I),$$
#
# with $\mu$ and $\sigma$ the mean and the (sample, $n - 1$) standard deviation of each code
# dimension over the table, and $s \le 1$ a scale that trades variety for typical shapes.
#
# **Exercise 1.** Write `sample_codes(codes, n, scale, generator)`: codes (S, Z) the learned
# table, returns (n, Z) in the table's dtype (float32 or float64). Draw $\epsilon$ once, as
# `torch.randn(n, Z, generator=generator, dtype=codes.dtype)`.


# %%
# EXERCISE sample_codes
def sample_codes(codes, n, scale, generator):
    """n new codes from the per-dimension Gaussian of the learned codes (S, Z)."""
    # BEGIN SOLUTION
    mean, std = codes.mean(0), codes.std(0)
    eps = torch.randn(n, codes.shape[1], generator=generator, dtype=codes.dtype)
    return mean + scale * std * eps
    # END SOLUTION


# %%
check("sample_codes", sample_codes)

# %% [markdown]
# ## 2. The shape generator
#
# gDNA's code does not enter the occupancy network directly. A 3D generator (StyleGAN-like)
# turns it into a **feature volume** over the canonical body: a learned constant volume, then
# blocks of trilinear upsampling, a 3x3x3 convolution, **AdaIN** and a leaky ReLU. AdaIN
# (Huang and Belongie 2017) is where the code acts: each channel of each sample is normalised
# over space, then scaled and shifted by numbers predicted from the code,
#
# $$\mathrm{AdaIN}(h, z) = \gamma(z)\,\frac{h - \mathrm{mean}(h)}{\mathrm{std}(h)} + \beta(z),$$
#
# with the mean and the (biased) variance over the volume's $D \times H \times W$ cells, and
# $\mathrm{std} = \sqrt{\mathrm{var} + 10^{-5}}$.
#
# **Exercise 2.** Write `adain(h, gamma, beta)`: h (B, C, D, H, W), gamma and beta (B, C),
# returns (B, C, D, H, W).


# %%
# EXERCISE adain
def adain(h, gamma, beta):
    """Normalise each channel of each sample over space, then scale by gamma and shift by beta."""
    # BEGIN SOLUTION
    mean = h.mean((2, 3, 4), keepdim=True)
    std = (h.var((2, 3, 4), keepdim=True, unbiased=False) + 1e-5).sqrt()
    return gamma[:, :, None, None, None] * (h - mean) / std + beta[:, :, None, None, None]
    # END SOLUTION


# %%
check("adain", adain)

# %% [markdown]
# The occupancy network reads the volume at a canonical point by **trilinear interpolation**.
# PyTorch's `grid_sample` does it, with two traps: it takes coordinates in $[-1, 1]$ (here the
# corners of `bounds`, the centres of the corner cells: `align_corners=True`), and for a volume
# (B, C, D, H, W) its last grid axis holds the coordinate along W, then H, then D. In gDNA's
# volume x runs along W, y along H and z, the body's thin axis, along D.
#
# **Exercise 3.** Write `sample_features(volume, x, bounds)`: volume (B, C, D, H, W), points x
# (B, N, 3), bounds (2, 3) the box corners; returns (B, N, C). Points outside the box take the
# value of the nearest face (`padding_mode="border"`).
#
# <details><summary>Hint 1</summary>
#
# Three steps: map each coordinate from [lo, hi] to [-1, 1]; call `grid_sample` with a grid
# shaped like a tiny volume of points; bring the result back to (B, N, C).
# </details>
#
# <details><summary>Hint 2</summary>
#
# A grid of shape (B, N, 1, 1, 3) gives an output (B, C, N, 1, 1): drop the two unit axes
# and swap C and N. Keep the points' (x, y, z) order in the grid's last axis: that is the
# (W, H, D) order that `grid_sample` reads.
# </details>


# %%
# EXERCISE sample_features
def sample_features(volume, x, bounds):
    """Trilinear features (B, N, C) of the volume at points x (B, N, 3)."""
    # BEGIN SOLUTION
    grid = 2 * (x - bounds[0]) / (bounds[1] - bounds[0]) - 1  # (B, N, 3) in [-1, 1]
    out = nn.functional.grid_sample(
        volume, grid[:, :, None, None], mode="bilinear", padding_mode="border", align_corners=True
    )
    return out[..., 0, 0].transpose(1, 2)
    # END SOLUTION


# %%
check("sample_features", sample_features)

# %% [markdown]
# `avatarlib.gdna.generator` holds the same two pieces (`AdaIN`, `sample_volume`) and the generator.
# The course trains it on a CPU, so everything is scaled down from gDNA (`pipeline.coarse`):
#
# | | gDNA | this course |
# |---|---|---|
# | shape code | 64 | 32 |
# | generator constant | 256 x 2 x 8 x 8 | 32 x 2 x 8 x 8 |
# | generator channels | 256 -> 128 -> 64 -> 64 | 32 -> 16 -> 16 |
# | feature volume | 64 x 16 x 64 x 64 | 16 x 16 x 32 x 32, more room in depth (skirts) |
# | occupancy MLP | 4 x 256 on (gamma(x), features), L = 4 | 5 x 128, skip at 2, L = 4 |
# | skinning / warp MLPs | 4 x 128 | 4 x 64 |
# | batch | 16 scans x (2000 + 250) points | 4 scans x (500 + 62) points |
# | training | 300 epochs, 12 hours on 4 GPUs | 300 + 8000 steps with 2 threads |
# | optimiser | Adam 1e-3 | Adam 3e-3, cosine decay |
#
# The model shipped with the course (`checkpoints/gdna_coarse.pt`) was trained by
# `python -m pipeline train` on 64 subjects of the stick-figure world, one random pose each.
# Here is one slice (z = 0) through the first feature channel of the volume for three of its
# training codes: the code reshapes the whole volume.

# %%
model, codes, info = coarse.load()
print(
    f"the shipped model: {len(info['history'])} steps, {len(codes.codes)} codes; final posed "
    f"BCE {np.mean([h['bce'] for h in info['history'][-200:]]):.3f}; the volume spans the "
    f"neutral body with {', '.join(f'{100 * m:.0f}' for m in coarse.MARGIN)} cm to spare "
    "along x, y, z"
)
identities = [subject(0, i) for i in range(len(codes.codes))]
with torch.no_grad():
    volumes = model.generator(codes.codes[:3])
fig, axes = plt.subplots(1, 3, figsize=(10, 3.3))
for ax, v, i in zip(axes, volumes, range(3)):
    ax.imshow(v[0, v.shape[1] // 2].numpy(), origin="lower", cmap="magma")
    ax.set_title(f"scan {i}: {identities[i].bottom}, sleeves {identities[i].sleeve:.1f}")
    ax.set_axis_off()
plt.show()

# %% [markdown]
# ## 3. The warp: one neutral body for every size
#
# The generator's volume is fixed in space, but people differ in height (the cell below
# prints by how much among 200 bodies of the world's prior). gDNA moves
# each canonical point of a body of shape $\beta$ to the neutral body's space first, with a
# learned residual field $x_n = x + d(x, \beta / 10)$, and reads the volume there. The warp is
# trained alongside, with weight 10, to map the body model's vertices of shape $\beta$ onto the
# neutral ones (the warp loss, `avatarlib.gdna.warp.warp_loss`); the clothes then ride along.
#
# The warp depends on the body model alone, so the course fits it alone first
# (`avatarlib.gdna.coarse.fit_warp`, 3000 steps) and then **freezes** it
# (`CoarseRecipe.freeze_warp`); gDNA trains it on with the rest. Why the course freezes it is
# a lesson of the "Design notes" at the end. How well does the shipped model's warp do?
# Vertices of 200 random body shapes, Da-pose:

# %%
betas = torch.as_tensor(
    np.stack([sample_betas(np.random.default_rng(i), 10) for i in range(200)]), dtype=torch.float32
)
da = torch.as_tensor(DA_POSE, dtype=torch.float32)[None]
neutral = body(torch.zeros(1, 10), da).vertices[0]
with torch.no_grad():
    shaped = body(betas, da.expand(200, -1, -1)).vertices
heights = shaped[..., 1].amax(1) - shaped[..., 1].amin(1)
print(
    f"heights of the 200 bodies: {heights.min():.2f} to {heights.max():.2f} m, a spread of "
    f"{100 * (heights.max() - heights.min()):.0f} cm"
)
before = (shaped - neutral).norm(dim=-1).mean().item()
after = warp_error(model.warp, shaped, neutral, betas).item()
print(
    f"mean distance to the neutral body's vertex: {1000 * before:.1f} mm unwarped, "
    f"{1000 * after:.1f} mm warped (frozen after its fit: {info['recipe']['freeze_warp']})"
)

# %% [markdown]
# ## 4. Training the coarse stage
#
# One training step (`avatarlib.gdna.coarse.train_coarse`): draw a batch of scans and their
# codes, run the generator once, and sum (gDNA supp. Eq. 4)
#
# $$\mathcal{L}_\text{coarse} = \mathcal{L}_\text{occ} + \lambda_\text{warp}\mathcal{L}_\text{warp}
#   + \lambda_\text{reg}\,\mathcal{L}_\text{reg} \;\big(+\;\lambda_\text{bone}\mathcal{L}_\text{bone}
#   + \lambda_\text{joint}\mathcal{L}_\text{joint}\text{ in the first steps}\big):$$
#
# - $\mathcal{L}_\text{occ}$, the posed occupancy BCE: each posed point's canonical candidates
#   from the SNARF search with the code-conditioned skinning field, each warped to the neutral
#   space and read from the volume, the largest logit over the valid candidates kept (gDNA
#   takes the hard max, also in training);
# - $\mathcal{L}_\text{warp}$ (supp. Eq. 3), weight 10: the warped body-model vertices of the
#   batch's shapes against the neutral body's, a mean square;
# - $\mathcal{L}_\text{reg}$, weight $10^{-3}$: the mean square of the batch's codes, which
#   keeps the table near the origin, where new codes are drawn;
# - in the first steps only, SNARF's bootstrapping losses (supp. Eqs. 1-2, chapter 3) in each
#   scan's canonical space, switched off afterwards.
#
# The gradient reaches the codes too: that is auto-decoding. The networks and the codes share
# one Adam optimiser, and the gradients of all of them are clipped together at norm 0.1 before
# each step.
#
# **Exercise 5 (capstone).** Write `auto_decoder_step(model, codes, optimiser, batch, adain,
# sample_features, code_reg=1e-3, warp_weight=10.0, clip=0.1)`: one step after the
# bootstrapping, with **your** `adain` and `sample_features` passed in. It returns the floats
# `{"loss", "bce", "reg", "warp"}` and leaves the model and the codes stepped.
#
# - `model`: a `CoarseModel`. `model.generator` holds `constant` (1, C, D, H, W), `style_in`
#   (the AdaIN of the constant), `convs` (one 3D convolution per block), `styles` (the AdaIN of
#   every block but the last) and `activation` (the leaky ReLU); each AdaIN layer's `.style` is
#   the linear map from a code to its 2C numbers, $\gamma$ the first C and $\beta$ the last C.
#   The generator: $h$ = activation(AdaIN(constant, z)); then per block: trilinear upsampling
#   x 2 (`align_corners=True`), the convolution, AdaIN (not in the last block), activation.
#   `model.deformer(posed, bones, weights_fn)` is chapter 2's search: it returns `corr` (with
#   `corr.valid` (B, N, K)) and the candidates (B, N, K, 3) carrying the implicit gradient;
#   `weights_fn(x, rows)` gives the weights (M, J) of points x (M, 3) that belong to scans
#   `rows` (M,): `model.skinning(x, z[rows])`. `model.warp(x, betas)` maps (B, M, 3) to the
#   neutral space, `model.occupancy(x, features)` maps (M, 3) and (M, C) to logits (M,), and
#   `model.bounds` is the box of the volume.
# - `codes`: the table (S, Z), a parameter the optimiser holds; `optimiser`: over the model's
#   parameters and the codes.
# - `batch`: a dict of `frames` (B,) the scans' rows in the table, `points` (B, N, 3) posed
#   points and `inside` (B, N) their labels, `bones` (B, J, 4, 4), `betas` (B, K), `vertices`
#   (B, V, 3) the body model's canonical vertices of those shapes and `neutral` (V, 3) the
#   neutral body's.
#
# Give invalid candidates a logit of $-10^4$ before the max, and clamp the max at $-50$ before
# the BCE (a point without any root: a large, finite loss), as the library does.
#
# <details><summary>Hint 1</summary>
#
# Four stages, in order: the codes of the batch (`z = codes[batch["frames"]]`, an index of the
# table itself so that its rows get a gradient) and the volume from them; the posed logits;
# the three losses and their weighted sum; the optimiser step (zero the gradients, backward,
# clip, step).
# </details>
#
# <details><summary>Hint 2</summary>
#
# A small helper `modulate(layer, h)` that computes `gamma, beta = layer.style(z).chunk(2, 1)`
# and returns `adain(h, gamma, beta)` makes the generator four lines. For the logits, flatten
# the candidates to (B, N K, 3): warp them with the batch's `betas`, read the features there
# with `sample_features(volume, warped, model.bounds)`, run the occupancy on the (B N K, 3)
# warped points and (B N K, C) features, reshape to (B, N, K), mask, take the max over K.
# </details>
#
# <details><summary>Hint 3</summary>
#
# The BCE is `binary_cross_entropy_with_logits` of the clamped max against `inside.float()`;
# the regulariser `z.square().mean()`, the warp loss the mean square of
# `model.warp(vertices, betas) - neutral`. Clip with `torch.nn.utils.clip_grad_norm_` over every
# parameter of `optimiser.param_groups`, after `loss.backward()`, before `optimiser.step()`.
# </details>


# %%
# EXERCISE auto_decoder_step
def auto_decoder_step(
    model,
    codes,
    optimiser,
    batch,
    adain,
    sample_features,
    code_reg=1e-3,
    warp_weight=10.0,
    clip=0.1,
):
    """One step of gDNA's coarse stage after the bootstrapping (supp. Eq. 4); the losses."""
    # BEGIN SOLUTION
    z = codes[batch["frames"]]  # (B, Z): rows of the table itself, so the codes learn
    G = model.generator

    def modulate(layer, h):  # gamma and beta from the code, then your AdaIN
        gamma, beta = layer.style(z).chunk(2, 1)
        return adain(h, gamma, beta)

    h = G.activation(modulate(G.style_in, G.constant.expand(len(z), -1, -1, -1, -1)))
    for i, conv in enumerate(G.convs):
        h = nn.functional.interpolate(h, scale_factor=2, mode="trilinear", align_corners=True)
        h = conv(h)
        if i < len(G.styles):  # the last block has no AdaIN
            h = modulate(G.styles[i], h)
        h = G.activation(h)
    weights_fn = lambda x, rows: model.skinning(x, z[rows])
    corr, points = model.deformer(batch["points"], batch["bones"], weights_fn)
    B, N, K, _ = points.shape
    warped = model.warp(points.reshape(B, N * K, 3), batch["betas"])
    features = sample_features(h, warped, model.bounds)  # (B, N K, C)
    logits = model.occupancy(warped.reshape(-1, 3), features.reshape(B * N * K, -1))
    logits = logits.view(B, N, K).masked_fill(~corr.valid, -1e4).amax(-1)  # hard max
    bce = nn.functional.binary_cross_entropy_with_logits(
        logits.clamp_min(-50), batch["inside"].float()
    )
    reg = z.square().mean()
    warp = (model.warp(batch["vertices"], batch["betas"]) - batch["neutral"]).square().mean()
    loss = bce + code_reg * reg + warp_weight * warp
    optimiser.zero_grad()
    loss.backward()
    params = [p for group in optimiser.param_groups for p in group["params"]]
    nn.utils.clip_grad_norm_(params, clip)
    optimiser.step()
    return {"loss": loss.item(), "bce": bce.item(), "reg": reg.item(), "warp": warp.item()}
    # END SOLUTION


# %%
check("auto_decoder_step", auto_decoder_step)

# %% [markdown]
# **Your step beside the library's.** From the shipped model and its codes, a few steps of
# `train_coarse` (with the bootstrapping and the warp's pre-fit off, and the warp trained, as
# in your step) and the same number of steps of your `auto_decoder_step`, built from your
# `adain` and `sample_features`, on the same batches (the same random seed, drawn in the
# same order), with the same Adam and learning-rate schedule. With correct pieces the two runs
# are the same computation: their losses agree to float precision, step after step. (The
# point is the agreement, not the descent: a fresh Adam moves every parameter by about its
# learning rate in its first steps, whatever the gradient's size, so a trained model's loss
# can rise first.)

# %% tags=["experiment"]
scans = load_population(8 if FAST else 64, progress=not FAST)
side_steps = 2 if FAST else 5
side = CoarseRecipe(
    steps=side_steps,
    warmup=0,
    bootstrap_steps=0,
    bootstrap_after=0.0,
    warp_steps=0,
    freeze_warp=False,
    batch=4,
    points=500,
    lr=1e-4,
)
da = torch.as_tensor(DA_POSE, dtype=torch.float32)[None]
neutral_v = body(torch.zeros(1, 10), da).vertices[0, ::10]


def side_start():
    """A copy of the shipped model and a table of its first codes, one per scan loaded."""
    m = copy.deepcopy(model)
    table = LatentCodes(len(scans.near), codes.codes.shape[1])
    with torch.no_grad():
        table.codes.copy_(codes.codes[: len(scans.near)])
    return m, table


start = time.time()
lib_model, lib_codes = side_start()
torch.manual_seed(7)
lib_history = train_coarse(
    lib_model, lib_codes, scans, body, torch.as_tensor(DA_POSE), side, progress=False
)
my_model, my_codes = side_start()
optimiser = torch.optim.Adam([*my_model.parameters(), my_codes.codes], lr=side.lr)
schedule = cosine_schedule(optimiser, side.steps)
torch.manual_seed(7)  # the library's draws, in its order: the scans, then their points
my_history = []
for _ in range(side.steps):
    frames = torch.randint(len(scans.near), (side.batch,))
    points, inside = sample_scans(
        scans.near, scans.near_inside, scans.box, scans.box_inside, frames, side.points
    )
    betas = scans.betas[frames]
    batch = {
        "frames": frames,
        "points": points,
        "inside": inside,
        "bones": scans.bones[frames],
        "betas": betas,
        "vertices": body(betas, da.expand(len(frames), -1, -1)).vertices[:, ::10],
        "neutral": neutral_v,
    }
    my_model.train()
    my_history.append(
        auto_decoder_step(my_model, my_codes.codes, optimiser, batch, adain, sample_features)
    )
    schedule.step()
print(f"{side.steps} steps of each in {time.time() - start:.0f} s")
print(" step   library loss   your loss")
for step, (a, b) in enumerate(zip(lib_history, my_history)):
    print(f"{step:5d}   {a['loss']:12.6f}   {b['loss']:9.6f}")
gap = max(abs(a["loss"] - b["loss"]) for a, b in zip(lib_history, my_history))
drift = (my_codes.codes - lib_codes.codes).abs().max().item()
print(
    f"largest loss difference {gap:.2g}, codes apart by {drift:.2g} after the steps: "
    + ("the same computation" if gap < 1e-4 and drift < 1e-4 else "they differ: see the checks")
)
fig, ax = plt.subplots(figsize=(5, 3))
ax.plot([h["loss"] for h in lib_history], "o-", label="library (train_coarse)")
ax.plot([h["loss"] for h in my_history], "x--", label="your auto_decoder_step")
ax.set_xlabel("step")
ax.set_ylabel("loss (supp. Eq. 4)")
ax.legend()
plt.show()

# %% [markdown]
# A short run from scratch shows the start of training, with the warp's pre-fit and the
# bootstrapping (the shipped model ran 8300 steps of this):

# %% tags=["experiment"]
short = (
    CoarseRecipe(steps=4, warmup=4, bootstrap_steps=2, batch=2, points=100, warp_steps=10)
    if FAST
    else dataclasses.replace(
        coarse.RECIPE, steps=150, warmup=100, bootstrap_steps=100, warp_steps=500
    )
)
start = time.time()
_, _, history = coarse.train(scans, short, progress=not FAST)
print(f"{short.warmup} + {short.steps} steps in {time.time() - start:.0f} s")
fig, axes = plt.subplots(1, 2, figsize=(10, 3))
axes[0].plot([h["bce"] for h in history if "bce" in h], lw=0.6, label="this run")
axes[0].set_title("posed BCE")
axes[0].set_xlabel("step after the warm-up")
shipped = [h["bce"] for h in info["history"] if "bce" in h]
axes[1].plot(np.convolve(shipped, np.ones(50) / 50, "valid"), lw=0.8)
axes[1].set_title("posed BCE of the shipped model (mean of 50 steps)")
axes[1].set_xlabel("step after the warm-up")
plt.show()

# %% [markdown]
# ## 5. New people
#
# A new person is a code from the Gaussian of the learned codes and a body shape from the
# world's prior. Its canonical mesh comes from MISE (chapter 3), its skinning weights from the
# code-conditioned field, and any pose is then plain LBS of the vertices: no search. Colours
# blend the bones' colours by the predicted weights.


# %%
def person(z, betas, resolution=RES):
    """Canonical mesh of the person (z (1, Z), betas (1, K)): vertices (V, 3), faces, colours."""
    mesh = model.mesh(z, betas, coarse.body_bounds(body, betas), resolution)
    vertices = torch.as_tensor(mesh.vertices)
    with torch.no_grad():
        weights = model.weights(vertices, z.expand(len(vertices), -1))
    return vertices, mesh.faces, bone_colours(weights)


rng = np.random.default_rng(0)
new_codes = codes.sample(5, generator=torch.Generator().manual_seed(0))
start = time.time()
people = [
    person(new_codes[i : i + 1], torch.as_tensor(sample_betas(rng), dtype=torch.float32)[None])
    for i in range(5)
]
print(f"5 people sampled and meshed at {RES}^3 in {time.time() - start:.1f} s")
plt.figure(figsize=(12, 3.5))
plt.imshow(
    render_meshes(
        [(v.numpy(), f, c) for v, f, c in people],
        size=(1100, 320),
        spacing=1.9,
        view=(0.2, 0.1, 1.0),
    )
)
plt.axis("off")
plt.show()

# %% [markdown]
# **Interpolation.** Codes between two training people, $z_t = (1 - t) z_a + t z_b$, body shape
# fixed at the neutral one: a skirt becomes trousers, sleeves grow, through shapes no scan had.

# %% tags=["experiment"]
pair = [i for i, idt in enumerate(identities) if idt.bottom == "skirt"][:1] + [
    i for i, idt in enumerate(identities) if idt.bottom == "trousers" and idt.sleeve > 0.8
][:1]
zero = torch.zeros(1, 10)
za, zb = codes.codes[pair[0]].detach(), codes.codes[pair[1]].detach()
steps = np.linspace(0, 1, 3 if FAST else 5)
frames = [person(((1 - t) * za + t * zb)[None], zero) for t in steps]
plt.figure(figsize=(12, 3.5))
plt.imshow(
    render_meshes(
        [(v.numpy(), f, c) for v, f, c in frames],
        size=(1100, 320),
        spacing=1.9,
        view=(0.2, 0.1, 1.0),
    )
)
plt.title(f"training scan {pair[0]} to scan {pair[1]}")
plt.axis("off")
plt.show()

# %% [markdown]
# **Shape code against body size** (gDNA supp. Fig. 10): rows share a code, columns share
# $\beta_1$ (height) at $-2$, $0$ and $2$. If the two are disentangled, the clothes stay along a
# row and the body size along a column. Measured: the height of each mesh, and the garment
# measurements of `pipeline.measure` (the skirt's fill between the thighs, the fraction of the
# arm in a sleeve, long hair behind the neck), read from the model's inside test.

# %% tags=["experiment"]
grid_codes = codes.sample(3, generator=torch.Generator().manual_seed(5))
heights = np.zeros((3, 3))
garments = {}
tiles = []
for r in range(3):
    for c, b1 in enumerate((-2.0, 0.0, 2.0)):
        betas = torch.zeros(1, 10)
        betas[0, 0] = b1
        v, f, col = person(grid_codes[r : r + 1], betas)
        heights[r, c] = measure.height(v)
        garments[r, c] = measure.model_garments(model, grid_codes[r : r + 1], betas)
        tiles.append((v.numpy(), f, col))
rows = [
    render_meshes(tiles[3 * r : 3 * r + 3], size=(600, 300), spacing=1.9, view=(0.2, 0.1, 1.0))
    for r in range(3)
]
plt.figure(figsize=(7, 10))
plt.imshow(np.concatenate(rows))
plt.axis("off")
plt.show()
print("height (m), rows = codes, columns = beta_1 -2, 0, 2:\n", heights.round(3))
for name in measure.GARMENTS:
    table = np.array([[garments[r, c][name] for c in range(3)] for r in range(3)])
    print(f"{name}:\n", table.round(2))


slope = np.polyfit(np.tile([-2.0, 0.0, 2.0], 3), heights.ravel(), 1)[0]
print(
    f"height: {measure.variance_share(heights, 1):.0%} of its variance follows beta_1, "
    f"{measure.variance_share(heights, 0):.0%} the code; {1000 * slope:.0f} mm per unit of beta_1"
)
for name in measure.GARMENTS:
    table = np.array([[garments[r, c][name] for c in range(3)] for r in range(3)])
    print(
        f"{name}: {measure.variance_share(table, 0):.0%} of its variance follows the code, "
        f"{measure.variance_share(table, 1):.0%} beta_1"
    )

# %% [markdown]
# Read the shares printed above. Height should follow $\beta_1$ alone (at the printed slope,
# whatever the code), and the garments the code alone: the warp moves every body to the neutral
# size first, so the volume holds only what the body model cannot. This needs a warp that holds
# (section 3, and the Design notes). `python -m pipeline evaluate` gives the shipped model's
# shares on 6 codes x 5 values of $\beta_1$
# (`out/gdna_evaluation.md`). A 3 x 3 grid is a small sample: a share here can move by
# several points between runs.
#
# ## 6. Fitting a new scan
#
# A scan of a person the model never saw, in a known pose: find the code and the body size whose
# posed occupancy matches the scan's labelled points (gDNA supp. Sec. 1.5). Adam at $10^{-2}$ on
# $(z, \beta)$ against the BCE plus $\lambda\,\|z\|^2$, the networks fixed, from 8 random codes
# at once (`avatarlib.gdna.coarse.fit_scan`); then each of the 8 is meshed, reposed and compared with
# the scan, and the one with the lowest **Chamfer distance** wins. gDNA's $\lambda$ is 50
# (supp. Sec. 1.5); with our BCE (a mean over points) that pulls every fit towards the mean
# person, so the course's default is $\lambda = 1$ (the Design notes). The Chamfer distance:
#
# $$d_C(A, B) = \tfrac12\Big(\tfrac{1}{|A|}\sum_{a \in A} \min_{b \in B} \|a - b\| +
#   \tfrac{1}{|B|}\sum_{b \in B} \min_{a \in A} \|a - b\|\Big)$$
#
# between points sampled on the two surfaces (not squared: metres).
#
# **Exercise 4.** Write `chamfer_distance(a, b)`: a (N, 3), b (M, 3), returns a float.


# %%
# EXERCISE chamfer
def chamfer_distance(a, b):
    """Symmetric mean nearest-neighbour distance between two point sets."""
    # BEGIN SOLUTION
    d = torch.cdist(a.double(), b.double())
    return 0.5 * (d.min(1).values.mean() + d.min(0).values.mean()).item()
    # END SOLUTION


# %%
check("chamfer", chamfer_distance)

# %% [markdown]
# `pipeline.measure.fit_coarse` runs the whole fit; `fit_naked_body` is the baseline, the body
# model alone in the scan's pose with its shape fitted to the scan's surface. Scores: Chamfer
# distance and normal consistency (the mean $|n \cdot n'|$ of matched points, both ways) against
# the true scan mesh. `python -m pipeline evaluate` writes the table over 4 held-out scans
# (`out/gdna_evaluation.md`, gDNA's 8 starts and 500 steps); here one scan and a shorter fit:

# %% tags=["experiment"]
held_out = scan_set(1, 0, first=len(codes.codes), n_near=20_000, n_box=2_500, n_surface=0)[0]
start = time.time()
fitted = measure.fit_coarse(
    model, codes, held_out, starts=2 if FAST else 4, steps=3 if FAST else 150, resolution=RES
)
naked = measure.fit_naked_body(held_out, steps=10 if FAST else 200)
print(f"fitted in {time.time() - start:.0f} s")
for name, result in (("gDNA coarse", fitted), ("naked body", naked)):
    d = result["distances"]
    print(
        f"{name:>12}: Chamfer {1000 * d.chamfer:.1f} mm, normal consistency "
        f"{d.normal_consistency:.3f}"
    )
identity = subject(0, len(codes.codes))
print(
    f"the scan: {identity.bottom}, sleeves {identity.sleeve:.2f}; true beta_1 "
    f"{identity.betas[0]:.2f}, fitted {fitted['betas'][0, 0]:.2f}"
)
plt.figure(figsize=(9, 3.6))
plt.imshow(
    render_meshes(
        [
            (held_out["vertices"], held_out["faces"], None),
            (fitted["vertices"].numpy(), fitted["faces"], None),
            (naked["vertices"].numpy(), naked["faces"], None),
        ],
        size=(800, 320),
        spacing=1.4,
    )
)
plt.title("scan, gDNA coarse fit, naked body fit")
plt.axis("off")
plt.show()

# %% [markdown]
# Compare the two printed Chamfer distances: the coarse model can draw the clothes, the naked
# body cannot, so on a clothed scan the fit should come closer (in fast mode, 3 steps, it has
# barely moved). Compare the fitted $\beta_1$ with the true one too: code and body size can
# trade against each other wherever the warp and the generator overlap, so the fit need not
# find the scan's body size to find its surface.
#
# ## 7. Closing experiment: are the samples as varied as the people?
#
# Garment measurements of 50 new people (20 in this notebook) against the 64 training subjects'
# true figures. A model that collapsed to an average person would give one value each; a
# faithful one the training set's spread.

# %% tags=["experiment"]
n = 4 if FAST else 20
rng = np.random.default_rng(1)
sampled = [
    measure.model_garments(
        model, z[None], torch.as_tensor(sample_betas(rng), dtype=torch.float32)[None]
    )
    for z in codes.sample(n, generator=torch.Generator().manual_seed(1))
]
truth = [measure.true_garments(idt) for idt in identities[: n if FAST else 64]]
fig, axes = plt.subplots(1, 3, figsize=(12, 3))
for ax, name in zip(axes, measure.GARMENTS):
    bins = np.linspace(0, 1, 11)
    ax.hist([t[name] for t in truth], bins, alpha=0.5, density=True, label="training subjects")
    ax.hist([s[name] for s in sampled], bins, alpha=0.5, density=True, label="samples")
    ax.set_title(name)
axes[0].legend()
plt.show()
for name in measure.GARMENTS:
    t, s = [x[name] for x in truth], [x[name] for x in sampled]
    print(
        f"{name:>9}: training mean {np.mean(t):.2f} (sd {np.std(t):.2f}), samples mean "
        f"{np.mean(s):.2f} (sd {np.std(s):.2f})"
    )

# %% [markdown]
# Compare the printed means and spreads: a collapsed model gives one value per garment, a
# faithful one the training set's spread. Where the means differ, remember how new codes are
# drawn: a per-dimension Gaussian ignores how the code dimensions move together, so its
# samples need not follow the mixture that the 64 codes form (gDNA samples with the same
# per-dimension Gaussian). `python -m pipeline evaluate` measures 50 samples
# (`out/gdna_evaluation.md`).
#
# ## Paper vs this course
#
# | | gDNA | this chapter |
# |---|---|---|
# | data | 588 scans from RenderPeople and 3DPeople (supp. Sec. 1.3); the official code's released model was trained on its list of 474 RenderPeople scans | 64 stick-figure subjects |
# | poses and shapes | registered SMPL parameters from AGORA (supp. Sec. 1.3) | exact |
# | networks | section 2's table, left column (supp. Sec. 1.1 and Fig. 1: 64-d codes, 4 frequencies) | section 2's table, right column |
# | training | Adam 1e-3 (supp. Sec. 1.2); about 12 hours on 4 GPUs (the official README) | Adam 3e-3, 2 threads on this project's 2-core machine (`python -m pipeline train`) |
# | warp | trained with the rest, weight 10 (supp. Eqs. 3-4) | fitted alone first (3000 steps), then frozen |
# | bootstrapping | first epoch, bone weight 1, joint weight 10 (supp. Eqs. 1-2 and 4) | a 300-step warm-up, then as chapter 3 |
# | meshing | MISE at 256^3 (supp. Sec. 1.4, which also times 512^3) | MISE 32 -> 128 |
# | fitting | 8 starts, 500 steps of Adam 1e-2, regulariser 50, best by Chamfer distance (supp. Sec. 1.5) | 8 starts, 500 steps, regulariser 1 |
# | fitting here | | 4 starts, 150 steps |
#
# The next stage of gDNA (chapter 5) adds the detail the coarse surface smooths away: wrinkles,
# as predicted normals trained with an adversarial loss.
#
# ## Recap
# - An auto-decoder has no encoder: each training shape's code is a free parameter, learned
#   with the decoder by the same loss; a new shape's code is found by optimisation.
# - gDNA's code acts through a 3D generator: a constant volume modulated by AdaIN, upsampled and
#   convolved, read by trilinear interpolation at canonical points.
# - A warp learned from the body model alone moves every body size to one neutral body, so the
#   code has to hold only the clothes and the hair.
# - One training step is supp. Eq. 4: the posed BCE through the SNARF search (hard max over
#   valid roots), the warp loss and the code regulariser, all the parameters and the batch's
#   codes stepped together.
# - New people are codes from a per-dimension Gaussian of the learned ones; a new scan is
#   fitted by optimising its code and body shape against its occupancy.
#
# ## Questions (ungraded)
# 1. The toy's encoder fits its training ellipses worse than the auto-decoder. Which of the two
#    would you rather have for 10 000 new shapes a second, and what would you change to close
#    the gap?
# 2. Why does the code regulariser matter for sampling new people from a Gaussian, and what
#    would happen to the samples with a weight of 0?
# 3. In the hard max over candidates, only one candidate of each point gets a gradient. What
#    does this mean for the skinning field early in training, and how do the bootstrapping
#    losses help?
# 4. The warp's loss uses only the naked body's vertices. What could go wrong for a skirt far
#    from any vertex?
# 5. A per-dimension Gaussian ignores how code dimensions move together. How would you sample
#    from the codes' full covariance instead, and how would you tell which sampler is better?
#
# ## References
# - Chen, Jiang, Song, Tang, Hilliges, Geiger, *gDNA: Towards Generative Detailed Neural
#   Avatars*, 2022, [arXiv:2201.04123](https://arxiv.org/abs/2201.04123): the coarse stage
#   (Sec. 3), supp. Eqs. 1-4 (the losses of the capstone), supp. Sec. 1.5 (fitting) and
#   supp. Fig. 10 (shape against size).
# - Park, Florence, Straub, Newcombe, Lovegrove, *DeepSDF: Learning Continuous Signed Distance
#   Functions for Shape Representation*, 2019, [arXiv:1901.05103](https://arxiv.org/abs/1901.05103):
#   auto-decoding (section 1).
# - Chen, Zheng, Black, Hilliges, Geiger, *SNARF: Differentiable Forward Skinning for Animating
#   Non-Rigid Neural Implicit Shapes*, 2021, [arXiv:2104.03953](https://arxiv.org/abs/2104.03953):
#   the correspondence search and the bootstrapping losses the coarse stage reuses.
# - Mescheder, Oechsle, Niemeyer, Nowozin, Geiger, *Occupancy Networks: Learning 3D
#   Reconstruction in Function Space*, 2019, [arXiv:1812.03828](https://arxiv.org/abs/1812.03828):
#   the occupancy BCE.
# - Karras, Laine, Aittala, Hellsten, Lehtinen, Aila, *Analyzing and Improving the Image Quality
#   of StyleGAN*, 2020, [arXiv:1912.04958](https://arxiv.org/abs/1912.04958): the style-modulated
#   generator that gDNA's 3D generator follows.
#
# ## Design notes
#
# Lessons from building the course's model, kept because each one changed a default:
#
# - **Freeze the warp after fitting it alone.** gDNA trains the warp with everything else. In
#   joint training the BCE uses the warp too (moving canonical points is one more way to fit a
#   scan), and a warp loss of squared metres times 10 is too weak to hold it: a model trained
#   that way let its warp drift several times further from the neutral body than its fit had
#   left it (`python -m pipeline evaluate` reports `warp_error_mm`). What the warp leaves
#   undone, the code and the generator absorb, which mixes body size into the clothing: that
#   model's sleeves followed $\beta_1$ in the shape-against-size grid of section 5. Hence
#   `fit_warp`, then `CoarseRecipe.freeze_warp`.
# - **Mind the scale of a regulariser's weight.** gDNA's fitting weight of 50 on $\|z\|^2$ was
#   set against its BCE; against a BCE that is a mean over points it pulled the fits to the mean
#   person and roughly doubled the Chamfer distance on a held-out scan. A weight copied from a
#   paper carries the paper's normalisation with it.
# - **Give the volume room for what the body model lacks.** A box that cuts the flared skirts
#   leaves the occupancy beyond it to the border features, and meshes come out open; the
#   volume spans the body with more room in depth (`pipeline.coarse.MARGIN`).

# %%
print(f"the notebook ran in {time.time() - notebook_start:.0f} s")
