"""The non-saturating GAN losses and the R1 penalty (gDNA supp. Eqs. 6-8 and 10).

With h(u) = -log(1 + exp(-u)) = -softplus(-u), the log-probability that D calls u real:

    generator      L_G = -h(D(I))                       = softplus(-D(I))            (Eq. 6)
    discriminator  L_D = softplus(D(I)) + softplus(-D(I_real))
    R1             L_R1 = |grad_I D(I_real)|^2, summed over pixels, mean over images  (Eq. 8)

AG3D has several discriminators (the image, the normal map and their face crops), each with
its own loss and its own R1 (``ag3d_training``).

The supplement prints Eq. 7 as h(D(I)) - h(D(I_real)). Since h(u) = u - softplus(u), its fake
term h(D(I)) is D(I) minus the standard softplus(D(I)) (gradient sigmoid(-D) for sigmoid(D)): a
sign lost inside h, the intended term being -h(-D(I)) = softplus(D(I)). The official code (after
StyleGAN2 and ML-GSN) uses it, and so does this module.

R1 is lazy, as in StyleGAN2 and gDNA: computed every ``every`` steps only and weighted
gamma / 2 * every, so that on average it weighs gamma / 2 per step (gDNA: gamma 10, every 16).

Legend: ``B`` batch.
"""

from __future__ import annotations

import torch
from torch.nn.functional import softplus

from ._checks import check_tensor

GAMMA = 10.0  # R1 weight, StyleGAN2's gamma (gamma / 2 on |grad D|^2; Eq. 10 prints 10)
R1_EVERY = 16  # lazy regularisation interval (gDNA's d_reg_every)
ADAM_BETAS = (0.0, 0.99)
LEARNING_RATE = 2e-3


def _check_batch(name: str, logits: torch.Tensor) -> None:
    if len(logits) == 0:  # the mean of nothing is NaN
        raise ValueError(f"{name}: expected at least one image, got none")


def generator_loss(fake_logits: torch.Tensor) -> torch.Tensor:
    """Eq. 6, the mean over the batch of softplus(-D(I)); fake_logits (B,), B >= 1."""
    check_tensor("fake_logits", fake_logits, ("B",))
    _check_batch("fake_logits", fake_logits)
    return softplus(-fake_logits).mean()


def discriminator_loss(real_logits: torch.Tensor, fake_logits: torch.Tensor) -> torch.Tensor:
    """The mean over each batch of softplus(D(I)) + softplus(-D(I_real)); logits (B,), (B',),
    B, B' >= 1."""
    check_tensor("real_logits", real_logits, ("B",))
    check_tensor("fake_logits", fake_logits, ("B",), {})
    _check_batch("real_logits", real_logits)
    _check_batch("fake_logits", fake_logits)
    return softplus(fake_logits).mean() + softplus(-real_logits).mean()


def r1_penalty(discriminator, real: torch.Tensor, *args) -> torch.Tensor:
    """Eq. 8: the mean over real images (B, C, H, W) of the squared norm of dD/dI,
    differentiable in the discriminator's weights (the double backward trains it).

    args: the discriminator's further inputs (a condition), not differentiated. A model of
    several discriminators (AG3D's) takes one penalty per head, each on its own images.
    """
    check_tensor("real", real, ("B", "C", "H", "W"))
    real = real.detach().requires_grad_(True)
    (grad,) = torch.autograd.grad(discriminator(real, *args).sum(), [real], create_graph=True)
    return grad.square().flatten(1).sum(1).mean()


def r1_weight(step: int, gamma: float = GAMMA, every: int = R1_EVERY) -> float:
    """The weight of the lazy R1 term at ``step``: gamma / 2 * every on every ``every``-th step
    (step 0 included), 0 otherwise."""
    if every < 1 or gamma < 0:
        raise ValueError(f"every, gamma: expected >= 1 and >= 0, got {every}, {gamma}")
    return gamma / 2 * every if step % every == 0 else 0.0
