"""SMPL files as the official ones are pickled, for the tests that read them."""

import pickle
import sys
import types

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
