"""Checks of the toy chapter ch99, which the tests of the course machinery release and grade."""

from course.exercises import CheckFailed, Exercise, run_check


def check_square(square) -> str:
    for x in (0, 1, -3, 2.5):
        if square(x) != x * x:
            raise CheckFailed(f"square({x}) returned {square(x)!r}, expected {x * x!r}")
    return "4 values match x * x"


def check_add(add) -> str:
    for a, b in ((0, 0), (1, 2), (-3, 5)):
        if add(a, b) != a + b:
            raise CheckFailed(f"add({a}, {b}) returned {add(a, b)!r}, expected {a + b!r}")
    return "3 sums match"


EXERCISES = {
    "square": Exercise("square", "square", 2, check_square, forbidden=("pow", "math")),
    "add": Exercise("add", "add", 3, check_add, forbidden=("operator", "sum")),
}


def check(exercise_id: str, function) -> None:
    """What the check cells call."""
    run_check(EXERCISES, exercise_id, function)
