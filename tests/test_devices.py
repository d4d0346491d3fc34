"""Tensors the library creates follow their inputs' device and dtype.

Without a second device here, the ``meta`` device stands in for one where PyTorch allows it
(random draws, indexing), and float64 for "not the default dtype" in the renderers. The
random draws are made on the generator's device, then moved to the data's."""

import numpy as np
import pytest
import torch

from avatarlib.ag3d import AG3D, AG3DConfig
from avatarlib.sampling import near_surface_points, sample_scans, training_points

META = torch.device("meta")
SMALL = AG3DConfig(
    channels=8, plane_resolution=16, features=8, resolution=16, focal=32.0, coarse=16, fine=16
)


@pytest.mark.parametrize("seeded", [False, True])
def test_random_points_are_drawn_for_the_points_device(seeded):
    generator = torch.Generator().manual_seed(0) if seeded else None
    assert near_surface_points(torch.zeros(50, 3, device=META), 7, generator=generator).is_meta
    near, box = torch.zeros(3, 20, 3, device=META), torch.zeros(3, 5, 3, device=META)
    flags = torch.zeros(3, 20, dtype=torch.bool, device=META)
    frames = torch.tensor([0, 2])  # the scan indices may stay on the CPU
    points, inside = sample_scans(near, flags, box, flags[:, :5], frames, 16, generator)
    assert points.shape == (2, 18, 3) and points.is_meta and inside.is_meta
    # box_points checks min <= max, which a meta tensor cannot answer: its dtype instead
    bounds = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]], dtype=torch.float64)
    surface = torch.zeros(5, 3, dtype=torch.float64)
    points = training_points(surface, bounds, 16, generator=generator)
    assert points.dtype == torch.float64 and points.shape == (18, 3)


def test_ag3d_renders_in_its_models_dtype(body):
    from data_synth.images import world_to_camera
    from data_synth.poses import sample_poses
    from data_synth.skeleton import DA_POSE
    from data_synth.subject import canonical_bones

    rest = body(torch.zeros(1, body.num_betas), torch.as_tensor(DA_POSE[None], dtype=torch.float32))
    torch.manual_seed(0)
    model = AG3D(rest.vertices[0], body.faces, body.weights, SMALL).double()
    poses = torch.as_tensor(sample_poses(np.random.default_rng(0), 1), dtype=torch.float32)
    bones, _ = canonical_bones(body, torch.zeros(1, body.num_betas), poses)
    z = torch.randn(1, SMALL.latent_dim, dtype=torch.float64)
    with torch.no_grad():
        out = model(z, bones.double(), world_to_camera(0.3, 0.05)[None].double())
    for image in (out.rgb, out.raw, out.normals, out.opacity):
        assert image.dtype == torch.float64 and torch.isfinite(image).all()
    assert (out.opacity > 0.5).any()  # the body is there
