"""The shipped robosuite demo: regenerating an episode in the simulator gives the shipped data.

Needs the sim extra (robosuite 1.5.1, mujoco 3.3.7) and OSMesa; scripts/test.sh installs
both, so this runs in CI.
"""

import json
from pathlib import Path

import numpy as np
import yaml

from focal_prep.config import TaskManifest, load_run_config
from focal_prep.masks.sim import SimSidecarSource
from focal_prep.sources import open_source

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "demo" / "robosuite"
FRAMES = 12


def test_regenerated_episode_matches_the_shipped_one(tmp_path):
    """`focal-prep demo --kind robosuite` in a fresh interpreter (its own GL context), first
    frames of each task's first episode, against the shipped instance."""
    import os
    import subprocess
    import sys

    g = json.loads((SHIPPED / "sidecar/meta.json").read_text())["generator"]
    out = tmp_path / "regen"
    cmd = [sys.executable, "-m", "focal_prep.cli", "demo", str(out), "--kind", "robosuite", "--episodes-per-task", "1",
           "--size", str(g["size"]), "--seed", str(g["seed"]), "--max-frames", str(FRAMES)]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")}
    env["PYOPENGL_PLATFORM"] = env.get("PYOPENGL_PLATFORM", env["MUJOCO_GL"])
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    new_src, old_src = open_source(out / "dataset"), open_source(SHIPPED / "dataset")
    new_eps, old_eps = new_src.episodes(), old_src.episodes()
    pairs = [(0, 0), (1, 1)]  # (regenerated, shipped): the shipped plan starts with the same two (task, seed)
    for i, j in pairs:
        a, b = np.load(out / f"sidecar/episode_{i:06d}.npz"), np.load(SHIPPED / f"sidecar/episode_{j:06d}.npz")
        for view in ("image", "wrist_image"):
            differ = (a[f"seg|{view}"] != b[f"seg|{view}"][:FRAMES]).reshape(FRAMES, -1).sum(axis=1)
            assert not differ.any(), f"episode {i} {view}: pixels differing per frame {differ.tolist()}"  # lossless masks: identical
        assert new_eps[i].task == old_eps[j].task and new_eps[i].length == FRAMES
        assert np.allclose(new_src.column(new_eps[i], "state"), old_src.column(old_eps[j], "state")[:FRAMES], atol=1e-5)
        diff = np.abs(new_src.frames(new_eps[i], "image").astype(int) - old_src.frames(old_eps[j], "image")[:FRAMES])
        assert diff.mean() < 4  # AV1 is lossy (and the first frames of a shorter video encode differently)
    import h5py  # the robomimic-style raw/demo.hdf5 (replay source input): same states and model

    with h5py.File(out / "raw/demo.hdf5") as a, h5py.File(SHIPPED / "raw/demo.hdf5") as b:
        for i, j in pairs:
            ga, gb = a[f"data/demo_{i}"], b[f"data/demo_{j}"]
            assert np.array_equal(ga["states"][()], gb["states"][:FRAMES]) and np.array_equal(ga["actions"][()], gb["actions"][:FRAMES])
            assert ga.attrs["model_file"] == gb.attrs["model_file"] and ga.attrs["ep_meta"] == gb.attrs["ep_meta"]


def test_shipped_demo_is_consistent():
    cfg = load_run_config(ROOT / "manifests/demo/robosuite.yaml")
    src = open_source(cfg.path(cfg.dataset.root))
    eps = src.episodes()
    side = SimSidecarSource(cfg.path(cfg.stages.masks.sidecar))
    side.check_dataset(len(eps))
    man = TaskManifest.model_validate(yaml.safe_load((ROOT / "manifests/demo/robosuite_tasks.yaml").read_text()))
    from focal_prep.demo.robosuite_demo import task_manifest

    assert man == TaskManifest.model_validate(task_manifest())
    gt = json.loads((SHIPPED / "ground_truth.json").read_text())["episodes"]
    for ep in eps:
        spec = man.for_task(ep.task)
        assert [r["description"] for r in gt[str(ep.episode_index)]] == [s.description for s in spec.subtasks]
        masks = side.episode_masks(src, ep, ["image", "wrist_image"], spec.entities)
        for e in spec.entities:  # every entity is visible in the agent view in most frames
            assert masks.get("image", e).reshape(ep.length, -1).any(axis=1).mean() > 0.5, (ep.episode_index, e)
