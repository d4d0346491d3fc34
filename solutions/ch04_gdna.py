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
# `AVATAR_FAST=1` runs everything fast.

# %%
from course import setup_notebook

FAST = setup_notebook()  # CPU settings for a Jupyter kernel, before torch loads; AVATAR_FAST

import dataclasses
import os
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
from torch import nn

from avatarlib.gdna_coarse import CoarseRecipe
from avatarlib.gdna_warp import warp_error
from course.checks.ch04 import check
from data_synth.body import stick_figure_body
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
body = stick_figure_body()
torch.manual_seed(0)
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
toy["auto-decoder"] = [
    toy_iou(auto_decoder, table.detach(), toy_train),
    toy_iou(auto_decoder, toy_fit_codes(auto_decoder, toy_test, fit_steps), toy_test),
]
for name, (train_iou, test_iou) in toy.items():
    print(f"{name:>13}: IoU on its training ellipses {train_iou:.3f}, on new ones {test_iou:.3f}")
print(
    f"({toy_steps} steps each, {time.time() - start:.0f} s; new codes of the auto-decoder: "
    f"{fit_steps} steps of optimisation)"
)

# %% [markdown]
# The encoder answers a new shape in one pass; the auto-decoder pays an optimisation for it, and
# in exchange each shape gets the code that fits it best: compare the printed IoUs, on the
# training ellipses and on new ones.
# A table of codes is also what gDNA samples from: new people are codes drawn from the
# distribution of the learned ones, a Gaussian per dimension,
#
# $$z = \mu + s\,\sigma \odot \epsilon, \qquad \epsilon \sim \mathcal{N}(0, I),$$
#
# with $\mu$ and $\sigma$ the mean and the (sample, $n - 1$) standard deviation of each code
# dimension over the table, and $s \le 1$ a scale that trades variety for typical shapes.
#
# **Exercise 1.** Write `sample_codes(codes, n, scale, generator)`: codes (S, Z) the learned
# table, returns (n, Z). Draw $\epsilon$ as `torch.randn(n, Z, generator=generator)`.


# %%
# EXERCISE sample_codes
def sample_codes(codes, n, scale, generator):
    """n new codes from the per-dimension Gaussian of the learned codes (S, Z)."""
    # BEGIN SOLUTION
    mean, std = codes.mean(0), codes.std(0)
    return mean + scale * std * torch.randn(n, codes.shape[1], generator=generator)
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
# `avatarlib.gdna_generator` holds the same two pieces (`AdaIN`, `sample_volume`) and the generator.
# The course trains it on a CPU, so everything is scaled down from gDNA (`pipeline.coarse`):
#
# | | gDNA | this course |
# |---|---|---|
# | shape code | 64 | 32 |
# | generator constant | 256 x 2 x 8 x 8 | 32 x 2 x 8 x 8 |
# | generator channels | 256 -> 128 -> 64 -> 64 | 32 -> 16 -> 16 |
# | feature volume | 64 x 16 x 64 x 64 | 16 x 16 x 32 x 32, 45 cm to spare in depth (skirts) |
# | occupancy MLP | 4 x 256 on (gamma(x), features), L = 4 | 5 x 128, skip at 2, L = 4 |
# | skinning / warp MLPs | 4 x 128 | 4 x 64 |
# | batch | 16 scans x (2000 + 250) points | 4 scans x (500 + 62) points |
# | training | 300 epochs, 12 hours on 4 GPUs | 300 + 8000 steps, 51 min with 2 threads |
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
    f"BCE {np.mean([h['bce'] for h in info['history'][-200:]]):.3f}"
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
# The generator's volume is fixed in space, but people differ in height by 30 cm. gDNA moves
# each canonical point of a body of shape $\beta$ to the neutral body's space first, with a
# learned residual field $x_n = x + d(x, \beta / 10)$, and reads the volume there. The warp is
# trained alongside, with weight 10, to map the body model's vertices of shape $\beta$ onto the
# neutral ones (the warp loss, `avatarlib.gdna_warp.warp_loss`); the clothes then ride along.
#
# The warp depends on the body model alone, so the course fits it alone first
# (`avatarlib.gdna_coarse.fit_warp`, 3000 steps, half a minute) and then **freezes** it
# (`CoarseRecipe.freeze_warp`). gDNA trains it on with the rest, and so did this course's first
# model: in joint training the BCE uses the warp too (moving canonical points is one more way to
# fit a scan), a warp loss of squared metres times 10 is too weak to hold it, and the warp drifted
# from 3 mm of mean vertex error after its fit to 18.7 mm (`python -m pipeline evaluate` of that
# model, `warp_error_mm`). What the warp leaves undone, the code and the generator must absorb,
# which mixes body size into the clothing: that model's sleeves followed $\beta_1$ (section 5).
# How well does the shipped model's warp do? Vertices of 200 random body shapes, Da-pose:

# %%
betas = torch.as_tensor(
    np.stack([sample_betas(np.random.default_rng(i), 10) for i in range(200)]), dtype=torch.float32
)
da = torch.as_tensor(DA_POSE, dtype=torch.float32)[None]
neutral = body(torch.zeros(1, 10), da).vertices[0]
with torch.no_grad():
    shaped = body(betas, da.expand(200, -1, -1)).vertices
before = (shaped - neutral).norm(dim=-1).mean().item()
after = warp_error(model.warp, shaped, neutral, betas).item()
print(
    f"mean distance to the neutral body's vertex: {1000 * before:.1f} mm unwarped, "
    f"{1000 * after:.1f} mm warped (frozen after its fit: {info['recipe']['freeze_warp']})"
)

# %% [markdown]
# ## 4. Training the coarse stage
#
# One training step (`avatarlib.gdna_coarse.train_coarse`): draw a batch of scans and their codes, run
# the generator once, and sum
#
# - the posed occupancy BCE: each posed point's canonical candidates from the SNARF search with
#   the code-conditioned skinning field, each warped to the neutral space and read from the
#   volume, the largest logit kept (gDNA takes the hard max, also in training);
# - $10^{-3}$ times the mean square of the batch's codes;
# - 10 times the warp loss on the batch's bodies;
# - in the first steps, SNARF's bootstrapping losses (chapter 3) in each scan's canonical space.
#
# A short run from scratch shows the start of it (the shipped model ran 8300 steps of this):

# %% tags=["experiment"]
scans = load_population(8 if FAST else 64, progress=not FAST)
short = (
    CoarseRecipe(steps=4, warmup=4, bootstrap_steps=2, batch=2, points=100, warp_steps=10)
    if FAST
    else dataclasses.replace(
        coarse.RECIPE, steps=250, warmup=150, bootstrap_steps=100, warp_steps=1000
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
# (section 3). The course's first model, whose warp drifted to 18.7 mm, had sleeves that
# followed $\beta_1$: 15 % of their variance on the 6 x 5 grid of `python -m pipeline evaluate`,
# and 75 % on this notebook's 3 x 3. The arm's thickness it left undone was taken up by the
# code and the generator, and read as sleeve. With the frozen warp, `python -m pipeline
# evaluate` gives the shipped model's shares on 6 codes x 5 values of $\beta_1$
# (`out/gdna_evaluation.md`). A 3 x 3 grid is a small sample: a share here can move by
# several points between runs.
#
# ## 6. Fitting a new scan
#
# A scan of a person the model never saw, in a known pose: find the code and the body size whose
# posed occupancy matches the scan's labelled points (gDNA supp. Sec. 1.5). Adam at $10^{-2}$ on
# $(z, \beta)$ against the BCE plus $\lambda\,\|z\|^2$, the networks fixed, from 8 random codes
# at once (`avatarlib.gdna_coarse.fit_scan`); then each of the 8 is meshed, reposed and compared with
# the scan, and the one with the lowest **Chamfer distance** wins. gDNA's $\lambda$ is 50; with
# our BCE (a mean over points) that pulls every fit to the mean person (with the course's
# first model, 15.5 mm of Chamfer distance on a held-out scan against 7.7 mm with
# $\lambda = 1$, the course's default). The Chamfer distance:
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
# | training | Adam 1e-3 (supp. Sec. 1.2); about 12 hours on 4 GPUs (the official README) | Adam 3e-3, 51 minutes with 2 threads on this project's 2-core machine (`python -m pipeline train`) |
# | warp | trained with the rest, weight 10 (supp. Eqs. 3-4) | fitted alone first (3000 steps), then frozen |
# | bootstrapping | first epoch, bone weight 1, joint weight 10 (supp. Eqs. 1-2 and 4) | a 300-step warm-up, then as chapter 3 |
# | meshing | MISE at 256^3 (supp. Sec. 1.4, which also times 512^3) | MISE 32 -> 128 |
# | fitting | 8 starts, 500 steps of Adam 1e-2, regulariser 50, best by Chamfer distance (supp. Sec. 1.5) | 8 starts, 500 steps, regulariser 1 |
# | fitting here | | 4 starts, 150 steps |
#
# The next stage of gDNA (chapter 5) adds the detail the coarse surface smooths away: wrinkles,
# as predicted normals trained with an adversarial loss.
