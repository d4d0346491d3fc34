import os
import tempfile

import numpy as np
import pytest

from avatarlib.runtime import flush_denormals

flush_denormals()
# tests never touch the user's cache
os.environ.setdefault(
    "AVATAR_CACHE", os.path.join(tempfile.gettempdir(), "avatar_course_test_cache")
)


@pytest.fixture(scope="session")
def body():
    from data_synth.body import stick_figure_body

    return stick_figure_body()


@pytest.fixture(scope="session")
def rest(body):
    """The world's body at its mean shape in the canonical Da-pose (SNARF's and AG3D's rest
    pose): a BodyOutput of batch 1. Its bones carry the T-pose into the Da-pose;
    :func:`avatarlib.body.lbs.relative_bones` carries the Da-pose on into another pose."""
    import torch

    from data_synth.skeleton import DA_POSE

    return body(torch.zeros(1, body.num_betas), torch.as_tensor(DA_POSE[None], dtype=torch.float32))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


# The modules whose tests run notebooks (the chapters, the grader and its exports, the book) or
# train in subprocesses (torchrun, kill and resume): `make test-fast` (-m "not slow") leaves
# them out, with the tests marked slow one by one elsewhere.
SLOW_MODULES = {
    "test_body_model_file",
    "test_book",
    "test_chapters",
    "test_course_grade",
    "test_distributed",
    "test_gradescope",
    "test_grading_corpus",
    "test_kill_and_resume",
    "test_nbgrader",
    "test_notebook_figures",
    "test_roster",
}


def pytest_collection_modifyitems(items):
    for item in items:
        if item.module.__name__ in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)
