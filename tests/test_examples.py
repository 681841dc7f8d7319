"""The trainer examples: a LeRobot DataLoader with worker processes, an openpi-style transform,
NumPy batches for JAX. Each result is checked against ReleaseReader rows."""

import numpy as np
import pytest

from focal_prep.config import load_run_config
from focal_prep.release import ReleaseReader


def test_dataloader_with_two_workers_joins_targets_by_key(demo_release):
    import torch
    from torch.utils.data import DataLoader, Subset

    from examples.attach_targets import LeRobotWithTargets

    cfg_path, rel = demo_release
    cfg = load_run_config(cfg_path)
    ds = LeRobotWithTargets(cfg.path(cfg.dataset.root), rel, repo_id=cfg.dataset.repo_id)
    reader = ReleaseReader(rel)
    picks = [0, 7, 30, len(ds) - 1, 45, 12]
    batches = list(DataLoader(Subset(ds, picks), batch_size=4, num_workers=2))
    assert [len(b["episode_index"]) for b in batches] == [4, 2]
    seen = 0
    for b in batches:
        assert b["target.geometry_subtask"].shape[1:] == (2048,) and b["target.motion_subtask"].dtype == torch.float32
        assert b["image"].shape[1:] == (3, 64, 64)
        for j in range(len(b["episode_index"])):
            row = reader.get(int(b["episode_index"][j]), int(b["frame_index"][j]))
            assert np.array_equal(b["target.geometry_subtask"][j].numpy(), row["geometry_subtask"])
            assert bool(b["target.motion_valid_subtask"][j]) == row["motion_valid_subtask"]
            assert b["target.subtask_text"][j] == row["subtask_text"]
            seen += 1
    assert seen == len(picks)


def test_openpi_transform_adds_standardized_targets_masks_and_subtask(demo_release):
    import pickle

    import torch

    from examples.openpi_transform import AddFocalTargets

    _, rel = demo_release
    raw = ReleaseReader(rel, raw=True)
    t = AddFocalTargets(str(rel), prompt_from_subtask=True)
    last = raw.episode(0)["length"] - 1
    for ep, fr in [(0, 3), (0, last), (1, 0)]:
        out = t({"episode_index": torch.tensor(ep), "frame_index": np.int64(fr), "prompt": "task text", "state": np.zeros(8)})
        r = raw.get(ep, fr)
        mean, std = raw.stats["geometry|subtask|mean"], raw.stats["geometry|subtask|std"]
        assert np.allclose(out["focal/geometry"], (r["geometry_subtask"] - mean) / std, atol=1e-5)
        assert out["focal/geometry"].dtype == np.float32 and out["focal/motion"].shape == (256,)
        assert bool(out["focal/motion_mask"]) == r["motion_valid_subtask"]
        assert out["focal/subtask"] == out["prompt"] == r["subtask_text"]
        assert out["state"].shape == (8,)
    assert not AddFocalTargets(str(rel))({"episode_index": 0, "frame_index": last})["focal/motion_mask"]  # the last frame has no clip
    two = AddFocalTargets(str(rel), scopes=("subtask", "full"))({"episode_index": 0, "frame_index": 3})
    assert {"focal/geometry_subtask", "focal/geometry_full", "focal/motion_mask_full"} <= set(two)
    assert pickle.loads(pickle.dumps(t))({"episode_index": 0, "frame_index": 3})["focal/subtask"] == raw.get(0, 3)["subtask_text"]
    with pytest.raises(KeyError, match="needs 'frame_index'"):
        t({"episode_index": 0})
    with pytest.raises(KeyError, match="no row for episode 99, frame 0"):
        t({"episode_index": 99, "frame_index": 0})


def test_numpy_batches_cover_every_row_once_and_are_seeded(demo_release):
    from examples.numpy_batches import numpy_batches

    _, rel = demo_release
    reader = ReleaseReader(rel, scopes=("subtask", "task"))
    n = len(reader)
    batches = list(numpy_batches(reader, batch_size=16, seed=1))
    idx = np.concatenate([b["index"] for b in batches])
    assert sorted(idx.tolist()) == sorted(reader.column("index")) and len(idx) == n
    b = batches[0]
    assert b["geometry_subtask"].shape == (16, 2048) and b["geometry_subtask"].dtype == np.float32
    assert b["motion_task"].shape == (16, 256) and b["motion_valid_task"].dtype == bool and b["episode_index"].dtype == np.int64
    for j in (0, 5, 15):
        row = reader.by_index(int(b["index"][j]))
        assert np.array_equal(b["geometry_subtask"][j], row["geometry_subtask"]) and b["subtask_text"][j] == row["subtask_text"]
    again = list(numpy_batches(reader, batch_size=16, seed=1))
    assert all(np.array_equal(x["index"], y["index"]) for x, y in zip(batches, again))
    other = next(numpy_batches(reader, batch_size=16, seed=1, epoch=1))
    assert not np.array_equal(other["index"], b["index"])
    dropped = list(numpy_batches(reader, batch_size=16, shuffle=False, drop_last=True))
    assert all(len(x["index"]) == 16 for x in dropped) and len(dropped) == n // 16
    assert np.array_equal(dropped[0]["index"], np.asarray(reader.column("index")[:16]))
