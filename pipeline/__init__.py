"""The main job: gDNA trained on the stick-figure world, sampled, reposed and rendered."""

import os

# the shipped models: gdna_coarse.pt, gdna_detail*.pt, ag3d*.pt
CHECKPOINTS_DIR = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "checkpoints"))
