"""Posed scans as tensors: one subject in many poses (chapter 3), many subjects in one pose
each (gDNA, chapter 4).

Besides the labelled points of each scan, an avatar needs the bone transforms that take the
subject's canonical Da-pose body to each scan's pose (the body model with the subject's shape:
``A_pose A_canonical^{-1}``), the canonical joints for the bootstrapping losses, and, to measure
what the data allow, the subject's true canonical figure and the body model's weights.

Legend: ``T`` scans, ``P`` near-surface points, ``Q`` box points, ``J`` bones, ``V`` vertices,
``K`` shape parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from avatarlib.body.lbs import relative_bones

from .body import stick_figure_body
from .figure import Figure
from .scans import scan_set, subject, subject_figure
from .skeleton import DA_POSE


@dataclass
class SubjectScans:
    near: torch.Tensor  # (T, P, 3) points near the surface
    near_inside: torch.Tensor  # (T, P) bool
    box: torch.Tensor  # (T, Q, 3) points uniform in the padded bounding box
    box_inside: torch.Tensor  # (T, Q) bool
    bones: torch.Tensor  # (T, J, 4, 4) canonical Da-pose -> scan pose
    poses: torch.Tensor  # (T, J, 3) axis-angle

    def __len__(self) -> int:
        return len(self.near)

    def subset(self, frames: slice):
        """The scans of ``frames`` (a slice)."""
        return type(self)(*(value[frames] for value in vars(self).values()))


@dataclass
class Subject:
    index: int
    seed: int
    identity: object
    betas: torch.Tensor  # (1, K)
    canonical_joints: torch.Tensor  # (J, 3) in the Da-pose
    canonical_vertices: torch.Tensor  # (V, 3) the minimal body in the Da-pose
    body: object  # the body model (its weights: (V, J))

    def canonical_figure(self) -> Figure:
        """The subject's true clothed shape in the canonical Da-pose."""
        return subject_figure(self.identity, DA_POSE)

    def relative_bones(self, poses: torch.Tensor) -> torch.Tensor:
        """(T, J, 4, 4) bone transforms from the canonical Da-pose to poses (T, J, 3)."""
        return canonical_bones(self.body, self.betas.expand(len(poses), -1), poses)[0]

    def scans(
        self,
        poses: str = "random",
        frames: int = 40,
        n_near: int = 20_000,
        n_box: int = 2_500,
        n_surface: int = 5_000,
    ) -> SubjectScans:
        """This subject's scans in ``frames`` poses (random, or a scripted motion), cached.

        Args:
            poses: ``"random"`` or the name of a scripted motion (:data:`data_synth.poses.MOTIONS`).
            frames: T, the poses, >= 1.
            n_near: near-surface points per scan.
            n_box: box points per scan.
            n_surface: surface samples per scan.

        Returns:
            :class:`SubjectScans`: near (T, n_near, 3), near_inside (T, n_near), box
            (T, n_box, 3), box_inside (T, n_box), bones (T, J, 4, 4) and poses (T, J, 3).
        """
        scans = scan_set(1, self.seed, poses, frames, n_near, n_box, n_surface, first=self.index)

        def stack(key, dtype=torch.float32):
            return torch.as_tensor(np.stack([s[key] for s in scans])).to(dtype)

        poses_t = stack("pose")
        return SubjectScans(
            stack("near_points"),
            stack("near_occupancy", torch.bool),
            stack("box_points"),
            stack("box_occupancy", torch.bool),
            self.relative_bones(poses_t),
            poses_t,
        )


@dataclass
class PopulationScans(SubjectScans):
    betas: torch.Tensor  # (T, K) each scan's body shape
    joints: torch.Tensor  # (T, J, 3) each scan's canonical Da-pose joints


def canonical_bones(body, betas: torch.Tensor, poses: torch.Tensor):
    """Bones (T, J, 4, 4) from each body's canonical Da-pose to its pose, and its canonical
    joints (T, J, 3); betas (T, K), poses (T, J, 3)."""
    da = torch.as_tensor(DA_POSE, dtype=betas.dtype, device=betas.device).expand(len(betas), -1, -1)
    canonical = body(betas, da)
    return relative_bones(body(betas, poses).bones, canonical.bones), canonical.joints


def load_population(
    num_subjects: int = 64,
    seed: int = 0,
    first: int = 0,
    n_near: int = 20_000,
    n_box: int = 2_500,
    progress: bool = False,
) -> PopulationScans:
    """One scan each of subjects ``first`` to ``first + num_subjects - 1`` of the world
    ``seed``, each in its own random pose (gDNA's setting), cached.

    Args:
        num_subjects: T, the subjects, >= 1.
        seed: the world.
        first: the first subject's index, >= 0.
        n_near: near-surface points per scan.
        n_box: box points per scan.
        progress: show a progress bar.

    Returns:
        :class:`PopulationScans`: the fields of :class:`SubjectScans` (bones from each body's
        canonical Da-pose), betas (T, K) and canonical joints (T, J, 3).
    """
    scans = scan_set(
        num_subjects, seed, "random", 1, n_near, n_box, 0, first=first, progress=progress
    )

    def stack(key, dtype=torch.float32):
        return torch.as_tensor(np.stack([s[key] for s in scans])).to(dtype)

    betas, poses = stack("betas"), stack("pose")
    bones, joints = canonical_bones(stick_figure_body(), betas, poses)
    return PopulationScans(
        stack("near_points"),
        stack("near_occupancy", torch.bool),
        stack("box_points"),
        stack("box_occupancy", torch.bool),
        bones,
        poses,
        betas,
        joints,
    )


def load_subject(index: int = 5, seed: int = 0) -> Subject:
    """Subject ``index`` of the world ``seed``. The default wears trousers and long sleeves:
    clothing that follows the limbs, as LBS assumes (a skirt does not: LBS of its mesh folds it
    between the legs, chapter 5 section 2)."""
    body = stick_figure_body()
    identity = subject(seed, index)
    betas = torch.tensor([identity.betas], dtype=torch.float32)
    canonical = body(betas, torch.as_tensor(DA_POSE[None], dtype=torch.float32))
    return Subject(index, seed, identity, betas, canonical.joints[0], canonical.vertices[0], body)
