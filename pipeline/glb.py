"""An animated mesh as one glTF 2.0 binary file (GLB): one morph target per frame of a motion.

A reposed avatar keeps its vertices and faces from frame to frame (LBS moves the vertices), so
its motion is a base mesh and, for each frame, the displacement of every vertex and of its
normal: glTF's morph targets. One animation turns the frames on in turn (the weight of target
k rises from 0 at frame k - 1 to 1 at frame k and falls back by frame k + 1), so a glTF viewer
(three.js, model-viewer, Blender) plays the walk, interpolating linearly between frames.

The file: a 12-byte header, a JSON chunk (the scene, its one node and mesh, the accessors, the
animation) and a binary chunk (positions, normals, colours, indices, the displacements, the key
times and weights), each padded to 4 bytes as the glTF 2.0 specification requires.
"""

from __future__ import annotations

import json
import struct

import numpy as np

FLOAT, UNSIGNED_INT = 5126, 5125  # glTF's component types
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963  # buffer view targets
MAGIC, VERSION = 0x46546C67, 2  # "glTF"
JSON_CHUNK, BIN_CHUNK = 0x4E4F534A, 0x004E4942


def animated_glb(
    frames: np.ndarray, faces: np.ndarray, colours: np.ndarray | None = None, fps: float = 12.0
) -> bytes:
    """The GLB of a mesh moving through ``frames``.

    Args:
        frames: (T, V, 3) vertex positions per frame, metres (T >= 1).
        faces: (F, 3) vertex indices of the triangles.
        colours: (V, 3) or (V, 4) vertex colours in [0, 1] or 0..255, or None (grey).
        fps: frames per second of the animation.

    Returns:
        bytes: the file's content.
    """
    frames = np.asarray(frames, dtype=np.float32)
    faces = np.asarray(faces)
    if frames.ndim != 3 or frames.shape[-1] != 3 or len(frames) < 1:
        raise ValueError(f"frames: expected (T, V, 3) with T >= 1, got {frames.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= frames.shape[1]:
        raise ValueError(f"faces: expected (F, 3) indices below V={frames.shape[1]}")
    if not fps > 0:
        raise ValueError(f"fps: expected a positive number, got {fps}")
    count = frames.shape[1]
    colours = _colours(colours, count)
    blob, views, accessors = bytearray(), [], []

    def add(array, kind, component, target=None, bounds=False):
        """Append ``array`` to the binary chunk; the index of its accessor."""
        data = np.ascontiguousarray(array).tobytes()
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        if target:
            views[-1]["target"] = target
        blob.extend(data + b"\0" * (-len(data) % 4))
        accessor = {
            "bufferView": len(views) - 1,
            "componentType": component,
            "count": len(array),
            "type": kind,
        }
        if bounds:
            accessor["min"] = np.asarray(array).min(0).reshape(-1).tolist()
            accessor["max"] = np.asarray(array).max(0).reshape(-1).tolist()
        accessors.append(accessor)
        return len(accessors) - 1

    base, normals = frames[0], [vertex_normals(frame, faces) for frame in frames]
    primitive = {
        "attributes": {
            "POSITION": add(base, "VEC3", FLOAT, ARRAY_BUFFER, bounds=True),
            "NORMAL": add(normals[0], "VEC3", FLOAT, ARRAY_BUFFER),
            "COLOR_0": add(colours, "VEC4", FLOAT, ARRAY_BUFFER),
        },
        "indices": add(
            faces.astype(np.uint32).reshape(-1), "SCALAR", UNSIGNED_INT, ELEMENT_ARRAY_BUFFER
        ),
        "mode": 4,  # triangles
    }
    if len(frames) > 1:  # glTF: a targets array, when present, is not empty
        primitive["targets"] = [
            {
                "POSITION": add(frame - base, "VEC3", FLOAT, ARRAY_BUFFER, bounds=True),
                "NORMAL": add(normal - normals[0], "VEC3", FLOAT, ARRAY_BUFFER),
            }
            for frame, normal in zip(frames[1:], normals[1:])
        ]
    mesh = {"primitives": [primitive], "name": "avatar"}
    gltf = {
        "asset": {"version": "2.0", "generator": "avatar-course pipeline.glb"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "avatar"}],
        "meshes": [mesh],
    }
    if len(frames) > 1:  # frame k: target k - 1 at weight 1, the others at 0 (frame 0: none)
        mesh["weights"] = [0.0] * (len(frames) - 1)
        times = np.arange(len(frames), dtype=np.float32)[:, None] / fps
        weights = np.eye(len(frames), dtype=np.float32)[:, 1:]
        sampler = {
            "input": add(times, "SCALAR", FLOAT, bounds=True),
            "output": add(weights.reshape(-1, 1), "SCALAR", FLOAT),
            "interpolation": "LINEAR",
        }
        gltf["animations"] = [
            {
                "name": "motion",
                "samplers": [sampler],
                "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
            }
        ]
    gltf["accessors"], gltf["bufferViews"] = accessors, views
    gltf["buffers"] = [{"byteLength": len(blob)}]
    text = json.dumps(gltf, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)  # the JSON chunk is padded with spaces
    chunks = struct.pack("<II", len(text), JSON_CHUNK) + text
    chunks += struct.pack("<II", len(blob), BIN_CHUNK) + bytes(blob)
    return struct.pack("<III", MAGIC, VERSION, 12 + len(chunks)) + chunks


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit normals: the area-weighted mean of the normals of the faces around each
    vertex (a smooth shading; a viewer without them shades every face flat)."""
    corners = vertices[faces]  # (F, 3, 3)
    area_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], area_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return (normals / np.maximum(length, 1e-12)).astype(np.float32)


def _colours(colours, count: int) -> np.ndarray:
    """(V, 4) float colours in [0, 1] (grey when None; 0..255 bytes scaled; alpha added)."""
    if colours is None:
        return np.full((count, 4), 0.7, dtype=np.float32)
    colours = np.asarray(colours)
    if colours.shape not in ((count, 3), (count, 4)):
        raise ValueError(f"colours: expected ({count}, 3) or ({count}, 4), got {colours.shape}")
    if colours.dtype == np.uint8 or colours.max() > 1:
        colours = colours / 255.0
    if colours.shape[1] == 3:
        colours = np.concatenate([colours, np.ones((count, 1))], 1)
    return colours.astype(np.float32)
