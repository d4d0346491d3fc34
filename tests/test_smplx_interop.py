"""The stick figure written in SMPL's format loads in smplx and poses the same vertices."""

import pickle
import sys

import numpy as np
import pytest
import torch
from smpl_files import official_pickle

from avatarlib import BodyModel
from avatarlib.body.smpl_io import read_smpl_file

smplx = pytest.importorskip("smplx")


@pytest.fixture(scope="module")
def smpl_file(tmp_path_factory, body):
    path = tmp_path_factory.mktemp("smpl") / "SMPL_NEUTRAL.pkl"
    body.save(str(path))
    return path


def _smplx_model(path):
    # smplx's extra joints are copies of fixed vertex ids; ours are any valid indices
    ids = {name: i for i, name in enumerate(["nose", "reye", "leye", "rear", "lear"])}
    return smplx.SMPL(str(path), vertex_ids=ids, use_hands=False, use_feet_keypoints=False)


def test_smplx_poses_the_same_vertices(smpl_file, body, rng):
    model = _smplx_model(smpl_file)
    for _ in range(3):
        betas = torch.tensor(rng.normal(0, 1, (4, 10)), dtype=torch.float32)
        pose = torch.tensor(rng.normal(0, 0.6, (4, 24, 3)), dtype=torch.float32)
        transl = torch.tensor(rng.normal(0, 0.3, (4, 3)), dtype=torch.float32)
        ref = model(
            betas=betas,
            global_orient=pose[:, 0],
            body_pose=pose[:, 1:].reshape(4, -1),
            transl=transl,
        )
        out = body(betas, pose, transl)
        assert (out.vertices - ref.vertices).abs().max() < 2e-6
        assert (out.joints - ref.joints[:, :24]).abs().max() < 2e-6


def test_file_round_trip(smpl_file, body):
    loaded = BodyModel.from_file(str(smpl_file))
    for name in ("v_template", "shapedirs", "J_regressor", "weights", "parents", "faces"):
        assert torch.equal(getattr(loaded, name), getattr(body, name)), name


def test_reads_chumpy_pickles_without_chumpy(tmp_path, body):
    """An official-style file: shapedirs as a chumpy object, J_regressor as scipy sparse."""
    arrays = body.smpl_arrays()
    path = tmp_path / "official.pkl"
    official_pickle(path, arrays)
    assert "chumpy" not in sys.modules
    loaded = read_smpl_file(str(path))
    np.testing.assert_array_equal(loaded["shapedirs"], arrays["shapedirs"])
    np.testing.assert_array_equal(loaded["J_regressor"], arrays["J_regressor"])
    assert BodyModel.from_file(str(path)).num_betas == 10


def test_not_an_smpl_file(tmp_path):
    path = tmp_path / "x.pkl"
    path.write_bytes(pickle.dumps({"v_template": np.zeros((3, 3))}))
    with pytest.raises(ValueError, match="missing keys"):
        BodyModel.from_file(str(path))
