"""The animated GLB: trimesh reads its first frame, and a reader written from the glTF 2.0
specification (here, independent of the writer's code) finds every frame, colour and key."""

import json
import struct

import numpy as np
import pytest
import trimesh

from pipeline.glb import animated_glb

COMPONENTS = {5126: np.float32, 5125: np.uint32}
WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}


def read_glb(data: bytes):
    """(gltf JSON, function accessor index -> array), checking the container's layout."""
    magic, version, length = struct.unpack_from("<III", data)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    json_length, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == 0x4E4F534A and json_length % 4 == 0
    gltf = json.loads(data[20 : 20 + json_length])
    bin_at = 20 + json_length
    bin_length, bin_type = struct.unpack_from("<II", data, bin_at)
    assert bin_type == 0x004E4942 and bin_length % 4 == 0
    assert bin_at + 8 + bin_length == len(data) == length
    blob = data[bin_at + 8 :]
    assert gltf["buffers"] == [{"byteLength": bin_length}]

    def accessor(index):
        a = gltf["accessors"][index]
        view = gltf["bufferViews"][a["bufferView"]]
        assert view["byteOffset"] % 4 == 0
        dtype = COMPONENTS[a["componentType"]]
        raw = blob[view["byteOffset"] : view["byteOffset"] + view["byteLength"]]
        array = np.frombuffer(raw, dtype).reshape(a["count"], WIDTH[a["type"]])
        if "min" in a:
            assert np.allclose(a["min"], array.min(0)) and np.allclose(a["max"], array.max(0))
        return array

    return gltf, accessor


@pytest.fixture
def walk():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(30, 3)).astype(np.float32)
    frames = np.stack([base + [0.1 * k, 0.0, 0.02 * k * k] for k in range(5)])
    faces = rng.integers(0, 30, size=(40, 3))
    colours = rng.integers(0, 256, size=(30, 4)).astype(np.uint8)
    return frames, faces, colours


def test_every_frame_colour_and_key_is_in_the_file(walk):
    frames, faces, colours = walk
    gltf, accessor = read_glb(animated_glb(frames, faces, colours, fps=10))
    primitive = gltf["meshes"][0]["primitives"][0]
    base = accessor(primitive["attributes"]["POSITION"])
    assert np.array_equal(base, frames[0])
    assert np.array_equal(accessor(primitive["indices"]).reshape(-1, 3), faces)
    assert np.allclose(accessor(primitive["attributes"]["COLOR_0"]), colours / 255, atol=1e-6)
    targets = [accessor(t["POSITION"]) for t in primitive["targets"]]
    assert len(targets) == 4
    (animation,) = gltf["animations"]
    (channel,) = animation["channels"]
    assert channel["target"] == {"node": 0, "path": "weights"}
    sampler = animation["samplers"][channel["sampler"]]
    times = accessor(sampler["input"])[:, 0]
    weights = accessor(sampler["output"]).reshape(len(times), len(targets))
    assert np.allclose(times, np.arange(5) / 10)
    for k in range(5):  # the mesh at key k: the base plus its weighted targets
        mesh = base + sum(w * t for w, t in zip(weights[k], targets))
        assert np.allclose(mesh, frames[k], atol=1e-6), k


def test_normals_of_a_sphere_point_outward_in_every_frame():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    stretch = np.array([[1.0, 1.0, 1.0], [2.0, 1.0, 1.0]])  # frame 1: an ellipsoid
    frames = sphere.vertices[None] * stretch[:, None]
    gltf, accessor = read_glb(animated_glb(frames, sphere.faces))
    primitive = gltf["meshes"][0]["primitives"][0]
    normals = accessor(primitive["attributes"]["NORMAL"])
    stretched = normals + accessor(primitive["targets"][0]["NORMAL"])
    for frame, normal, axes in ((frames[0], normals, 1.0), (frames[1], stretched, stretch[1])):
        exact = frame / axes**2  # the gradient of x^2/a^2 + y^2/b^2 + z^2/c^2
        exact /= np.linalg.norm(exact, axis=1, keepdims=True)
        assert np.allclose(np.linalg.norm(normal, axis=1), 1, atol=1e-5)
        assert (normal * exact).sum(1).min() > 0.99


def test_trimesh_reads_the_first_frame(walk, tmp_path):
    frames, faces, colours = walk
    path = tmp_path / "walk.glb"
    path.write_bytes(animated_glb(frames, faces, colours[:, :3]))
    mesh = trimesh.load(path, force="mesh", process=False)
    assert np.allclose(mesh.vertices, frames[0], atol=1e-6)
    assert np.array_equal(mesh.faces, faces)


def test_one_frame_is_a_still_mesh_and_bad_input_says_what(walk):
    frames, faces, _ = walk
    gltf, _ = read_glb(animated_glb(frames[:1], faces))
    assert "animations" not in gltf and "targets" not in gltf["meshes"][0]["primitives"][0]
    with pytest.raises(ValueError, match=r"frames: expected \(T, V, 3\)"):
        animated_glb(frames[0], faces)
    with pytest.raises(ValueError, match="faces: expected"):
        animated_glb(frames, faces + 30)
    with pytest.raises(ValueError, match="colours: expected"):
        animated_glb(frames, faces, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="fps"):
        animated_glb(frames, faces, fps=0)
