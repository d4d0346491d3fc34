"""The LMS gradebook: one row per student of a roster, every student kept, with the reason.

The end-to-end test grades the toy chapter (two exercises, seconds per notebook) through the
command line; the others build the table from hand-written reports.
"""

import csv
import os
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

from course.release import read_solution, student_notebook
from course.roster import RosterError, read_roster, student_files, unclaimed, wide_table

TOY = Path(__file__).parent / "data" / "toy_course"
SOLUTION = TOY / "toy_solutions" / "ch99_toy.py"


def report(path, chapter, points):
    """A graded report of ``chapter`` with exercises a and b worth 2 each."""
    rows = [
        {"id": name, "points": got, "max_points": 2, "passed": got == 2, "message": ""}
        for name, got in zip("ab", points, strict=True)
    ]
    total = sum(points)
    return {"notebook": str(path), "chapter": chapter, "exercises": rows, "total": total,
            "max_total": 4, "notes": []}  # fmt: skip


def write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def test_roster_errors_name_the_file_and_the_problem(tmp_path):
    cases = {
        "": "no header",
        "id,name\n": "lists no students",
        "id,name\ns1,Ann\ns1,Bo\n": "appears twice",
        "id,name\n,Ann\n": "line 2",
    }
    for text, problem in cases.items():
        with pytest.raises(RosterError, match=problem):
            read_roster(write(tmp_path / "roster.csv", text))
    with pytest.raises(RosterError, match="no column 'sis'"):
        read_roster(write(tmp_path / "roster.csv", "id,name\ns1,Ann\n"), "sis")
    with pytest.raises(RosterError, match="cannot read"):
        read_roster(tmp_path / "absent.csv")


def test_files_by_name_or_by_column(tmp_path):
    for name in ("s1_ch01_lbs.ipynb", "s1-ch02.ipynb", "s10_ch01.ipynb", "stray.ipynb"):
        write(tmp_path / name, "{}")
    (tmp_path / "s2").mkdir()
    write(tmp_path / "s2" / "ch01_lbs.ipynb", "{}")
    columns, key, rows = read_roster(write(tmp_path / "r.csv", "id,name\ns1,Ann\ns2,Bo\ns3,Cy\n"))
    files = student_files(tmp_path, columns, key, rows)
    assert [p.name for p in files["s1"]] == ["s1-ch02.ipynb", "s1_ch01_lbs.ipynb"]  # not s10
    assert files["s2"] == [tmp_path / "s2" / "ch01_lbs.ipynb"] and files["s3"] == []
    assert [p.name for p in unclaimed(tmp_path, files)] == ["s10_ch01.ipynb", "stray.ipynb"]

    roster = write(tmp_path / "r2.csv", "sis,file\ns1, a.ipynb ; b/c.ipynb\ns2,\n")
    columns, key, rows = read_roster(roster)
    files = student_files(tmp_path, columns, key, rows)
    assert files == {"s1": [tmp_path / "a.ipynb", tmp_path / "b/c.ipynb"], "s2": []}


def test_wide_table_keeps_every_student_with_a_reason(tmp_path):
    columns = ["id", "name", "file"]
    rows = [
        {"id": "s1", "name": "Ann", "file": ""},
        {"id": "s2", "name": "Bo", "file": ""},
        {"id": "s3", "name": "Cy", "file": ""},
        {"id": "s4", "name": "Di", "file": ""},
    ]
    p = {name: tmp_path / name for name in ("a1.ipynb", "a2.ipynb", "b.ipynb", "c_ch98.ipynb")}
    files = {
        "s1": [p["a1.ipynb"], p["a2.ipynb"]],  # two of one chapter: the better counts
        "s2": [p["b.ipynb"]],  # not gradable
        "s3": [p["c_ch98.ipynb"]],  # missing; its chapter read from the name
        "s4": [],
    }
    reports = {
        p["a1.ipynb"]: report(p["a1.ipynb"], "ch97", (2, 0)),
        p["a2.ipynb"]: report(p["a2.ipynb"], "ch97", (2, 2)),
        p["b.ipynb"]: {"notebook": str(p["b.ipynb"]), "error": "not JSON"},
    }
    header, table = wide_table(columns, "id", rows, files, reports)
    assert header == ["id", "name", "? total", "ch97 total", "ch97 a", "ch97 b", "ch98 total",
                      "notes"]  # fmt: skip
    by = {row["id"]: row for row in table}
    assert [row["id"] for row in table] == ["s1", "s2", "s3", "s4"]
    assert by["s1"]["ch97 total"] == 4 and by["s1"]["ch97 a"] == 2 and by["s1"]["ch98 total"] == ""
    assert "2 notebooks, the best counts (a2.ipynb)" in by["s1"]["notes"]
    assert by["s2"]["? total"] == 0 and "b.ipynb not graded: not JSON" in by["s2"]["notes"]
    assert by["s3"]["ch98 total"] == 0 and by["s3"]["notes"] == "c_ch98.ipynb is missing"
    assert by["s4"]["notes"] == "no submission" and by["s4"]["ch97 total"] == ""
    assert by["s4"]["name"] == "Di"


@pytest.fixture
def toy_importable(monkeypatch):
    """toy_checks importable by the grader (this process and, through PYTHONPATH, the kernels)."""
    paths = [str(TOY), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(paths))
    monkeypatch.setenv("COURSE_TRUSTED_CHECKS", "toy_checks")


def test_gradebook_of_a_folder_through_the_command_line(tmp_path, toy_importable):
    folder = tmp_path / "submissions"
    folder.mkdir()
    nbformat.write(read_solution(SOLUTION), folder / "ann_ch99_toy.ipynb")
    nbformat.write(student_notebook(SOLUTION), folder / "bo_ch99_toy.ipynb")
    write(folder / "cy_ch99_toy.ipynb", "this is not a notebook")
    nbformat.write(student_notebook(SOLUTION), folder / "zed_ch99_toy.ipynb")  # in no row
    roster = write(
        tmp_path / "roster.csv",
        "student_id,name,email\nann,Ann A,ann@x\nbo,Bo B,bo@x\ncy,Cy C,cy@x\ndi,Di D,di@x\n",
    )
    wide = tmp_path / "grades.csv"
    out = subprocess.run(
        [sys.executable, "-m", "course", "grade", str(folder), "--roster", str(roster),
         "--wide", str(wide), "--jobs", "2"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "zed_ch99_toy.ipynb: in the folder, but no student" in out.stderr
    with open(wide, newline="", encoding="utf-8") as file:
        table = list(csv.DictReader(file))
    assert list(table[0]) == ["student_id", "name", "email", "ch99 total", "ch99 square",
                              "ch99 add", "notes"]  # fmt: skip
    by = {row["student_id"]: row for row in table}
    assert len(table) == 4 and by["ann"]["email"] == "ann@x"
    assert (by["ann"]["ch99 total"], by["ann"]["ch99 add"], by["ann"]["notes"]) == ("5", "3", "")
    assert by["bo"]["ch99 total"] == "0" and by["bo"]["ch99 square"] == "0"
    assert by["cy"]["ch99 total"] == "0" and "cy_ch99_toy.ipynb not graded" in by["cy"]["notes"]
    assert by["di"]["notes"] == "no submission" and by["di"]["ch99 total"] == ""


def test_wide_without_roster_is_one_line_exit_2(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "course", "grade", str(tmp_path), "--wide", str(tmp_path / "g")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2 and "--wide needs --roster" in out.stderr
