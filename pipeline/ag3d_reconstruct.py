"""Can AG3D's representation hold a given person? A direct fit of one training person's
pictures, with no discriminator (``python -m pipeline ag3d-reconstruct --person 0``).

A GAN that never draws some garment may lack the means (this fit fails too) or not have
found it (this one succeeds).
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from avatarlib.training import descend
from data_synth.identity import BOTTOMS

from .ag3d import SUBJECTS, VIEWS, build, image_data


def reconstruct(person: int, steps: int = 400, seed: int = 0, log=print) -> dict:
    """Can the model's representation hold this training person? Fit one person's pictures
    (the collection's ``VIEWS``) directly: an untrained model's triplanes, decoder and
    super-resolution by Adam on the L1 error of the rendered (r x r, against the pictures
    average-pooled) and the super-resolved pictures; no discriminator. A GAN that never draws
    some garment may lack the means (this fit fails too) or not have found it (this one
    succeeds).

    Args:
        person: a training person's index (0 .. ``SUBJECTS`` - 1).
        steps: Adam steps (planes at 2e-2, the networks at 2e-3).
        seed: of the starting latent and the ray samples.
        log: called with a line every 50 steps (None: silent).

    Returns:
        dict: ``rgb`` (V, 3, 2r, 2r) the fitted renders, ``real`` the pictures, ``loss`` per
        step, and ``bottom`` the garment the world's feature network reads on each fitted
        render and each real picture (``{"fit": [...], "real": [...]}``).
    """
    from . import feature_net

    if not 0 <= person < SUBJECTS:
        raise ValueError(f"person: expected a training person 0..{SUBJECTS - 1}, got {person}")
    data = image_data(person + 1)
    i = torch.arange(person * VIEWS, (person + 1) * VIEWS)
    real, bones, cameras = data.rgb[i], data.bones[i], data.cameras[i]
    model = build()[0]
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        planes, w = model.generator(torch.randn(1, model.config.latent_dim, generator=g))
    planes = torch.nn.Parameter(planes)
    networks = [*model.decoder.parameters(), *model.superres.parameters()]
    optimiser = torch.optim.Adam([{"params": [planes], "lr": 2e-2}, {"params": networks}], 2e-3)
    expand = lambda t: t.expand(VIEWS, *t.shape[1:])
    render = lambda: model.render(expand(planes), expand(w), bones, cameras, generator=g)
    losses = []
    for step in range(steps):
        out = render()
        loss = (out.raw - F.avg_pool2d(real, 2)).abs().mean() + (out.rgb - real).abs().mean()
        descend(optimiser, loss)
        losses.append(loss.item())
        if log is not None and (step % 50 == 0 or step == steps - 1):
            log(f"step {step}: L1 {losses[-1]:.4f}")
    with torch.no_grad():
        rgb = render().rgb.clamp(0, 1)
    read = feature_net.load()[0]["images"].attributes
    bottom = {
        name: [BOTTOMS[k] for k in read(feature_net.network_input("images", x))["bottom"]]
        for name, x in (("fit", rgb), ("real", real))
    }
    return {"rgb": rgb, "real": real, "loss": losses, "bottom": bottom}
