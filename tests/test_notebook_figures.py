"""A chapter's figures show in the notebook: ``setup_notebook`` keeps a kernel's inline backend
(without a display, Agg would draw nothing there), while the grader's kernels, which set
``MPLBACKEND=Agg``, still draw none."""

import nbformat
import pytest
from nbclient import NotebookClient

SOURCE = """\
from course import setup_notebook
setup_notebook()
import matplotlib.pyplot as plt
plt.plot([0, 1], [1, 0])
plt.show()
"""


def figure_outputs(env_backend):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell(SOURCE)]
    with pytest.MonkeyPatch.context() as patch:
        patch.delenv("DISPLAY", raising=False)
        if env_backend:
            patch.setenv("MPLBACKEND", env_backend)
        else:
            patch.delenv("MPLBACKEND", raising=False)
        NotebookClient(nb, kernel_name="python3", timeout=120).execute()
    return [o for o in nb.cells[0].outputs if "image/png" in o.get("data", {})]


def test_a_kernel_without_a_display_shows_the_figure():
    assert len(figure_outputs(None)) == 1


def test_the_graders_agg_kernels_draw_none():
    assert figure_outputs("Agg") == []
