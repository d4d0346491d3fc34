"""Tensors the library creates follow their inputs' device and dtype.

Without a second device here, two stand-ins:

- **The default device set to meta.** The training loops and the main job run with inputs on
  the CPU while torch's default device is ``meta``: a tensor made without naming a device
  (``torch.zeros(3)`` rather than ``x.new_zeros(3)``) lands on meta, and :class:`MadeOnDefault`
  stops the run where it was made. On a GPU the same tensor would be on the CPU, beside
  inputs on the GPU.
- **The meta device itself** where PyTorch allows it (random draws, indexing), and float64 for
  "not the default dtype" in the renderers.

The random draws are made on the generator's device, then moved to the data's."""

import argparse
import contextlib
import functools

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten

import avatarlib.ag3d.model
from avatarlib.ag3d.deformer import BodyDeformer
from avatarlib.ag3d.model import AG3D, AG3DConfig
from avatarlib.checkpoint import Checkpointed
from avatarlib.snarf.sampling import near_surface_points, sample_scans, training_points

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


@pytest.mark.slow
def test_ag3d_renders_in_its_models_dtype(body, rest):
    from data_synth.images import world_to_camera
    from data_synth.poses import sample_poses
    from data_synth.subject import canonical_bones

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


class MadeOnDefault(TorchFunctionMode):
    """Stops at any torch call that returns a meta tensor from inputs none of which is meta:
    a tensor made on the default device instead of its inputs'."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        tensors = lambda tree: [t for t in tree_flatten(tree)[0] if isinstance(t, torch.Tensor)]
        if any(t.is_meta for t in tensors(out)) and not any(
            t.is_meta for t in tensors((args, kwargs))
        ):
            raise AssertionError(f"{func.__name__} made a tensor on the default device")
        return out


@contextlib.contextmanager
def default_device_meta():
    torch.set_default_device("meta")
    try:
        with MadeOnDefault():
            yield
    finally:
        torch.set_default_device(None)


def three_steps_the_last_two_on_meta(monkeypatch) -> None:
    """Every training loop (Checkpointed._steps) runs three steps; the first makes the
    optimisers' state (Adam keeps its step count on the CPU by design), the next two run with
    the default device set to meta."""
    plain = Checkpointed._steps

    def steps(self, total):
        for step in plain(self, min(total, 3)):
            if step == 0:
                yield step
                continue
            with default_device_meta():
                yield step

    monkeypatch.setattr(Checkpointed, "_steps", steps)


@pytest.mark.parametrize("loop", ["coarse", "detail", "ag3d", "ag3d_fast"])
@pytest.mark.slow
def test_training_steps_make_their_tensors_on_their_inputs_device(loop, monkeypatch):
    import ddp_worker

    from avatarlib.distributed import ONE

    three_steps_the_last_two_on_meta(monkeypatch)
    if loop == "ag3d_fast":  # Fast-SNARF's search in the deformer, the fused kernel with it
        fast = functools.partial(BodyDeformer, search="fast")
        monkeypatch.setattr(avatarlib.ag3d.model, "BodyDeformer", fast)
    ddp_worker.MODES[loop.removesuffix("_fast")](argparse.Namespace(checkpoint=None), ONE)


def test_the_job_samples_meshes_and_reposes_on_its_inputs_device():
    from data_synth.body import load_body
    from data_synth.poses import motion
    from data_synth.subject import canonical_bones
    from pipeline import coarse
    from pipeline.job import sample_avatars

    model, codes, _ = coarse.load()
    body = load_body()
    poses = torch.as_tensor(motion("walk", 2), dtype=torch.float32)
    with default_device_meta():
        (person,) = sample_avatars(model, codes, 1, resolution=32, progress=False, body=body)
        bones = canonical_bones(body, person["betas"].expand(2, -1), poses)[0]
        posed = model.repose(person["vertices"], person["z"], bones)
    assert len(person["vertices"]) > 100 and posed.shape == (2, *person["vertices"].shape)


@pytest.mark.parametrize(
    "name, world, message",
    [
        ("meta", "1", "--device: expected cpu, cuda or cuda:N, got 'meta'"),
        ("gpu", "1", "--device: expected cpu, cuda or cuda:N, got 'gpu'"),
        ("cuda:1", "2", "--device cuda:1 under torchrun: each rank takes the GPU of its"),
    ],
)
def test_device_names_are_checked(name, world, message, monkeypatch):
    from pipeline.devices import resolve

    monkeypatch.setenv("WORLD_SIZE", world)
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        resolve(name)
    assert resolve("cpu") == torch.device("cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")
def test_a_gpu_this_machine_lacks_is_one_line(monkeypatch):
    from pipeline.devices import resolve

    monkeypatch.setenv("WORLD_SIZE", "1")
    with pytest.raises(ValueError, match="--device cuda: this PyTorch sees no CUDA GPU"):
        resolve("cuda")


def test_moved_moves_the_tensor_fields_alone():
    from avatarlib.gdna.detail import SurfaceCache
    from data_synth.subject import SubjectScans
    from pipeline.devices import moved

    t = torch.zeros(2, 3)
    scans = moved(SubjectScans(*[t] * 6), META)  # a dataclass
    assert all(getattr(scans, f).is_meta for f in ("near", "box", "bones", "poses"))
    cache = moved(SurfaceCache(*[t] * 8, resolution=16), META)  # a NamedTuple with an int
    assert all(v.is_meta for v in cache[:-1]) and cache.resolution == 16
    assert t.device.type == "cpu"  # the original stays


def test_the_searches_problem_and_the_spectrum_are_made_on_their_inputs_device(body):
    from avatarlib.body.vertex_weights import VertexWeights
    from avatarlib.gdna.spectrum import radial_power_spectrum
    from avatarlib.snarf.search import surface_points

    weights = VertexWeights(body.v_template, body.weights)
    bones = torch.eye(4).repeat(1, body.num_joints, 1, 1)
    g = torch.Generator().manual_seed(0)
    maps, mask = torch.rand(2, 32, 32, 3, generator=g), torch.ones(2, 32, 32, dtype=torch.bool)
    with default_device_meta():
        canonical, posed = surface_points(
            weights, body.v_template, body.faces, bones, 50, noise=0.01, generator=g
        )
        frequencies, power = radial_power_spectrum(maps, mask)
    assert torch.allclose(posed[0], canonical, atol=0.1) and len(frequencies) == len(power) == 16
