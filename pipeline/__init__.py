"""The main job: gDNA trained on the stick-figure world, sampled, reposed and rendered."""

import os

# the shipped models: gdna_coarse.pt, gdna_detail*.pt, ag3d*.pt, feature_net.pt; and training/,
# the resume states of runs that span sittings
CHECKPOINTS_DIR = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "checkpoints"))
