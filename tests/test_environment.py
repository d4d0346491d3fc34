"""environment.yml mirrors requirements.txt (no conda here to check it otherwise)."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _pins(lines):
    return sorted(s.strip() for s in lines if s.strip() and not s.strip().startswith("#"))


def test_environment_mirrors_requirements():
    requirements = _pins((ROOT / "requirements.txt").read_text().splitlines())
    text = (ROOT / "environment.yml").read_text()
    pip_block = text.split("- pip:", 1)[1].splitlines()
    env = _pins(re.sub(r"^\s*-\s*", "", s) for s in pip_block if s.strip().startswith("-"))
    assert env == requirements
    assert "python=3.11" in text
    assert all("==" in p for p in requirements), "every requirement is an exact pin"
    assert "torch==2.13.0" in requirements
