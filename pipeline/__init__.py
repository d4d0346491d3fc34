"""The main job: gDNA trained on the stick-figure world, sampled, reposed and rendered."""

import os

# the shipped models: gdna_coarse.pt, gdna_detail*.pt, ag3d*.pt, feature_net.pt; and training/,
# the resume states of runs that span sittings
CHECKPOINTS_DIR = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "checkpoints"))


def write_report(out_dir: str, name: str, report, text: str) -> None:
    """Write a measurement as ``<name>.json`` (``report``, for programs) and ``<name>.md``
    (``text``, its table for people) in ``out_dir``, made if missing."""
    import json

    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, f"{name}.json"), "w") as f:
        json.dump(report, f, indent=1)
    with open(os.path.join(out_dir, f"{name}.md"), "w") as f:
        f.write(text)
