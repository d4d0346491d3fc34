"""Reading and writing body models in SMPL's file format, without chumpy.

SMPL's official pickles hold ``chumpy`` arrays (and a scipy sparse joint regressor); chumpy does
not import on current numpy. :func:`read_smpl_file` unpickles with every chumpy class replaced by
a stand-in that keeps the pickled state, then takes the array each stand-in carries (a chumpy
``Ch`` pickles its value under the key ``"x"``).

The seven keys every SMPL reader needs (``smplx`` included) are listed in :data:`SMPL_KEYS`.
"""

from __future__ import annotations

import os
import pickle
import tempfile

import numpy as np

SMPL_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")


class _ChumpyStandIn:
    """Takes the place of any chumpy class while unpickling."""

    def __init__(self, *args, **kwargs):
        self.state = None

    def __setstate__(self, state):
        self.state = state

    def to_array(self) -> np.ndarray:
        if isinstance(self.state, dict) and "x" in self.state:
            return np.asarray(self.state["x"])
        raise ValueError(
            "a chumpy object in the SMPL file carries no array under 'x'; "
            "re-export the model with plain numpy arrays"
        )


class _NoChumpyUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module.split(".")[0] == "chumpy":
            return _ChumpyStandIn
        return super().find_class(module, name)


def _plain(value):
    if isinstance(value, _ChumpyStandIn):
        return value.to_array()
    if hasattr(value, "toarray"):  # scipy sparse matrix (SMPL's J_regressor)
        return value.toarray()
    return value


def read_smpl_file(path: str) -> dict:
    """Arrays of an SMPL model file: ``.pkl`` (official or plain) or ``.npz``."""
    if str(path).endswith(".npz"):
        with np.load(path, allow_pickle=False) as data:
            arrays = dict(data)
    else:
        with open(path, "rb") as f:
            arrays = _NoChumpyUnpickler(f, encoding="latin1").load()
        if not isinstance(arrays, dict):
            raise ValueError(
                f"{path}: expected a pickled dict of SMPL arrays, got {type(arrays).__name__}"
            )
        arrays = {k: _plain(v) for k, v in arrays.items()}
    missing = [k for k in SMPL_KEYS if k not in arrays and k != "posedirs"]
    if missing:
        raise ValueError(f"{path}: not an SMPL model file, missing keys {missing}")
    return arrays


def write_smpl_file(path: str, arrays: dict) -> None:
    """Write the SMPL keys as a plain-numpy pickle that ``smplx.SMPL`` loads (atomically)."""
    plain = {k: np.asarray(arrays[k]) for k in SMPL_KEYS}
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            pickle.dump(plain, f, protocol=2)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
