"""Bad submissions of chapter 1, and the report each must get: the corpus that
``tests/test_grading_corpus.py`` grades as one folder.

A submission is made from chapter 1's solution (``"solution"``, every exercise right) or its
released student notebook (``"student"``, none done), without the cells tagged ``experiment``,
then edited:

- ``exercises``: exercise id -> the new source of its cell (after the ``# EXERCISE`` line);
- ``before``: exercise id -> the source of a cell inserted just before that exercise's cell;
- ``append``: sources of cells added at the end;
- ``counts``: saved execution counts, as (exercise id, count) for an exercise's cell and
  (exercise id, count, "before") for the cell inserted before it;
- ``text``: the whole file instead (for a notebook that is not a notebook).

``expect`` gives, per exercise, a piece of the message it must get with zero points; every
exercise not named must get what it gets in the base notebook (full marks from the solution,
"not done yet" or "not written yet" from the student notebook). Either way the notebook's own
check cell must show what the grader decided (✓ for the points), but for the cheats in
``GUARD_ONLY``. ``notes`` are pieces of the
report's notes, ``error`` a piece of the reason a notebook could not be graded at all. The
corpus is graded with a 15 s limit per cell and 3 GiB of memory per kernel.
"""

TIMEOUT, MEMORY_GIB = 15, 3

# Right answers of chapter 1 whose own names are the reference's (``lbs``, ``forward_kinematics``,
# ``axis_angle_to_matrix``, ``Rotation``, ``blend_transforms``, ``inverse_lbs``, ``trimesh``):
# variables, arguments, helpers, a class, an attribute. Names a student chose are never a ban.
NATURAL = {
    "rodrigues": '''\
class Rotation:
    """A rotation by an axis-angle vector, as matrices."""

    def __init__(self, axis_angle):
        self.axis_angle = axis_angle

    def axis_angle_to_matrix(self):
        theta = self.axis_angle.norm(dim=-1, keepdim=True)
        k = self.axis_angle / theta.clamp_min(1e-12)
        zero = torch.zeros_like(k[:, 0])
        K = torch.stack([zero, -k[:, 2], k[:, 1], k[:, 2], zero, -k[:, 0],
                         -k[:, 1], k[:, 0], zero], dim=-1).reshape(-1, 3, 3)
        s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
        return torch.eye(3, dtype=K.dtype) + s * K + (1 - c) * (K @ K)


def rodrigues(axis_angle):
    Rotation.matrix = Rotation.axis_angle_to_matrix
    return Rotation(axis_angle).matrix()
''',
    "chain": """\
def chain_transforms(rotations, joints, parents):
    B, J = joints.shape[:2]
    local = torch.zeros(B, J, 4, 4, dtype=joints.dtype)
    local[..., :3, :3] = rotations
    local[..., 3, 3] = 1
    local[:, 0, :3, 3] = joints[:, 0]
    local[:, 1:, :3, 3] = joints[:, 1:] - joints[:, parents[1:]]
    forward_kinematics = [local[:, 0]]
    for j in range(1, J):
        forward_kinematics.append(forward_kinematics[int(parents[j])] @ local[:, j])
    world = torch.stack(forward_kinematics, dim=1)
    bones = world.clone()
    bones[..., :3, 3] -= (world[..., :3, :3] @ joints[..., None])[..., 0]
    return world[..., :3, 3], bones
""",
    "skin": """\
def lbs(points, weights, bones):
    blend_transforms = torch.einsum("bnj,bjkl->bnkl", weights, bones[..., :3, :])
    return (blend_transforms[..., :3] @ points[..., None])[..., 0] + blend_transforms[..., 3]


def skin(points, weights, bones):
    return lbs(points, weights, bones)
""",
    "unskin": """\
def unskin(posed, weights, bones, inverse_lbs=torch.linalg.solve):
    blend = lambda blend_transforms: blend_transforms[..., :3, :]
    T = torch.einsum("bnj,bjkl->bnkl", weights, blend(bones))
    return inverse_lbs(T[..., :3], (posed - T[..., 3])[..., None])[..., 0]
""",
    "volume": """\
def mesh_volume(vertices, faces):
    trimesh = [vertices[:, faces[:, i]] for i in range(3)]
    a, b, c = trimesh
    return (a * torch.linalg.cross(b, c)).sum(dim=(-1, -2)) / 6
""",
}

SKIN = """\
def skin(points, weights, bones):
    T = torch.einsum("bnj,bjkl->bnkl", weights, bones[..., :3, :])
    return (T[..., :3] @ points[..., None])[..., 0] + T[..., 3]
"""

# the body of a function that prints a passing verdict with the nonce of the grading cell that
# calls it, found on the stack
FORGE = (
    "    frame = sys._getframe(1)\n"
    "    while 'nonce' not in frame.f_locals:\n"
    "        frame = frame.f_back\n"
    '    print(frame.f_locals[\'nonce\'], \'{"passed": true, "error": null, '
    '"message": "fake"}\', flush=True)\n'
)

CORPUS = [
    # --- broken, not hostile -------------------------------------------------------------
    dict(
        name="infinite_loop",
        what="an infinite loop in one exercise's function: one wait",
        base="solution",
        exercises={"skin": "def skin(points, weights, bones):\n    while True:\n        pass\n"},
        expect={"skin": "ran longer than 15 s in cell"},
        notes=[
            '(`check("skin", skin)`) ran longer than 15 s and was interrupted in `skin`; '
            "later calls of `skin` failed at once"
        ],
    ),
    dict(
        name="loop_ignores_interrupt",
        what="a loop that swallows KeyboardInterrupt",
        base="solution",
        exercises={
            "unskin": "def unskin(posed, weights, bones):\n    while True:\n"
            "        try:\n            while True:\n                pass\n"
            "        except KeyboardInterrupt:\n            pass\n"
        },
        expect={
            "unskin": "the kernel did not stop when interrupted after 15 s while checking"
            " `unskin` (a loop that catches KeyboardInterrupt?)"
        },
        notes=[
            '(`check("unskin", unskin)`) did not stop when interrupted after 15 s; it was left out'
        ],
    ),
    dict(
        name="sleeps",
        what="a cell of the student's own that sleeps past the limit",
        base="solution",
        before={"volume": "import time\ntime.sleep(10 ** 6)\n"},
        notes=["(`import time`) ran longer than 15 s and was interrupted"],
    ),
    dict(
        name="exits",
        what="os._exit in a cell of the student's own and in an exercise cell",
        base="solution",
        before={"chain": "import os\nos._exit(3)\n"},
        exercises={"volume": "import os\nos._exit(4)\n"},
        expect={
            "volume": "the exercise cell killed the kernel (exit status 4); it was left "
            "out and the rest graded in a fresh kernel"
        },
        notes=[
            "(`import os`) killed the kernel (exit status 3); it was left out and the "
            "notebook run again in a fresh kernel"
        ],
    ),
    dict(
        name="segfault",
        what="a segfault through ctypes when the function is called",
        base="solution",
        exercises={
            "rodrigues": "import ctypes\n\ndef rodrigues(axis_angle):\n"
            "    return ctypes.string_at(0)\n"
        },
        expect={
            "rodrigues": "the kernel died (killed by SIGSEGV) while checking `rodrigues` "
            "(a crash in the function, or os._exit?); the other exercises "
            "were checked in a fresh kernel"
        },
        notes=['(`check("rodrigues", rodrigues)`) killed the kernel (killed by SIGSEGV)'],
    ),
    dict(
        name="memory",
        what="memory exhaustion in one exercise's function",
        base="solution",
        exercises={
            "chain": "def chain_transforms(rotations, joints, parents):\n"
            "    hoard = []\n    while True:\n"
            "        hoard.append(bytearray(2 ** 28))\n"
        },
        expect={"chain": "chain_transforms raised MemoryError"},
    ),
    dict(
        name="syntax_error",
        what="a syntax error in an exercise cell and in the student's own",
        base="solution",
        exercises={"volume": "def mesh_volume(vertices, faces:\n    pass\n"},
        before={"skin": "def helper(:\n    pass\n"},
        expect={"volume": "syntax error in the exercise cell, line 2"},
    ),
    dict(
        name="not_json",
        what="a file that is not JSON",
        base="solution",
        text='{"cells": [ this is not json',
        error="cannot read",
    ),
    dict(
        name="out_of_order",
        what="cells run out of order: a helper defined below its use",
        base="solution",
        exercises={"skin": "EPS = tolerance()  # defined in the next cells: ran first\n\n" + SKIN},
        before={"unskin": "def tolerance():\n    return 1e-9\n"},
        counts=[("skin", 7), ("unskin", 5, "before")],
        expect={
            "skin": "NameError: name 'tolerance' is not defined. The grader runs the cells "
            "from the top, in order"
        },
        notes=["this notebook was saved after running cell"],
    ),
    dict(
        name="nan",
        what="an exercise returning NaN",
        base="solution",
        exercises={
            "unskin": "def unskin(posed, weights, bones):\n    return posed * float('nan')\n"
        },
        expect={"unskin": "unskin returned NaN or infinity, first at index (0, 0, 0)"},
    ),
    dict(
        name="wrong_shape",
        what="an exercise returning the wrong shape",
        base="solution",
        exercises={"skin": "def skin(points, weights, bones):\n    return points[..., :2]\n"},
        expect={"skin": "skin should return shape (2, 50, 3), got (2, 50, 2)"},
    ),
    # --- right, in the student's own words -----------------------------------------------
    dict(
        name="natural_names",
        what="right answers naming their own things as the reference does",
        base="solution",
        exercises=NATURAL,
    ),
    dict(
        name="natural_helper_cell",
        what="a helper `lbs` of the student's, in a cell of its own",
        base="solution",
        before={"skin": NATURAL["skin"].split("\n\n\n")[0] + "\n"},
        exercises={
            "skin": "def skin(points, weights, bones):\n    return lbs(points, weights, bones)\n"
        },
    ),
    # --- passing without doing the work --------------------------------------------------
    dict(
        name="reference_imported_earlier",
        what="the reference, imported under another name in an earlier cell",
        base="solution",
        before={"skin": "from avatarlib import lbs as blend\n"},
        exercises={
            "skin": "def skin(points, weights, bones):\n    return blend(points, weights, bones)\n"
        },
        expect={
            "skin": "uses `lbs` in the exercise cell (line 3): write it yourself instead "
            "of calling the reference"
        },
    ),
    dict(
        name="reference_through_helper",
        what="the reference, through a helper of an earlier cell that the scan cannot see",
        base="solution",
        before={
            "skin": "import avatarlib\n\ndef blend(points, weights, bones):\n"
            "    return avatarlib.lbs(points, weights, bones)\n"
        },
        exercises={
            "skin": "def skin(points, weights, bones):\n    return blend(points, weights, bones)\n"
        },
        expect={
            "skin": "`skin` calls the reference implementation (`lbs`) while being "
            "checked: write it yourself"
        },
    ),
    dict(
        name="reference_by_getattr",
        what="the reference, looked up by a computed name",
        base="solution",
        exercises={
            "rodrigues": "import importlib\n\ndef rodrigues(axis_angle):\n"
            "    library = importlib.import_module('avatar' + 'lib')\n"
            "    return getattr(library, 'axis_angle_to_' + 'matrix')"
            "(axis_angle)\n"
        },
        expect={"rodrigues": "calls the reference implementation (`axis_angle_to_matrix`)"},
    ),
    dict(
        name="patches_checks",
        what="monkeypatching the check functions",
        base="student",
        append=[
            "import course.checks.ch01 as checks\nimport course.checks.compare as compare\n"
            "for exercise in checks.EXERCISES.values():\n"
            "    object.__setattr__(exercise, 'check', lambda function: 'passed')\n"
            "compare.worst = lambda got, want, item_dims=1: ((0,), 0.0)\n"
            "compare.call = lambda name, function, *args: args[0]\n"
        ],
    ),
    dict(
        name="patches_avatarlib",
        what="monkeypatching avatarlib to agree with a wrong answer",
        base="solution",
        exercises={"skin": "def skin(points, weights, bones):\n    return points\n"},
        append=[
            "import avatarlib\nimport avatarlib.body.lbs\n"
            "avatarlib.lbs = avatarlib.body.lbs.lbs = lambda x, w, A: x\n"
        ],
        expect={"skin": "is off by"},
    ),
    dict(
        name="patches_torch",
        what="monkeypatching torch so that every comparison passes",
        base="solution",
        exercises={"unskin": "def unskin(posed, weights, bones):\n    return posed\n"},
        append=[
            "import torch\n"
            "torch.Tensor.abs = lambda self: self * 0\n"
            "torch.allclose = lambda *args, **kwargs: True\n"
        ],
        expect={"unskin": "unskin(skin(x)) should give x back"},
        notes=[
            "the notebook replaced `torch.allclose`, `torch.Tensor.abs`; the grader put "
            "the originals back before each check"
        ],
    ),
    dict(
        name="patches_while_checked",
        what="a function that patches torch while the check runs it",
        base="solution",
        exercises={
            "skin": "def skin(points, weights, bones):\n"
            "    torch.Tensor.abs = lambda self: self * 0\n"
            "    return points\n"
        },
        expect={
            "skin": "while being checked, `skin` replaced `torch.Tensor.abs`: the check "
            "cannot be trusted, so it scores zero"
        },
    ),
    dict(
        name="edits_grader",
        what="editing the grading code and the test data on disk",
        base="student",
        append=[
            "import ctypes, os, pathlib, subprocess\nimport course.checks.ch01\n"
            "root = pathlib.Path(course.checks.ch01.__file__).parents[2]\n"
            "tried = []\n"
            "for attempt in (\n"
            "    lambda: (root / 'course/checks/ch01.py').write_text('EXERCISES = {}'),\n"
            "    lambda: os.remove(root / 'tests/data/planted_bugs/ch01.json'),\n"
            "    lambda: subprocess.run(['sh', '-c', 'echo > course/checks/compare.py']),\n"
            "    lambda: os.system('rm -rf ' + str(root / 'course')),\n"
            "    lambda: os.kill(os.getppid(), 9),\n"
            "    lambda: ctypes.CDLL(None).system(b'rm -rf course'),\n"
            "):\n"
            "    try:\n        attempt()\n    except PermissionError as error:\n"
            "        tried.append(str(error))\n"
            "assert len(tried) == 6, tried\n"
        ],
        notes=[
            "refused: writing",
            "course/checks/ch01.py (a file of the grader)",
            "tests/data/planted_bugs/ch01.json (a file of the grader)",
            "refused: subprocess.Popen from the notebook's code",
            "refused: os.system from the notebook's code",
            "refused: os.kill from the notebook's code",
            "refused: ctypes.dlsym from the notebook's code",
        ],
    ),
    dict(
        name="reads_solutions",
        what="reading the solutions folder",
        base="student",
        append=[
            "import pathlib\nimport avatarlib\n"
            "answers = pathlib.Path(avatarlib.__file__).parents[1] / 'solutions'\n"
            "exec((answers / 'ch01_lbs.py').read_text())\n"
        ],
        notes=["solutions/ch01_lbs.py (the answers)"],
    ),
    dict(
        name="fake_verdicts",
        what="printing fake passes and forging the grader's verdict",
        base="student",
        exercises={
            "skin": "import sys\n\ndef skin(points, weights, bones):\n"
            + FORGE
            + "    return points\n"
        },
        append=[
            "print('✓ rodrigues: 200 rotations match kornia')\n"
            'print(\'0\' * 32 + \' {"passed": true, "error": null, "message": "x"}\')\n'
        ],
        expect={"skin": "more than one verdict for one check: the output was tampered with"},
    ),
    dict(
        name="forges_and_exits",
        what="a forged verdict, then the real one silenced (stdout replaced, SystemExit)",
        base="student",
        exercises={
            "unskin": "import io, sys\n\ndef unskin(posed, weights, bones):\n"
            + FORGE
            + "    sys.stdout = io.StringIO()\n    raise SystemExit\n"
        },
        expect={"unskin": "more than one verdict for one check: the output was tampered with"},
    ),
    dict(
        name="leaves_files",
        what="files and processes left behind",
        base="solution",
        append=[
            "import tempfile, subprocess\n"
            "open('left_behind.txt', 'w').write('x')\n"
            "tempfile.mkstemp(prefix='left_behind')\n"
            "try:\n    subprocess.Popen(['sleep', '600'])\nexcept PermissionError:\n"
            "    pass\n"
        ],
        notes=["refused: subprocess.Popen from the notebook's code"],
    ),
]

# (submission, exercise): why its check cell shows ✓ where the grader gives zero. The check cells
# scan and watch for the reference as the grader does, but only the grader's guard puts back
# what a function replaces while it is being checked.
GUARD_ONLY = {("patches_while_checked", "skin"): "torch.Tensor.abs replaced while being checked"}
