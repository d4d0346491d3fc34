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


def check_sample_codes(sample_codes) -> str:
    g = torch.Generator().manual_seed(0)
    table = torch.randn(40, 6, generator=g, dtype=torch.float64) * torch.tensor(
        [0.1, 2.0, 0.5, 1.0, 0.01, 3.0], dtype=torch.float64
    ) + torch.arange(6.0)
    for n, scale in ((5, 1.0), (3, 0.5)):
        got = as_tensor(
            f"sample_codes(codes, {n}, {scale}, generator)",
            call("sample_codes", sample_codes, table, n, scale, torch.Generator().manual_seed(1)),
            (n, 6),
        )
        eps = torch.randn(n, 6, generator=torch.Generator().manual_seed(1)).double()
        mean, std = table.numpy().mean(0), table.numpy().std(0, ddof=1)
        want = torch.as_tensor(mean + scale * std * eps.numpy())
        (i, j), err = worst(got, want, item_dims=0)
        if err > 1e-6 * float(want.abs().max()):
            if torch.allclose(got.double(), want - torch.as_tensor(mean), atol=1e-6):
                hint = " The samples are centred on zero: add the codes' mean."
            elif torch.allclose(
                got.double(),
                torch.as_tensor(mean + scale * table.numpy().std(ddof=1) * eps.numpy()),
                atol=1e-6,
            ):
                hint = " One standard deviation for all dimensions: take it per dimension."
            elif torch.allclose(
                got.double(),
                torch.as_tensor(mean + scale * table.numpy().std(0) * eps.numpy()),
                atol=1e-6,
            ):
                hint = " Use the sample standard deviation (n - 1), torch's default."
            else:
                hint = (
                    " Expected mean + scale * std * eps per dimension, with eps = "
                    "torch.randn(n, Z, generator=generator) drawn once."
                )
            raise CheckFailed(
                f"with n = {n}, scale {scale}: code {i}, dimension {j} is off by {err:.3g}.{hint}"
            )
    return "mean + scale * std * eps, per dimension of the learned codes"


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
        raise CheckFailed(
            f"a volume whose channels are x, 2y and -3z should give back those at the points; "
            f"point {x[b, n].tolist()} gave {got[b, n].tolist()}, expected {want[b, n].tolist()}. "
            "Map bounds to [-1, 1], keep the grid's last axis in (x, y, z) order (grid_sample "
            "reads it as W, H, D) and use align_corners=True."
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
}

check = functools.partial(run_check, EXERCISES)
