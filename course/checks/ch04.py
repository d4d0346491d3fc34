"""Checks of chapter 4, auto-decoding and gDNA's coarse stage."""

from __future__ import annotations

import functools

import numpy as np
import torch
from scipy.spatial import cKDTree

from course.checks.compare import as_tensor, call, worst
from course.exercises import CheckFailed, Exercise, run_check

_REFERENCE = (
    "avatarlib",
    "LatentCodes",
    "AdaIN",
    "instance_norm",
    "InstanceNorm3d",
    "sample_volume",
    "cKDTree",
    "KDTree",
    "mesh_distances",
    "surface_distances",
)

# the capstone may call the model's networks, but not the library's assembled pieces
_CAPSTONE_REFERENCE = _REFERENCE + (
    "ShapeGenerator",
    "CoarseModel",
    "occupancy_loss",
    "warp_loss",
    "hard_max",
    "train_coarse",
    "coarse_bootstrap",
    "fit_recipe",
    "descend",
)


def check_sample_codes(sample_codes) -> str:
    g = torch.Generator().manual_seed(0)
    spread = torch.tensor([0.1, 2.0, 0.5, 1.0, 0.01, 3.0], dtype=torch.float64)
    table64 = torch.randn(40, 6, generator=g, dtype=torch.float64) * spread + torch.arange(6.0)
    for dtype, n, scale in (
        (torch.float32, 5, 1.0),
        (torch.float64, 5, 1.0),
        (torch.float64, 3, 0.5),
    ):
        table = table64.to(dtype)
        name = f"sample_codes(codes ({str(dtype)[6:]}), {n}, {scale}, generator)"
        got = call(name, sample_codes, table, n, scale, torch.Generator().manual_seed(1))
        got = as_tensor(name, got, (n, 6))
        if got.dtype != dtype:
            hint = (
                " Was eps drawn as float64? A float64 tensor silently promotes the float32 "
                "mean and std: draw it with dtype=codes.dtype."
                if got.dtype == torch.float64
                else ""
            )
            raise CheckFailed(
                f"{name} returned {got.dtype}: expected the table's dtype, {dtype}.{hint}"
            )
        eps = torch.randn(n, 6, generator=torch.Generator().manual_seed(1), dtype=dtype).double()
        t = table.double().numpy()
        mean, std = t.mean(0), t.std(0, ddof=1)
        want = torch.as_tensor(mean + scale * std * eps.numpy())
        tol = (1e-6 if dtype == torch.float64 else 1e-5) * float(want.abs().max())
        (i, j), err = worst(got, want, item_dims=0)
        if err > tol:
            close = lambda other: float((got.double() - other).abs().max()) < tol
            if close(want - torch.as_tensor(mean)):
                hint = " The samples are centred on zero: add the codes' mean."
            elif close(torch.as_tensor(mean + scale * t.std(ddof=1) * eps.numpy())):
                hint = " One standard deviation for all dimensions: take it per dimension."
            elif close(torch.as_tensor(mean + scale * t.std(0) * eps.numpy())):
                hint = " Use the sample standard deviation (n - 1), torch's default."
            else:
                hint = (
                    " Expected mean + scale * std * eps per dimension, with eps = "
                    "torch.randn(n, Z, generator=generator, dtype=codes.dtype) drawn once."
                )
            raise CheckFailed(f"{name}: code {i}, dimension {j} is off by {err:.3g}.{hint}")
    return "mean + scale * std * eps per dimension, in the table's dtype (float32 and float64)"


def check_adain(adain) -> str:
    g = torch.Generator().manual_seed(2)
    h = 3 * torch.randn(2, 4, 2, 3, 4, generator=g, dtype=torch.float64) + 2
    gamma = torch.randn(2, 4, generator=g, dtype=torch.float64)
    beta = torch.randn(2, 4, generator=g, dtype=torch.float64)
    want = torch.cat(
        [
            torch.nn.functional.instance_norm(h[b : b + 1], weight=gamma[b], bias=beta[b], eps=1e-5)
            for b in range(2)
        ]
    )
    got = as_tensor("adain", call("adain", adain, h, gamma, beta), tuple(h.shape))
    (b, c), err = worst(got, want, item_dims=3)
    if err > 1e-6:
        cell = got[b, c]
        mean = ((cell - beta[b, c]) / gamma[b, c]).mean().item()
        if abs(mean) > 1e-3:
            hint = (
                f" After removing beta and gamma it has mean {mean:.3g}, not 0: normalise "
                "each sample and channel over the D, H, W axes only."
            )
        else:
            hint = (
                " Its spread is off: the variance is the biased one (divide by the number of "
                "cells), std = sqrt(var + 1e-5), gamma scales and beta shifts."
            )
        raise CheckFailed(f"sample {b}, channel {c} is off by {err:.3g}.{hint}")
    return "instance normalisation per sample and channel, scaled by gamma, shifted by beta"


def check_sample_features(sample_features) -> str:
    g = torch.Generator().manual_seed(3)
    bounds = torch.tensor([[-1.0, -0.5, 0.2], [1.0, 1.5, 0.6]], dtype=torch.float64)
    D, H, W = 3, 5, 4
    # a field linear in x, y, z: trilinear interpolation reproduces it exactly
    zs, ys, xs = (
        torch.linspace(float(bounds[0, a]), float(bounds[1, a]), n, dtype=torch.float64)
        for a, n in ((2, D), (1, H), (0, W))
    )
    Z, Y, X = torch.meshgrid(zs, ys, xs, indexing="ij")
    volume = torch.stack([X, 2 * Y, -3 * Z])[None].expand(2, -1, -1, -1, -1).contiguous()
    x = bounds[0] + torch.rand(2, 30, 3, generator=g, dtype=torch.float64) * (bounds[1] - bounds[0])
    got = as_tensor(
        "sample_features", call("sample_features", sample_features, volume, x, bounds), (2, 30, 3)
    )
    want = x * torch.tensor([1.0, 2.0, -3.0], dtype=torch.float64)
    (b, n), err = worst(got, want)
    if err > 1e-6:

        def lookup(grid, align_corners=True):
            out = torch.nn.functional.grid_sample(
                volume, grid[:, :, None, None], "bilinear", "border", align_corners
            )
            return out[..., 0, 0].transpose(1, 2)

        unit = (x - bounds[0]) / (bounds[1] - bounds[0])
        close = lambda other: float((got.double() - other).abs().max()) < 1e-6
        if close(lookup(2 * unit - 1, align_corners=False)):
            hint = (
                "With align_corners=False, -1 and 1 are the corner cells' outer edges; here the "
                "box corners are the corner cells' centres: align_corners=True."
            )
        elif close(lookup((2 * unit - 1).flip(-1))):
            hint = (
                "The grid's coordinates are in (z, y, x) order: grid_sample reads the last axis "
                "as (W, H, D), which are (x, y, z) here, so keep the points' own order."
            )
        elif any(close(lookup(g)) for g in (unit, x, (x - bounds[0]))):
            hint = (
                "The points were not mapped to [-1, 1]: bounds[0] goes to -1 and bounds[1] to "
                "1, that is 2 (x - lo) / (hi - lo) - 1."
            )
        else:
            hint = (
                "Map bounds to [-1, 1], keep the grid's last axis in (x, y, z) order, use "
                "align_corners=True, and return (B, N, C) (channels last)."
            )
        raise CheckFailed(
            f"a volume whose channels are x, 2y and -3z should give back those at the points; "
            f"point {[round(v, 3) for v in x[b, n].tolist()]} gave "
            f"{[round(v, 3) for v in got[b, n].tolist()]}, expected "
            f"{[round(v, 3) for v in want[b, n].tolist()]}. {hint}"
        )
    outside = torch.tensor([[[5.0, 0.5, 0.4]]], dtype=torch.float64).expand(2, -1, -1)
    got = as_tensor(
        "sample_features outside the box",
        call("sample_features", sample_features, volume, outside, bounds),
        (2, 1, 3),
    )
    if abs(float(got[0, 0, 0]) - 1.0) > 1e-6:
        raise CheckFailed(
            f"a point beyond the box's x = 1 face should take the face's value 1, "
            f"got {float(got[0, 0, 0]):.3g}: padding_mode='border'"
        )
    return "trilinear features of a linear field, border values outside"


def check_chamfer(chamfer_distance) -> str:
    g = np.random.default_rng(4)
    a, b = g.normal(size=(300, 3)), g.normal(size=(200, 3)) + 0.3
    d_ab, d_ba = cKDTree(b).query(a)[0], cKDTree(a).query(b)[0]
    want = 0.5 * (d_ab.mean() + d_ba.mean())
    got = call("chamfer_distance", chamfer_distance, torch.as_tensor(a), torch.as_tensor(b))
    try:
        got = float(got)
    except (TypeError, ValueError):
        raise CheckFailed(
            f"chamfer_distance should return a number, got {type(got).__name__}"
        ) from None
    if abs(got - want) > 1e-6:
        if abs(got - 0.5 * ((d_ab**2).mean() + (d_ba**2).mean())) < 1e-6:
            hint = " That is the mean squared distance: take the distances themselves."
        elif min(abs(got - d_ab.mean()), abs(got - d_ba.mean()), abs(got - want * 2)) < 1e-6:
            hint = " Average the two directions: half of (A to B) plus half of (B to A)."
        else:
            hint = " Each point's distance to the nearest point of the other set, averaged."
        raise CheckFailed(f"expected {want:.6f}, got {got:.6f}.{hint}")
    return "half the mean nearest distance A to B plus half B to A (checked with a k-d tree)"


def _adain(h, gamma, beta):
    """The check's own AdaIN, passed to the capstone in place of the student's."""
    mean = h.mean((2, 3, 4), keepdim=True)
    std = (h.var((2, 3, 4), keepdim=True, unbiased=False) + 1e-5).sqrt()
    return gamma[:, :, None, None, None] * (h - mean) / std + beta[:, :, None, None, None]


def _sample_features(volume, x, bounds):
    """The check's own trilinear lookup, passed to the capstone in place of the student's."""
    lo, hi = bounds[0].to(x), bounds[1].to(x)
    grid = (2 * (x - lo) / (hi - lo) - 1)[:, :, None, None]
    out = torch.nn.functional.grid_sample(
        volume, grid, mode="bilinear", padding_mode="border", align_corners=True
    )
    return out[..., 0, 0].transpose(1, 2)


class _MarkedSearch:
    """SNARF's search, then two things every real search meets, made certain: the first 3
    points of each scan get no root at all (every candidate invalid), and the invalid
    candidates lie at ``far`` (a search that failed leaves its point anywhere), where the
    occupancy is high."""

    def __init__(self, far):
        from avatarlib.snarf.search import SnarfSearch

        self.search, self.far = SnarfSearch(), far

    def __call__(self, posed, bones, weights_fn):
        corr, points = self.search(posed, bones, weights_fn)
        valid = corr.valid.clone()
        valid[:, :3] = False
        far = self.far.to(points)
        points = torch.where(valid[..., None], points, far)
        corr = corr._replace(valid=valid, points=torch.where(valid[..., None], corr.points, far))
        return corr, points


@functools.cache
def _tiny_problem():
    """A tiny coarse model (code 8, a 4-channel 8 x 16 x 16 volume), 5 codes and a batch of
    2 posed scans of 40 points each, with everything the loss needs."""
    from avatarlib.gdna.coarse import CoarseModel
    from avatarlib.gdna.generator import ShapeGenerator
    from avatarlib.gdna.warp import WarpField
    from avatarlib.snarf.occupancy import OccupancyNetwork
    from avatarlib.snarf.skinning_field import SkinningField
    from data_synth.body import stick_figure_body
    from data_synth.poses import sample_poses
    from data_synth.skeleton import DA_POSE, PARENTS
    from data_synth.subject import canonical_bones

    body = stick_figure_body()
    torch.manual_seed(0)
    da = torch.as_tensor(DA_POSE, dtype=torch.float32)[None]
    vertices = body(torch.zeros(1, 10), da).vertices[0]
    bounds = torch.stack([vertices.min(0).values - 0.15, vertices.max(0).values + 0.15])
    model = CoarseModel(
        PARENTS,
        bounds,
        8,
        ShapeGenerator(8, channels=(8, 4, 4), start=(2, 4, 4)),
        OccupancyNetwork(frequencies=2, width=32, depth=3, skips=(), cond_features=4),
        SkinningField(len(PARENTS), width=32, cond_features=8),
        WarpField(10, width=16),
        deformer=_MarkedSearch(torch.tensor([0.0, 0.0, 0.0])),
    )
    with torch.no_grad():
        for p in model.warp.parameters():  # not the identity, so that its loss has a gradient
            p.add_(1e-2 * torch.randn(p.shape))
        # the occupancy starts blind to the features (zero weights): make it read them, so
        # that the generator and the codes get a gradient from the first step
        model.occupancy.mlp.layers[0].parametrizations.weight.original1.add_(
            0.3 * torch.randn(model.occupancy.mlp.layers[0].parametrizations.weight.original1.shape)
        )
    codes = 0.1 * torch.randn(5, 8)
    rng = np.random.default_rng(0)
    B, N = 2, 40
    betas = torch.as_tensor(rng.normal(size=(B, 10)) * 0.5, dtype=torch.float32)
    poses = torch.as_tensor(sample_poses(rng, B, 0.4), dtype=torch.float32)
    bones = canonical_bones(body, betas, poses)[0]
    posed = body(betas, poses).vertices
    pick = torch.as_tensor(rng.choice(posed.shape[1], N), dtype=torch.long)
    batch = {
        "frames": torch.tensor([3, 1]),
        "points": posed[:, pick] + 0.03 * torch.randn(B, N, 3),
        "inside": (torch.rand(B, N) < 0.5) | (torch.arange(N) < 3),  # rootless points inside
        "bones": bones,
        "betas": betas,
        "vertices": body(betas, da.expand(B, -1, -1)).vertices[:, ::50],
        "neutral": vertices[::50],
    }
    return model, codes, batch


def _library_step(model, codes, optimiser, batch, code_reg, warp_weight, clip, **variant):
    """One step of the library's coarse training after the bootstrapping
    (avatarlib.gdna.coarse.train_coarse); ``variant`` builds the typical mistakes' losses."""
    from avatarlib.gdna.warp import warp_loss
    from avatarlib.snarf.occupancy import occupancy_loss

    z = codes[batch["frames"]]
    volume = model.generator(z)
    if variant.get("unmasked"):  # every candidate, the invalid ones too
        corr, points = model.deformer(
            batch["points"], batch["bones"], lambda x, b: model.skinning(x, z[b])
        )
        B, N, K, _ = points.shape
        logits = model.canonical(points.reshape(B, N * K, 3), z, batch["betas"], volume)
        logits = logits.view(B, N, K).amax(-1)
    else:
        logits = model(batch["points"], batch["bones"], z, batch["betas"], volume).logits
    logits = logits if variant.get("no_clamp") else logits.clamp_min(-50)
    bce = occupancy_loss(logits, batch["inside"])
    reg = z.square().mean()
    warp = warp_loss(model.warp, batch["vertices"], batch["neutral"], batch["betas"])
    loss = bce + code_reg * reg + warp_weight * warp
    if optimiser is not None:
        optimiser.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(
            [p for g in optimiser.param_groups for p in g["params"]], clip
        )
        optimiser.step()
    return {"loss": loss.item(), "bce": bce.item(), "reg": reg.item(), "warp": warp.item()}


def _bce_hint(got, model, codes, batch) -> str:
    with torch.no_grad():
        for variant, hint in (
            (
                {"no_clamp": True},
                "the logits are not clamped: clamp them at -50 (clamp_min) before the BCE, so "
                "that a point without any root gives a large but finite loss",
            ),
            (
                {"unmasked": True},
                "the invalid candidates took part in the max: set their logits to a very "
                "negative number (corr.valid is False there) before taking the max over K",
            ),
        ):
            if (
                abs(_library_step(model, codes, None, batch, 0, 0, 0, **variant)["bce"] - got)
                < 1e-5
            ):
                return hint
    return (
        "check each stage: the volume (the generator's constant, then per block: trilinear x 2 "
        "upsampling with align_corners=True, the convolution, AdaIN with gamma the first half "
        "of style(z) and beta the second, leaky ReLU; the last block without AdaIN), the warp "
        "of the candidates, the features read at the warped points, the hard max over valid "
        "candidates, the mean BCE"
    )


def check_auto_decoder_step(auto_decoder_step) -> str:
    import copy

    model, codes, batch = _tiny_problem()
    code_reg, warp_weight, clip, lr = 1e-3, 10.0, 0.1, 0.05
    runs = {}
    for who in ("library", "student"):
        m, c = copy.deepcopy(model), torch.nn.Parameter(codes.clone())
        runs[who] = (m, c, [], torch.optim.SGD([*m.parameters(), c], lr=lr))
    for step in range(2):
        m, c, logs, optimiser = runs["library"]
        logs.append(_library_step(m, c, optimiser, batch, code_reg, warp_weight, clip))
        m, c, logs, optimiser = runs["student"]
        args = (m, c, optimiser, batch, _adain, _sample_features, code_reg, warp_weight, clip)
        logs.append(call("auto_decoder_step", auto_decoder_step, *args))
        if step == 0:
            _compare_first_step(logs[0], runs, model, codes, batch, code_reg, warp_weight, clip)
    (ml, cl, logs_l, _), (ms, cs, logs_s, _) = runs["library"], runs["student"]
    err = max(
        float((p - q).detach().abs().max())
        for p, q in zip([*ms.parameters(), cs], [*ml.parameters(), cl])
    )
    if abs(logs_s[1]["loss"] - logs_l[1]["loss"]) > 1e-5 or err > 1e-6:
        raise CheckFailed(
            "the first step matches, the second does not: the gradients of the first step were "
            "still there. Zero them (optimiser.zero_grad()) before loss.backward()."
        )
    return (
        "BCE (hard max over valid roots), code regulariser and warp loss (gDNA supp. Eq. 4), "
        "gradients clipped, two optimiser steps: the library's losses, codes and parameters"
    )


def _compare_first_step(got, runs, model, codes, batch, code_reg, warp_weight, clip):
    keys = ("loss", "bce", "reg", "warp")
    if not isinstance(got, dict) or not all(k in got for k in keys):
        raise CheckFailed(
            f"auto_decoder_step should return a dict with keys {keys} (floats), got "
            f"{got if not isinstance(got, dict) else sorted(got)}"
        )
    try:
        got = {k: float(got[k]) for k in keys}
    except (TypeError, ValueError):
        raise CheckFailed("auto_decoder_step: the losses should be numbers (use .item())") from None
    want = runs["library"][2][0]
    z = codes[batch["frames"]]
    if abs(got["reg"] - want["reg"]) > 1e-6 * max(1.0, want["reg"]):
        if abs(got["reg"] - z.square().sum().item()) < 1e-5:
            hint = "that is the sum of squares: take the mean over the batch's codes and dimensions"
        elif abs(got["reg"] - codes.square().mean().item()) < 1e-7:
            hint = "that is the whole table's: take the codes of the batch's scans only"
        else:
            hint = "the mean square of the batch's codes, codes[frames]"
        raise CheckFailed(
            f"reg is {got['reg']:.6g}, expected {want['reg']:.6g}: {hint} (gDNA supp. Eq. 4's "
            "L_reg,shape, weight code_reg)."
        )
    if abs(got["warp"] - want["warp"]) > 1e-6 * max(1.0, want["warp"]):
        raise CheckFailed(
            f"warp is {got['warp']:.6g}, expected {want['warp']:.6g}: the mean square of "
            "model.warp(batch['vertices'], batch['betas']) - batch['neutral'] over vertices and "
            "coordinates (gDNA supp. Eq. 3)."
        )
    if abs(got["bce"] - want["bce"]) > 2e-6 * max(1.0, want["bce"]):
        hint = _bce_hint(got["bce"], model, codes, batch)
        raise CheckFailed(f"bce is {got['bce']:.6f}, expected {want['bce']:.6f}: {hint}.")
    if abs(got["loss"] - want["loss"]) > 1e-5:
        raise CheckFailed(
            f"the parts are right but loss is {got['loss']:.6f}, expected {want['loss']:.6f}: "
            "loss = bce + code_reg * reg + warp_weight * warp (gDNA supp. Eq. 4)."
        )
    (ml, cl, _, _), (ms, cs, _, _) = runs["library"], runs["student"]
    if (cs - codes).abs().max() == 0:
        raise CheckFailed(
            "the losses are right, but the codes did not move: take the batch's codes by "
            "indexing the table itself (codes[frames]), not a detached copy, and step the "
            "optimiser after loss.backward()."
        )
    params = [p for p in ms.parameters()] + [cs]
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        raise CheckFailed(
            "the losses are right, but no gradient reached the parameters: call loss.backward()."
        )
    norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
    if norm > clip * (1 + 1e-3):
        raise CheckFailed(
            f"the gradient norm is {norm:.3g}, above clip = {clip}: clip the gradients of all "
            "the optimiser's parameters together (torch.nn.utils.clip_grad_norm_) after "
            "loss.backward() and before optimiser.step()."
        )
    for (name, p), q in zip(ms.named_parameters(), ml.parameters()):
        err = float((p - q).detach().abs().max())
        if err > 1e-6:
            hint = (
                "is the generator run as the library runs it (AdaIN after the constant and "
                "after every convolution but the last, leaky ReLU after each)?"
                if name.startswith("generator")
                else "one backward pass of the total loss, the gradients clipped together, "
                "then optimiser.step()."
            )
            raise CheckFailed(
                f"the losses are right, but after the step model.{name} is off by {err:.3g}: {hint}"
            )
    err = float((cs - cl).detach().abs().max())
    if err > 1e-6:
        raise CheckFailed(
            f"the losses are right, but after the step the codes are off by {err:.3g}."
        )


EXERCISES = {
    "sample_codes": Exercise(
        "sample_codes",
        "sample_codes",
        2,
        check_sample_codes,
        _REFERENCE,
        "new codes from the learned ones",
    ),
    "adain": Exercise(
        "adain", "adain", 2, check_adain, _REFERENCE, "adaptive instance normalisation"
    ),
    "sample_features": Exercise(
        "sample_features",
        "sample_features",
        2,
        check_sample_features,
        _REFERENCE,
        "trilinear lookup in the feature volume",
    ),
    "chamfer": Exercise(
        "chamfer", "chamfer_distance", 2, check_chamfer, _REFERENCE, "the Chamfer distance"
    ),
    "auto_decoder_step": Exercise(
        "auto_decoder_step",
        "auto_decoder_step",
        4,
        check_auto_decoder_step,
        _CAPSTONE_REFERENCE,
        "one auto-decoder training step of the coarse stage (capstone)",
    ),
}

check = functools.partial(run_check, EXERCISES)
