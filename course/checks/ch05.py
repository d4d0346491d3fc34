"""Checks of chapter 5, adversarial normal losses and gDNA's detail stage."""

from __future__ import annotations

import functools
import math

import numpy as np
import scipy.linalg
import torch

from course.checks.compare import as_tensor, call, worst
from course.exercises import CheckFailed, Exercise, run_check

_REFERENCE = (
    "avatarlib",
    "generator_loss",
    "discriminator_loss",
    "blend_transforms",
    "frechet",
    "sqrtm",
    "scipy",
    "FeatureNet",
)


def _softplus(u):
    return np.logaddexp(0.0, u)


def _number(name, value) -> float:
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.detach().reshape(())
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise CheckFailed(
            f"{name} should be a number (a 0-d tensor), got "
            f"{getattr(value, 'shape', type(value).__name__)}"
        ) from None
    if not math.isfinite(out):
        raise CheckFailed(f"{name} is {out}")
    return out


def check_gan_losses(gan_losses) -> str:
    real = torch.tensor([2.0, 0.0, -0.5], dtype=torch.float64)
    fake = torch.tensor([-1.0, 3.0, 0.25, 1.5], dtype=torch.float64)
    out = call("gan_losses", gan_losses, real, fake)
    if not isinstance(out, tuple) or len(out) != 2:
        raise CheckFailed("gan_losses should return a pair (discriminator loss, generator loss)")
    d, g = _number("the discriminator loss", out[0]), _number("the generator loss", out[1])
    r, f = real.numpy(), fake.numpy()
    want_d = _softplus(f).mean() + _softplus(-r).mean()
    want_g = _softplus(-f).mean()
    if abs(d - want_d) > 1e-6:
        if abs(d - (-_softplus(-f).mean() + _softplus(-r).mean())) < 1e-6:
            hint = (
                " That is Eq. 7 as the supplement prints it, h(D(I)) - h(D(I_real)), whose "
                "fake term h(D(I)) = D(I) - softplus(D(I)) lost a sign inside h: use "
                "-h(-D(I)) = softplus(D(I)), as the official code does."
            )
        elif (
            abs(d - (_softplus(f) + _softplus(-r)).sum()) < 1e-6
            or abs(d - (_softplus(f).sum() + _softplus(-r).sum())) < 1e-6
        ):
            hint = " Average each term over its batch instead of summing."
        elif abs(d - (_softplus(-f).mean() + _softplus(r).mean())) < 1e-6:
            hint = " The signs are swapped: D should make real logits large and fake ones small."
        else:
            hint = " Expected mean softplus(D(fake)) + mean softplus(-D(real))."
        raise CheckFailed(f"discriminator loss {d:.6f}, expected {want_d:.6f}.{hint}")
    if abs(g - want_g) > 1e-6:
        if abs(g + _softplus(f).mean()) < 1e-6:
            hint = (
                " That is the saturating loss log(1 - sigmoid(D(I))); the non-saturating "
                "one is -log sigmoid(D(I)) = softplus(-D(I))."
            )
        else:
            hint = " Expected mean softplus(-D(fake))."
        raise CheckFailed(f"generator loss {g:.6f}, expected {want_g:.6f}.{hint}")
    return "softplus(D(fake)) + softplus(-D(real)) and softplus(-D(fake)), batch means"


def check_r1(r1_penalty) -> str:
    g = torch.Generator().manual_seed(0)
    weight = torch.randn(1, 12, generator=g, dtype=torch.float64, requires_grad=True)

    def linear(x):
        return (x.flatten(1) @ weight.T)[:, 0]

    images = torch.randn(5, 3, 2, 2, generator=g, dtype=torch.float64)
    r1 = call("r1_penalty", r1_penalty, linear, images)
    value = _number("r1_penalty", r1)
    want = float(weight.detach().square().sum())
    if abs(value - want) > 1e-6 * want:
        if abs(value - want / 12) < 1e-6 * want:
            hint = " Sum the squared gradient over the pixels and channels; average over images."
        elif abs(value - 5 * want) < 1e-6 * want:
            hint = " Average over the images instead of summing."
        elif abs(value - math.sqrt(want)) < 1e-6 * want:
            hint = " R1 is the squared norm: do not take the square root."
        else:
            hint = " For D(I) = <W, I>, dD/dI = W, so R1 should be |W|^2."
        raise CheckFailed(
            f"a linear discriminator D(I) = <W, I> gave {value:.6f}, expected "
            f"|W|^2 = {want:.6f}.{hint}"
        )
    if not isinstance(r1, torch.Tensor) or not r1.requires_grad:
        raise CheckFailed(
            "the penalty must be differentiable in the discriminator's weights "
            "(it trains D): pass create_graph=True to torch.autograd.grad"
        )
    (grad,) = torch.autograd.grad(r1, weight)
    if not torch.allclose(grad, 2 * weight.detach(), atol=1e-6):
        raise CheckFailed(
            "dR1/dW should be 2W for the linear discriminator: take the "
            "gradient with create_graph=True and do not detach it"
        )
    quadratic = call("r1_penalty", r1_penalty, lambda x: x.square().flatten(1).sum(1) / 2, images)
    want = float(images.square().flatten(1).sum(1).mean())
    if abs(_number("r1_penalty", quadratic) - want) > 1e-6 * want:
        raise CheckFailed(
            f"D(I) = |I|^2 / 2 (gradient I) gave {float(quadratic):.6f}, "
            f"expected the mean over images of |I|^2, {want:.6f}"
        )
    return "|dD/dI|^2 summed over pixels, averaged over images, differentiable in D"


def _bones(g):
    A = torch.randn(3, 3, 3, generator=g, dtype=torch.float64) * 0.3 + torch.eye(
        3, dtype=torch.float64
    )
    B = torch.eye(4, dtype=torch.float64).repeat(2, 3, 1, 1)
    B[:, :, :3, :3] = A
    B[:, :, :3, 3] = torch.randn(3, 3, generator=g, dtype=torch.float64)
    return B


def check_skin_normals(skin_normals) -> str:
    g = torch.Generator().manual_seed(1)
    bones = _bones(g)  # (2, 3, 4, 4)
    n = torch.nn.functional.normalize(
        torch.randn(2, 20, 3, generator=g, dtype=torch.float64), dim=-1
    )
    w = torch.softmax(torch.randn(2, 20, 3, generator=g, dtype=torch.float64), -1)
    got = as_tensor("skin_normals", call("skin_normals", skin_normals, n, w, bones), (2, 20, 3))
    M = np.einsum("bnj,bjrc->bnrc", w.numpy(), bones[:, :, :3, :3].numpy())
    moved = np.einsum("bnrc,bnr->bnc", np.linalg.inv(M), n.numpy())  # M^-T n
    want = torch.as_tensor(moved / np.linalg.norm(moved, axis=-1, keepdims=True))
    (b, i), err = worst(got, want)
    if err > 1e-6:
        plain = np.einsum("bnrc,bnc->bnr", M, n.numpy())
        if np.allclose(got[b, i].numpy(), plain[b, i] / np.linalg.norm(plain[b, i]), atol=1e-6):
            hint = (
                " That is M n, which moves tangents; a normal moves with the inverse "
                "transpose M^-T n (the two agree only for rotations)."
            )
        elif np.allclose(got[b, i].numpy(), moved[b, i], atol=1e-6):
            hint = " Normalise the result to unit length."
        else:
            hint = (
                " Blend the bones' 3 x 3 parts by the weights, M = sum_j w_j A_j, then "
                "n' = M^-T n / |M^-T n|."
            )
        raise CheckFailed(
            f"batch {b}, point {i}: got {got[b, i].tolist()}, expected {want[b, i].tolist()}.{hint}"
        )
    return "n' = M^-T n / |M^-T n| with M the blended 3 x 3 transform"


def check_aggregate(aggregate_normals) -> str:
    g = torch.Generator().manual_seed(2)
    coarse = torch.nn.functional.normalize(
        torch.randn(40, 3, generator=g, dtype=torch.float64), dim=-1
    )
    pred = torch.nn.functional.normalize(
        coarse + torch.randn(40, 3, generator=g, dtype=torch.float64), dim=-1
    )
    for sigma in (0.2, 0.5):
        got = as_tensor(
            f"aggregate_normals(n, n_coarse, {sigma})",
            call("aggregate_normals", aggregate_normals, pred, coarse, sigma),
            (40, 3),
        )
        u = (pred * coarse).sum(-1, keepdim=True).numpy()

        def blend(gamma):
            v = gamma * pred.numpy() + (1 - gamma) * coarse.numpy()
            return v / np.linalg.norm(v, axis=-1, keepdims=True)

        want = torch.as_tensor(blend(np.exp(-((1 - u) ** 2) / (8 * sigma**2))))
        (i,), err = worst(got, want)
        if err > 1e-6:
            row = got[i].numpy()
            if np.allclose(row, blend(np.exp(-((1 - u) ** 2) / (2 * sigma**2)))[i], atol=1e-6):
                hint = " The width is 8 sigma^2 in gDNA's Eq. 11, not 2 sigma^2."
            elif np.allclose(row, blend(np.exp(-(1 - u) / (8 * sigma**2)))[i], atol=1e-6):
                hint = " Square (1 - n . n_coarse) inside the exponential."
            elif np.allclose(row / np.linalg.norm(row), want[i].numpy(), atol=1e-6):
                hint = " Normalise the blend to unit length."
            elif np.allclose(
                row, blend(1 - np.exp(-((1 - u) ** 2) / (8 * sigma**2)))[i], atol=1e-6
            ):
                hint = (
                    " gamma weighs the *predicted* normal: it is 1 where the two agree, "
                    "keeping the detail."
                )
            else:
                hint = (
                    " n_bar = g n + (1 - g) n_coarse, g = exp(-(1 - n . n_coarse)^2 / "
                    "(8 sigma^2)), normalised."
                )
            raise CheckFailed(
                f"sigma {sigma}, normal {i}: got {row.tolist()}, expected {want[i].tolist()}.{hint}"
            )
    return "g n + (1 - g) n_coarse, g = exp(-(1 - n.n_coarse)^2 / 8 sigma^2), normalised"


def check_frechet(frechet_distance) -> str:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(120, 5)) @ rng.normal(size=(5, 5))
    b = rng.normal(0.4, 1.3, size=(90, 5)) @ rng.normal(size=(5, 5))
    ca, cb = np.cov(a.T), np.cov(b.T)
    mean_term = float(np.sum((a.mean(0) - b.mean(0)) ** 2))
    cov_term = float(np.trace(ca + cb - 2 * scipy.linalg.sqrtm(ca @ cb).real))
    want = mean_term + cov_term
    got = _number(
        "frechet_distance",
        call("frechet_distance", frechet_distance, torch.as_tensor(a), torch.as_tensor(b)),
    )
    if abs(got - want) > 1e-6 * abs(want):
        if abs(got - cov_term) < 1e-6 * abs(want):
            hint = " The mean term |mu_a - mu_b|^2 is missing."
        elif abs(got - mean_term) < 1e-6 * abs(want):
            hint = " The covariance term tr(S_a + S_b - 2 (S_a S_b)^1/2) is missing."
        elif abs(got - (mean_term + np.trace(ca + cb) - 2 * np.sqrt(np.trace(ca @ cb)))) < 1e-6:
            hint = (
                " tr (S_a S_b)^1/2 is not the square root of tr(S_a S_b): sum the square "
                "roots of the eigenvalues of S_a^1/2 S_b S_a^1/2."
            )
        else:
            a0, b0 = np.cov(a.T, ddof=0), np.cov(b.T, ddof=0)
            biased = mean_term + np.trace(a0 + b0 - 2 * scipy.linalg.sqrtm(a0 @ b0).real)
            hint = (
                " Use the unbiased covariance (n - 1), as np.cov and torch.cov do."
                if abs(got - biased) < 1e-6 * abs(want)
                else " Check the covariance orientation: features are the columns."
            )
        raise CheckFailed(f"expected {want:.6f} (scipy's sqrtm), got {got:.6f}.{hint}")
    if (
        abs(
            _number(
                "frechet_distance",
                call("frechet_distance", frechet_distance, torch.as_tensor(a), torch.as_tensor(a)),
            )
        )
        > 1e-6
    ):
        raise CheckFailed("a set against itself should give 0")
    return "|mu_a - mu_b|^2 + tr(S_a + S_b - 2 (S_a S_b)^1/2), as scipy's sqrtm gives it"


def _ref_gan_losses(real_logits, fake_logits):
    """The check's own L_D and L_G, passed to the student's capstone (not theirs)."""
    softplus = torch.nn.functional.softplus
    return softplus(fake_logits).mean() + softplus(-real_logits).mean(), softplus(
        -fake_logits
    ).mean()


def _ref_r1(discriminator, real):
    real = real.detach().requires_grad_(True)
    (grad,) = torch.autograd.grad(discriminator(real).sum(), real, create_graph=True)
    return grad.square().flatten(1).sum(1).mean()


def _tiny_gan(seed):
    """A generator from (B, 4) noise to (B, 2, 4, 4) images and a discriminator to (B,) logits."""
    torch.manual_seed(seed)
    nn = torch.nn
    generator = nn.Sequential(nn.Linear(4, 32), nn.Tanh(), nn.Unflatten(1, (2, 4, 4))).double()
    discriminator = nn.Sequential(
        nn.Flatten(), nn.Linear(32, 6), nn.Tanh(), nn.Linear(6, 1), nn.Flatten(0)
    ).double()
    return generator, discriminator


def _flat(parameters):
    return torch.cat([p.detach().flatten() for p in parameters])


def _reference_step(state, step, real, z, gamma, every, extra, r1_weight=None, d_first=True):
    """Losses, the parameters after one D and one G step (SGD), and D's gradient of its step;
    r1_weight overrides gamma / 2 * every on R1 steps (for the hints), d_first False takes the
    generator's step with the discriminator before its step."""
    generator, discriminator = _tiny_gan(0)
    generator.load_state_dict(state[0])
    discriminator.load_state_dict(state[1])
    lr = 0.1
    fake = generator(z)
    d_loss, _ = _ref_gan_losses(discriminator(real), discriminator(fake.detach()))
    loss, out = d_loss, {"d": d_loss.item()}
    weight = (gamma / 2 * every if r1_weight is None else r1_weight) if step % every == 0 else 0
    if step % every == 0:
        penalty = _ref_r1(discriminator, real)
        loss = loss + weight * penalty
        out["r1"] = penalty.item()
    d_params = list(discriminator.parameters())
    d_grads = torch.autograd.grad(loss, d_params)
    before = [p.detach().clone() for p in d_params]
    with torch.no_grad():
        for p, g in zip(d_params, d_grads):
            p -= lr * g
    if not d_first:
        with torch.no_grad():
            for p, b in zip(d_params, before):
                p.copy_(b)
    g_loss = _ref_gan_losses(discriminator(real), discriminator(fake))[1]
    out["g"] = g_loss.item()
    total = g_loss + (extra(fake) if extra is not None else 0)
    g_params = list(generator.parameters())
    g_grads = torch.autograd.grad(total, g_params)
    with torch.no_grad():
        for p, g in zip(g_params, g_grads):
            p -= lr * g
        if not d_first:
            for p, g in zip(d_params, d_grads):
                p -= lr * g
    return out, _flat(d_params), _flat(g_params), _flat(d_grads)


def _compare_log(key, logs, want, where, g_before_d_step) -> None:
    """logs[key] against the reference's want[key], with the likely cause; for "g",
    ``g_before_d_step()`` is L_G computed before D's step (the step order mixed up)."""
    got = _number(f"logs['{key}']", logs[key])
    if abs(got - want[key]) <= 1e-6 * max(1.0, abs(want[key])):
        return
    hint = {
        "d": " It is L_D without R1, on D(real) and D(fake) before D's step.",
        "r1": " It is the penalty itself, before the weight gamma / 2 * r1_every.",
        "g": " It is L_G on D(fake) after D's step.",
    }[key]
    if key == "g":
        before = g_before_d_step()
        if abs(got - before) < 1e-6 * max(1.0, abs(before)):
            hint = (
                " That is L_G with the discriminator before its step: take the "
                "generator's step after d_opt.step(), on D(fake) computed again."
            )
    raise CheckFailed(f"{where}: logs['{key}'] = {got:.6f}, expected {want[key]:.6f}.{hint}")


def check_gan_step(detail_gan_step) -> str:
    gamma, every = 10.0, 4
    g = torch.Generator().manual_seed(5)
    real = torch.randn(6, 2, 4, 4, generator=g, dtype=torch.float64)
    z = torch.randn(5, 4, generator=g, dtype=torch.float64)
    generator, discriminator = _tiny_gan(0)
    state = (
        {k: v.clone() for k, v in generator.state_dict().items()},
        {k: v.clone() for k, v in discriminator.state_dict().items()},
    )
    cases = (
        (0, lambda fake: (fake - 0.3).square().mean(), "step 0 (an R1 step, with extra_loss)"),
        (3, None, "step 3 (no R1, extra_loss None)"),
    )
    for step, extra, where in cases:
        generator, discriminator = _tiny_gan(0)
        generator.load_state_dict(state[0])
        discriminator.load_state_dict(state[1])
        g_opt = torch.optim.SGD(generator.parameters(), lr=0.1)
        d_opt = torch.optim.SGD(discriminator.parameters(), lr=0.1)
        passes = [0]
        first = next(generator.parameters())  # counts the backward passes into G
        hooks = [first.register_hook(lambda grad: passes.__setitem__(0, passes[0] + 1))]
        try:
            logs = call(
                "detail_gan_step",
                detail_gan_step,
                step,
                generator,
                discriminator,
                g_opt,
                d_opt,
                real,
                z,
                _ref_gan_losses,
                _ref_r1,
                gamma,
                every,
                extra,
            )
        except CheckFailed as error:
            if "second time" in str(error):
                raise CheckFailed(
                    f"{where}: the discriminator's loss backpropagated into the generator's "
                    "graph and freed it, so the generator's step could not use it "
                    f"({str(error).split('. ')[0]}). Give the discriminator fake.detach() in "
                    "its step: the fakes are its data, not something it trains."
                ) from None
            raise
        finally:
            for hook in hooks:
                hook.remove()
        want, d_after, g_after, d_grad = _reference_step(state, step, real, z, gamma, every, extra)
        if not isinstance(logs, dict) or not {"d", "g"} <= set(logs):
            raise CheckFailed(
                f"{where}: detail_gan_step should return a dict with 'd' and 'g' (and 'r1' on "
                f"the R1 steps), got {type(logs).__name__}"
                + (f" with keys {sorted(logs)}" if isinstance(logs, dict) else "")
            )
        if passes[0] != 1:
            raise CheckFailed(
                f"{where}: gradients reached the generator's weights {passes[0]} times, "
                "expected once (its own step). The discriminator's step should see the fakes "
                "detached (fake.detach()): its loss trains D only."
            )
        if ("r1" in want) != ("r1" in logs):
            raise CheckFailed(
                f"{where}, r1_every {every}: "
                + (
                    "R1 should be computed here (step % r1_every == 0, step 0 included) and "
                    "returned as logs['r1']"
                    if "r1" in want
                    else "R1 is lazy: it is computed only when step % r1_every == 0, not here"
                )
            )

        def g_before_d_step():  # L_G as a step in the wrong order would log it
            return _reference_step(state, step, real, z, gamma, every, extra, d_first=False)[0]["g"]

        for key in [k for k in want if k != "g"]:  # D's logs first, L_G after D's weights
            _compare_log(key, logs, want, where, g_before_d_step)
        if not all(p.requires_grad for p in discriminator.parameters()):
            raise CheckFailed(
                f"{where}: the discriminator's weights are left frozen (requires_grad False): "
                "set requires_grad_(True) again after the generator's step"
            )
        got = _flat(discriminator.parameters())
        if not torch.allclose(got, d_after, atol=1e-9):
            hint = " Expected D to descend L_D + gamma / 2 * r1_every * R1 on the R1 steps."
            for weight, what in (
                (
                    gamma / 2,
                    "gamma / 2: the lazy R1 must be scaled by the interval, gamma / 2 * r1_every",
                ),
                (
                    gamma * every,
                    "gamma * r1_every: the weight is gamma / 2 * r1_every (gamma / 2 a step "
                    "on average)",
                ),
                (gamma, "gamma: the weight is gamma / 2 * r1_every"),
                (0.0, "0: R1 was not added to the discriminator's loss"),
            ):
                alt = _reference_step(state, step, real, z, gamma, every, extra, r1_weight=weight)[
                    1
                ]
                if step % every == 0 and torch.allclose(got, alt, atol=1e-9):
                    hint = f" That is R1 weighted {what}."
            if torch.allclose(got, _flat(state[1].values()), atol=0):
                hint = " The discriminator did not move: call d_opt.step() after its backward."
            raise CheckFailed(
                f"{where}: the discriminator's weights after the step are off by "
                f"{float((got - d_after).abs().max()):.3g}.{hint}"
            )
        for p, start, stop in zip(discriminator.parameters(), *_offsets(discriminator)):
            grad = p.grad
            if grad is None or not grad.abs().max() > 0:
                continue
            if not torch.allclose(grad.flatten(), d_grad[start:stop], atol=1e-9):
                raise CheckFailed(
                    f"{where}: after the step the discriminator's weights hold gradients of the "
                    "generator's loss. Freeze D during the generator's step "
                    "(discriminator.requires_grad_(False), then True again): L_G trains the "
                    "generator only, and a D step that does not zero its gradients first would "
                    "climb L_G."
                )
        _compare_log("g", logs, want, where, g_before_d_step)
        got = _flat(generator.parameters())
        if not torch.allclose(got, g_after, atol=1e-9):
            hint = (
                " Add extra_loss(fake) to L_G in the generator's step."
                if extra is not None
                and torch.allclose(
                    got, _reference_step(state, step, real, z, gamma, every, None)[2], atol=1e-9
                )
                else " Expected one g_opt step down L_G + extra_loss(fake), D after its step."
            )
            raise CheckFailed(
                f"{where}: the generator's weights after the step are off by "
                f"{float((got - g_after).abs().max()):.3g}.{hint}"
            )
    return "D on L_D + gamma/2 * r1_every * R1 every r1_every steps, fakes detached; then G on L_G"


def _offsets(module):
    sizes = [p.numel() for p in module.parameters()]
    stops = list(np.cumsum(sizes))
    return [0, *stops[:-1]], stops


EXERCISES = {
    "gan_losses": Exercise(
        "gan_losses", "gan_losses", 2, check_gan_losses, _REFERENCE, "the non-saturating GAN losses"
    ),
    "r1": Exercise("r1", "r1_penalty", 2, check_r1, _REFERENCE, "the R1 gradient penalty"),
    "skin_normals": Exercise(
        "skin_normals",
        "skin_normals",
        2,
        check_skin_normals,
        _REFERENCE,
        "normals under blend skinning",
    ),
    "gan_step": Exercise(
        "gan_step",
        "detail_gan_step",
        3,
        check_gan_step,
        _REFERENCE,
        "one D and one G step with lazy R1 (capstone)",
    ),
    "aggregate": Exercise(
        "aggregate", "aggregate_normals", 2, check_aggregate, _REFERENCE, "gDNA's Eq. 11"
    ),
    "frechet": Exercise(
        "frechet", "frechet_distance", 2, check_frechet, _REFERENCE, "the Frechet distance"
    ),
}

check = functools.partial(run_check, EXERCISES)
