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


@pytest.fixture
def rng():
    return np.random.default_rng(0)
