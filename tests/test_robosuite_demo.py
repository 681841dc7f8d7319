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
    from focal_prep.demo import robosuite_demo as R

    g = json.loads((SHIPPED / "sidecar/meta.json").read_text())["generator"]
    env = R.make_env(g["size"], g["seed"])
    task, ep_seed = R.episode_plan(g["episodes_per_task"], g["seed"])[0]
    rec, starts = R.run_episode(env, task, R.entity_lut(env), ep_seed, max_frames=FRAMES)
    env.close()
    shipped = np.load(SHIPPED / "sidecar/episode_000000.npz")
    for view in R.CAMERAS:
        assert np.array_equal(np.stack(rec.seg[view]), shipped[f"seg|{view}"][:FRAMES])  # lossless masks: identical
    src = open_source(SHIPPED / "dataset")
    ep = src.episodes()[0]
    assert ep.task == task
    assert np.allclose(np.stack(rec.state), src.column(ep, "state")[:FRAMES], atol=1e-5)
    video = src.frames(ep, "image")[:FRAMES].astype(int)
    assert np.abs(np.stack(rec.rgb["image"]).astype(int) - video).mean() < 4  # AV1 is lossy


def test_shipped_demo_is_consistent():
    cfg = load_run_config(ROOT / "manifests/demo/robosuite.yaml")
    src = open_source(cfg.path(cfg.dataset.root))
    eps = src.episodes()
    side = SimSidecarSource(cfg.path(cfg.stages.masks.sim.sidecar))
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
