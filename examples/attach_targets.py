"""Attach focal-prep targets to samples of a LeRobot dataset, joined on (episode, frame).

    python examples/attach_targets.py DATASET_ROOT RELEASE_DIR

Works the same for an openpi LeRobot dataset: the release is keyed by the source's
``episode_index`` and ``frame_index`` (and its global ``index``), never by position.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def attach_targets(dataset_root: Path, release: Path, indices: list[int]) -> list[tuple[dict, dict]]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from focal_prep.release import ReleaseReader

    ds = LeRobotDataset("local/dataset", root=dataset_root)
    targets = ReleaseReader(release, scopes=("subtask",))
    out = []
    for i in indices:
        sample = ds[i]
        row = targets.get(int(sample["episode_index"]), int(sample["frame_index"]))
        sample = {k: v for k, v in sample.items() if not hasattr(v, "shape") or v.ndim < 3} | {"observation_image_shape": tuple(sample["image"].shape)}
        out.append((sample, row))
    return out


if __name__ == "__main__":
    for sample, row in attach_targets(Path(sys.argv[1]), Path(sys.argv[2]), indices=[0, 1]):
        print(int(sample["episode_index"]), int(sample["frame_index"]), row["subtask_text"], row["geometry_subtask"][:4])
