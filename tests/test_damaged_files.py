"""Damaged files: every checkpoint loader names the file and the fix in one line (exit status 2
on the command line), a damaged cache entry is rebuilt with a one-line warning, and every save
is atomic (a failed save leaves the old file and no temporary file behind)."""

import dataclasses
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from avatarlib.checkpoint import DamagedFileError, save_atomic
from data_synth import cache
from pipeline import ag3d, coarse, detail, feature_net

ROOT = Path(__file__).resolve().parent.parent
# name: (its loader, given a path; the command that retrains it; the module constant to point
# at a copy so that the copy is taken for the shipped file)
SHIPPED = {
    "gdna_coarse": (lambda p: coarse.load(p), "python -m pipeline train"),
    "gdna_detail": (detail.load, "python -m pipeline detail --variant adversarial"),
    "gdna_detail_cosine": (detail.load, "python -m pipeline detail --variant cosine"),
    "ag3d": (lambda p: ag3d.load("normal", p), "python -m pipeline ag3d --variant normal"),
    "ag3d_no_normal": (
        lambda p: ag3d.load("no_normal", p),
        "python -m pipeline ag3d --variant no_normal",
    ),
    "feature_net": (lambda p: feature_net.load(p), "python -m pipeline feature-net"),
}


def _damage(data: bytes, how: str) -> bytes:
    if how == "truncated":  # the first 100 kB, or half of a small file
        return data[: min(100_000, len(data) // 2)]
    if how == "empty":
        return b""
    return np.random.default_rng(0).bytes(50_000)  # random bytes


def _ship_at(monkeypatch, name: str, path: Path) -> None:
    """Make the pipeline take ``path`` for the shipped checkpoint ``name`` (nothing in
    checkpoints/ is touched)."""
    if name == "gdna_coarse":
        monkeypatch.setattr(coarse, "CHECKPOINT", str(path))
    elif name == "feature_net":
        monkeypatch.setattr(feature_net, "CHECKPOINT", str(path))
    elif name.startswith("gdna_detail"):
        variant = "cosine" if name.endswith("cosine") else "adversarial"
        monkeypatch.setitem(detail.CHECKPOINTS, variant, str(path))
    else:
        variant = {"ag3d": "normal", "ag3d_no_normal": "no_normal"}[name]
        monkeypatch.setitem(ag3d.CHECKPOINTS, variant, str(path))


def _one_line_error(load, path) -> str:
    with pytest.raises(DamagedFileError) as caught:
        load(str(path))
    message = str(caught.value)
    assert isinstance(caught.value, ValueError)
    assert "\n" not in message and len(message) < 400, message
    return message


@pytest.mark.parametrize("how", ["truncated", "empty", "random"])
@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_damaged_shipped_checkpoint_names_the_file_and_the_fix(tmp_path, monkeypatch, name, how):
    load, command = SHIPPED[name]
    shipped = ROOT / "checkpoints" / f"{name}.pt"
    copy = tmp_path / "checkpoints" / f"{name}.pt"
    copy.parent.mkdir()
    copy.write_bytes(_damage(shipped.read_bytes(), how))
    _ship_at(monkeypatch, name, copy)
    message = _one_line_error(load, copy)
    assert message.startswith(f"{copy} is damaged ("), message
    assert f"`{command}`" in message, message
    assert f"`git checkout -- checkpoints/{name}.pt`" in message, message
    if how == "truncated":
        assert "cut short" in message
    if how == "empty":
        assert "empty file" in message


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_damaged_copy_elsewhere_is_retrained_into_its_folder(tmp_path, name):
    load, command = SHIPPED[name]
    copy = tmp_path / f"{name}.pt"
    copy.write_bytes(_damage((ROOT / "checkpoints" / f"{name}.pt").read_bytes(), "truncated"))
    message = _one_line_error(load, copy)
    # train and feature-net --out: a file; the others: a folder
    out = copy if name in ("gdna_coarse", "feature_net") else tmp_path
    assert f"`{command} --out {out}`" in message and "git checkout" not in message, message


class _Weights(torch.nn.Module):
    """Stands in for AG3D (whose body distance grid takes minutes to build): takes any weights."""

    def load_state_dict(self, state, strict=True):
        self.state = state


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_intact_copies_still_load(tmp_path, monkeypatch, name):
    load, _ = SHIPPED[name]
    copy = tmp_path / f"{name}.pt"
    shutil.copyfile(ROOT / "checkpoints" / f"{name}.pt", copy)
    if name.startswith("ag3d"):  # the shipped models are built for real in test_ag3d.py
        built = []
        monkeypatch.setattr(
            ag3d,
            "build",
            lambda config, search, body=None: built.append((config, search)) or (_Weights(), None),
        )
    model, *_ = load(str(copy))
    if name.startswith("ag3d"):
        # a model saved before the padding was a setting was trained with zero padding
        padding = torch.load(copy, weights_only=False)["config"].get("superres_padding", "zeros")
        config = dataclasses.replace(ag3d.CONFIG, superres_padding=padding)
        assert built == [(config, "snarf")]
        assert model.state.keys() == torch.load(copy, weights_only=False)["model"].keys()


def test_another_kind_of_checkpoint_or_misfitting_weights(tmp_path):
    message = _one_line_error(lambda p: coarse.load(p), ROOT / "checkpoints" / "ag3d.pt")
    assert "not this kind of checkpoint: no codes" in message
    message = _one_line_error(detail.load, ROOT / "checkpoints" / "gdna_coarse.pt")
    assert "no field" in message
    torch.save([1, 2, 3], tmp_path / "list.pt")
    assert "holds a list" in _one_line_error(lambda p: coarse.load(p), tmp_path / "list.pt")
    state = torch.load(ROOT / "checkpoints" / "gdna_coarse.pt", weights_only=False)
    name = next(iter(state["model"]))
    state["model"][name] = torch.zeros(3, 1, 4)  # the wrong shape
    torch.save(state, tmp_path / "misfit.pt")
    message = _one_line_error(lambda p: coarse.load(p), tmp_path / "misfit.pt")
    assert "does not fit the model" in message and name in message, message


def test_damaged_resume_state_says_delete_it(tmp_path):
    from avatarlib.ag3d.training import AG3DRecipe, ImageData, train_ag3d
    from avatarlib.gdna.detail import DetailRecipe, NormalField, SurfaceCache, train_detail
    from avatarlib.gdna.latent_codes import LatentCodes
    from avatarlib.training import fit

    path = tmp_path / "work" / "train.pt"
    path.parent.mkdir()
    path.write_bytes(_damage((ROOT / "checkpoints" / "gdna_detail.pt").read_bytes(), "truncated"))
    net = torch.nn.Linear(2, 1)
    runs = {
        "fit": lambda: fit(
            net,
            torch.optim.SGD(net.parameters(), 0.1),
            lambda step: (net(torch.ones(1, 2)).sum(), {}),
            3,
            checkpoint=str(path),
            progress=False,
        ),
        "detail": lambda: train_detail(
            NormalField(2, 4, 16, 3),
            LatentCodes(1, 2),
            None,
            SurfaceCache(
                *[torch.zeros(0, dtype=torch.long)] * 2,
                torch.zeros(2, dtype=torch.long),
                *[torch.zeros(0)] * 5,
                resolution=4,
            ),
            torch.zeros(1, 3, 4, 4),
            DetailRecipe(steps=3, adversarial=0.0),
            str(path),
            progress=False,
        ),
    }
    model = torch.nn.Module()
    model.density, model.other = torch.nn.Linear(1, 1), torch.nn.Linear(1, 1)
    data = ImageData(torch.zeros(1, 3, 4, 4), *[torch.zeros(1)] * 5)
    runs["ag3d"] = lambda: train_ag3d(
        model, torch.nn.Linear(1, 1), data, AG3DRecipe(steps=3), str(path)
    )
    for name, run in runs.items():
        message = _one_line_error(lambda _: run(), path)
        assert message.startswith(f"{path} is damaged (cut short"), (name, message)
        assert message.endswith("delete it to train from the start, or pass another path"), name
    assert net.weight.grad is None  # nothing trained from a damaged state


def test_command_line_damaged_checkpoint_one_line_exit_2(tmp_path):
    damaged = tmp_path / "gdna_coarse.pt"
    damaged.write_bytes(
        _damage((ROOT / "checkpoints" / "gdna_coarse.pt").read_bytes(), "truncated")
    )
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            "run",
            "--checkpoint",
            str(damaged),
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0] == (
        f"python -m pipeline: error: {damaged} is damaged (cut short: 100000 "
        f"bytes, the end of the archive is missing): retrain it with "
        f"`python -m pipeline train --out {damaged}`"
    ), lines[0]
    assert not (tmp_path / "out").exists()  # nothing written
    assert damaged.stat().st_size == 100_000  # and the damaged file left for the user


def test_main_job_stops_before_writing_when_the_detail_model_is_damaged(tmp_path, monkeypatch):
    """The job loads both of its models before it writes anything: a damaged detail model stops
    it with the one-line error and an empty output folder, not after the pictures."""
    from pipeline import job

    damaged = tmp_path / "gdna_detail.pt"
    damaged.write_bytes(
        _damage((ROOT / "checkpoints" / "gdna_detail.pt").read_bytes(), "truncated")
    )
    _ship_at(monkeypatch, "gdna_detail", damaged)
    with pytest.raises(DamagedFileError, match="gdna_detail.pt is damaged"):
        job.run(str(tmp_path / "out"), avatars=1, frames=2, resolution=32, progress=False)
    assert not (tmp_path / "out").exists()


# ---- saves: atomic, in the format the loaders read ----------------------------------------


def _half_then_fail(state, f, *args, **kwargs):
    (open(f, "wb") if isinstance(f, (str, os.PathLike)) else f).write(b"PK\x03\x04half")
    raise KeyboardInterrupt  # a run killed in the middle of a save


def test_saves_are_atomic(tmp_path, monkeypatch):
    from avatarlib.gdna.latent_codes import LatentCodes

    saves = {
        "save_atomic": lambda p: save_atomic(p, {"a": 1}),
        "coarse": lambda p: coarse.save(
            p, torch.nn.Linear(1, 1), LatentCodes(2, 2), [], coarse.RECIPE
        ),
        "detail": lambda p: detail.save(p, torch.nn.Linear(1, 1), LatentCodes(2, 2), []),
        "ag3d": lambda p: ag3d.save(
            p, types.SimpleNamespace(state_dict=dict, config=ag3d.CONFIG), {}, ag3d.RECIPE, "normal"
        ),
    }
    for name, save in saves.items():
        folder = tmp_path / name
        path = folder / "model.pt"
        save(path)  # a first save goes through
        before = path.read_bytes()
        assert isinstance(torch.load(path, weights_only=False), dict)
        with monkeypatch.context() as m:
            m.setattr(torch, "save", _half_then_fail)
            with pytest.raises(KeyboardInterrupt):
                save(path)
        assert path.read_bytes() == before, name  # the old file, whole
        assert os.listdir(folder) == ["model.pt"], name  # and no temporary file


def test_coarse_save_round_trip(tmp_path):
    model, codes, info = coarse.load(coarse.CHECKPOINT)
    coarse.save(
        tmp_path / "c.pt", model, codes, info["history"], types.SimpleNamespace(**info["recipe"])
    )
    again, again_codes, again_info = coarse.load(str(tmp_path / "c.pt"))
    assert torch.equal(again_codes.codes, codes.codes) and again_info == info
    for (k, v), (k2, v2) in zip(model.state_dict().items(), again.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)


# ---- caches: a damaged entry is rebuilt, with one line of warning -------------------------


@pytest.mark.parametrize("how", ["truncated", "empty", "random", "checksum"])
def test_damaged_cache_entry_is_rebuilt_with_a_warning(tmp_path, capsys, how):
    path = str(tmp_path / "entry.npz")
    builds = []

    def build():
        builds.append(1)
        return {"x": np.arange(10_000.0), "y": np.ones((3, 4), np.int32)}

    first = cache.cached(path, build)
    assert cache.cached(path, build)["x"].sum() == first["x"].sum() and len(builds) == 1
    assert capsys.readouterr().err == ""  # an intact entry: no warning
    data = Path(path).read_bytes()
    if how == "checksum":
        arrays = dict(np.load(path))
        arrays["x"] = arrays["x"] + 1
        np.savez(path, **arrays)
    else:
        Path(path).write_bytes(_damage(data, how))
    again = cache.cached(path, build)
    assert len(builds) == 2  # rebuilt
    np.testing.assert_array_equal(again["x"], first["x"])
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"warning: {path} is damaged ("), err
    assert err[0].endswith("): rebuilding it"), err
    whole = cache.load(path)  # whole again
    assert whole is not None and whole.keys() == first.keys()
    np.testing.assert_array_equal(whole["y"], first["y"])
    assert os.listdir(tmp_path) == ["entry.npz"]


def test_damaged_surface_cache_entry_is_rebuilt_with_a_warning(tmp_path, monkeypatch, capsys):
    from avatarlib.gdna.detail import SurfaceCache
    from avatarlib.gdna.latent_codes import LatentCodes

    built = []

    def fake_surface_cache(model, z, betas, bones, azimuths, *args, subject):
        built.append(subject)
        return SurfaceCache(
            torch.tensor([subject]),
            torch.tensor([0]),
            torch.tensor([0, 2]),
            torch.tensor([0, 1]),
            torch.rand(2, 3),
            torch.rand(2, 4),
            torch.rand(2, 3),
            torch.eye(3).expand(2, 3, 3),
            resolution=4,
        )

    scans = types.SimpleNamespace(betas=torch.zeros(2, 10), bones=torch.eye(4).expand(2, 24, 4, 4))
    monkeypatch.setattr(detail, "surface_cache", fake_surface_cache)
    monkeypatch.setattr(detail, "load_population", lambda n: scans)
    monkeypatch.setattr(detail, "default_cache_dir", lambda: str(tmp_path / "cache"))
    monkeypatch.setattr(detail.coarse, "body_bounds", lambda body, betas: None)
    checkpoint = tmp_path / "coarse.pt"
    checkpoint.write_bytes(b"a coarse model")
    codes = LatentCodes(2, 3)
    first = detail.population_cache(None, codes, 2, str(checkpoint))
    assert built == [0, 1]
    (folder,) = (tmp_path / "cache" / "detail_cache").iterdir()
    entry = folder / sorted(os.listdir(folder))[0]
    assert detail.population_cache(None, codes, 2, str(checkpoint)).neutral.equal(first.neutral)
    assert built == [0, 1] and capsys.readouterr().err == ""
    entry.write_bytes(entry.read_bytes()[:200])
    again = detail.population_cache(None, codes, 2, str(checkpoint))
    assert built == [0, 1, 0]  # the damaged one rebuilt, the other read
    assert again.neutral[2:].equal(first.neutral[2:])
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"warning: {entry} is damaged ("), err
    assert err[0].endswith("): rebuilding it")
    assert torch.load(entry)["resolution"] == 4  # whole again
    r = detail.normal_maps.RESOLUTION
    assert sorted(os.listdir(folder)) == [f"subject0_r{r}.pt", f"subject1_r{r}.pt"]


@pytest.mark.slow
def test_command_line_damaged_cache_entry_is_rebuilt(tmp_path):
    args = [
        sys.executable,
        "-m",
        "data_synth",
        "--cache",
        str(tmp_path),
        "scans",
        "--subjects",
        "1",
        "--near",
        "100",
        "--box",
        "10",
        "--workers",
        "1",
    ]
    first = subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert first.returncode == 0, first.stderr
    (entry,) = (tmp_path / "scans").iterdir()
    before, data = cache.load(str(entry)), entry.read_bytes()
    entry.write_bytes(data[: len(data) // 2])
    again = subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert again.returncode == 0 and "Traceback" not in again.stderr, again.stderr
    warnings = [line for line in again.stderr.splitlines() if "damaged" in line]
    assert warnings == [
        f"warning: {entry} is damaged (cut short: {len(data) // 2} bytes, the "
        f"end of the archive is missing): rebuilding it"
    ], again.stderr
    rebuilt = cache.load(str(entry))  # rebuilt, whole, to the same arrays
    assert rebuilt is not None and rebuilt.keys() == before.keys()
    for k in before:
        np.testing.assert_array_equal(rebuilt[k], before[k])
