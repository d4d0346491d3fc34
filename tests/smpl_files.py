"""SMPL files as the official ones are pickled, for the tests that read them."""

import pickle
import sys
import types

import numpy as np
import scipy.sparse


def official_pickle(path, arrays: dict) -> None:
    """Write ``arrays`` (a body model's seven SMPL arrays) to ``path`` as SMPL's official files
    hold them: ``shapedirs`` a chumpy object (its array under "x"), ``J_regressor`` scipy
    sparse. A stand-in for chumpy is importable only while pickling."""
    ch = types.ModuleType("chumpy.ch")

    class Ch:  # pickled as chumpy.ch.Ch with its array under "x", as chumpy does
        def __init__(self, x):
            self.__dict__.update(x=x, _dirty_vars=set())

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    ch.Ch = Ch
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = types.ModuleType("chumpy"), ch
    try:
        official = dict(
            arrays,
            shapedirs=Ch(arrays["shapedirs"]),
            J_regressor=scipy.sparse.csc_matrix(arrays["J_regressor"]),
            bs_style="lbs",
        )
        path.write_bytes(pickle.dumps(official, protocol=2))
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]


def subdivided(arrays: dict) -> dict:
    """A body model's SMPL arrays with every triangle split in four: the same body with about
    four times the vertices, each new one (an edge's midpoint) given its edge's mean shape
    directions and weights; the regressor reads the old vertices alone."""
    import trimesh

    V = len(arrays["v_template"])
    per_vertex = {
        "shapedirs": arrays["shapedirs"].reshape(V, -1),
        "posedirs": arrays["posedirs"].reshape(V, -1),
        "weights": arrays["weights"],
    }
    vertices, faces, extra = trimesh.remesh.subdivide(
        arrays["v_template"], arrays["f"], vertex_attributes=per_vertex
    )
    out = dict(arrays, v_template=vertices.astype(np.float32), f=faces.astype(np.int64))
    out.update({k: extra[k].reshape(len(vertices), *arrays[k].shape[1:]) for k in per_vertex})
    out["J_regressor"] = np.pad(arrays["J_regressor"], ((0, 0), (0, len(vertices) - V)))
    return out
